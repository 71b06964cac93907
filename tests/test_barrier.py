"""The safety filter (control/barrier.py) on exact double integrators held for one period.

Each closed-loop case integrates x += v·T + ½u·T², v += u·T (what the filter assumes of the
state it filters) and checks the distance the filter promises at every tick."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_formation.control import Obstacles
from gcs_formation.control.barrier import BarrierSettings, safety_filter
from gcs_formation.control.controller import FormationController, LoopSettings

T = 0.02


def settings(**kw: object) -> BarrierSettings:
    base: dict[str, object] = {"collision_distance_m": 0.5, "obstacle_margin_m": 0.4,
                               "brake_mps2": 2.0}
    base.update(kw)
    return BarrierSettings(**base)  # type: ignore[arg-type]


def fly(x: np.ndarray, v: np.ndarray, u_nom: np.ndarray, s: BarrierSettings, ticks: int, *,
        cap: float = 5.0, obstacles: Obstacles | None = None
        ) -> tuple[np.ndarray, np.ndarray, list]:
    n = len(x)
    out = []
    for _ in range(ticks):
        r = safety_filter(u_nom, x, v, settings=s, period_s=T, obstacles=obstacles,
                          cap_mps2=np.full(n, cap))
        u = r.accel_mps2
        assert (np.linalg.norm(u, axis=1) <= cap + 1e-9).all()
        x = x + v * T + 0.5 * u * T * T
        v = v + u * T
        out.append((x.copy(), r.report))
    return x, v, out


@pytest.mark.parametrize("speed", [0.5, 2.0, 5.0])
def test_head_on_pair_at_speed_never_closer_than_the_collision_distance(speed: float) -> None:
    x = np.array([[-8.0, 0.0, 0.0], [8.0, 0.0, 0.0]])
    v = np.array([[speed, 0.0, 0.0], [-speed, 0.0, 0.0]])
    u_nom = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])     # the law pushes them together
    _, _, out = fly(x, v, u_nom, settings(), 600)
    d = [float(np.linalg.norm(p[0] - p[1])) for p, _ in out]
    assert min(d) >= 0.5 - 1e-6
    assert min(d) < 0.51            # it lets them come that close: it is not a repulsion
    assert not any(r.braked for _, r in out)


def test_budget_and_reaction_widen_the_distance_kept() -> None:
    x = np.array([[-8.0, 0.0, 0.0], [8.0, 0.0, 0.0]])
    v = np.array([[2.0, 0.0, 0.0], [-2.0, 0.0, 0.0]])
    u_nom = np.zeros((2, 3))
    s = settings(tracking_margin_m=0.1, reaction_s=0.3)
    _, _, out = fly(x, v, u_nom, s, 600)
    d = [float(np.linalg.norm(p[0] - p[1])) for p, _ in out]
    # D + e_i + e_j; the reaction time makes it brake earlier, so it stops farther out.
    assert min(d) >= 0.7 - 1e-6


@pytest.mark.parametrize("speed", [1.0, 5.0])
def test_vehicle_toward_an_obstacle_never_inside_the_margin(speed: float) -> None:
    obs = Obstacles(centers_m=np.array([[6.0, 0.0, 0.0]]), radii_m=np.array([1.0]))
    x, v = np.zeros((1, 3)), np.array([[speed, 0.0, 0.0]])
    _, _, out = fly(x, v, np.array([[3.0, 0.1, 0.0]]), settings(), 400, obstacles=obs)
    clear = [float(np.linalg.norm(p[0] - [6.0, 0, 0]) - 1.0) for p, _ in out]
    assert min(clear) >= 0.4 - 1e-6


def test_nothing_near_leaves_the_command_untouched() -> None:
    rng = np.random.default_rng(3)
    x = rng.uniform(-50, 50, size=(40, 3)) * np.array([1, 1, 0]) + np.arange(40)[:, None] * [
        0, 0, 3.0]
    v = rng.normal(scale=0.3, size=(40, 3))
    u = rng.normal(scale=1.0, size=(40, 3))
    obs = Obstacles(centers_m=np.array([[500.0, 0, 0]]), radii_m=np.array([1.0]))
    r = safety_filter(u, x, v, settings=settings(), period_s=T, obstacles=obs,
                      cap_mps2=np.full(40, 5.0))
    assert np.array_equal(r.accel_mps2, u)
    assert r.report.changed == 0 and not r.report.braked


def test_a_near_pair_that_is_safe_keeps_its_command_exactly() -> None:
    x = np.array([[0.0, 0, 0], [0.5001, 0, 0]])
    v = np.array([[0.0, 0.3, 0], [0.0, 0.3, 0]])       # side by side, not closing
    u = np.array([[0.2, 0.1, 0], [0.3, -0.1, 0]])
    r = safety_filter(u, x, v, settings=settings(), period_s=T, cap_mps2=np.full(2, 5.0))
    assert r.report.constraints >= 1
    assert np.array_equal(r.accel_mps2, u)


def test_pair_constraint_is_shared_between_the_two_vehicles() -> None:
    x = np.array([[0.0, 0, 0], [0.9, 0, 0]])
    v = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    r = safety_filter(np.zeros((2, 3)), x, v, settings=settings(), period_s=T,
                      cap_mps2=np.full(2, 5.0))
    u = r.accel_mps2
    assert u[0, 0] < 0 < u[1, 0]
    assert u[0, 0] == pytest.approx(-u[1, 0])          # symmetric: half each


def test_infeasible_squeeze_brakes_and_reports() -> None:
    """A vehicle driven at a wall by nothing but its speed, too fast for its cap: the filter
    cannot keep the margin; it says so and brakes with all it has."""
    obs = Obstacles(centers_m=np.array([[2.0, 0.0, 0.0]]), radii_m=np.array([1.0]))
    x, v = np.zeros((1, 3)), np.array([[4.0, 0.0, 0.0]])
    r = safety_filter(np.array([[1.0, 0.0, 0.0]]), x, v, settings=settings(), period_s=T,
                      obstacles=obs, cap_mps2=np.array([3.0]))
    assert [b.vehicle for b in r.report.braked] == [0]
    b = r.report.braked[0]
    assert b.obstacle == 0 and b.other is None
    assert b.distance_m == pytest.approx(1.0) and b.closing_mps == pytest.approx(4.0)
    assert b.deficit_mps2 > 0
    # All the cap gives, but for the solver's 1 % slack.
    assert r.accel_mps2[0] == pytest.approx([-3.0 * 0.99, 0.0, 0.0], abs=2e-3)


def test_conflicting_constraints_brake_as_hard_as_the_caps_let_and_report() -> None:
    """A vehicle between an obstacle and a neighbour closing on it: they cannot all be kept;
    both vehicles are reported, the neighbour brakes at its cap, nothing leaves the caps."""
    obs = Obstacles(centers_m=np.array([[-1.5, 0.0, 0.0]]), radii_m=np.array([1.0]))
    x = np.array([[0.0, 0.0, 0.0], [0.7, 0.0, 0.0]])
    v = np.array([[-0.5, 0.0, 0.0], [-3.0, 0.0, 0.0]])
    r = safety_filter(np.zeros((2, 3)), x, v, settings=settings(), period_s=T, obstacles=obs,
                      cap_mps2=np.full(2, 2.0))
    assert {b.vehicle for b in r.report.braked} == {0, 1}
    assert r.accel_mps2[1, 0] == pytest.approx(2.0, abs=0.03)   # against its -3 m/s
    assert np.isfinite(r.accel_mps2).all()
    assert (np.linalg.norm(r.accel_mps2, axis=1) <= 2.0 + 1e-9).all()


def test_non_finite_input_is_refused() -> None:
    x = np.zeros((2, 3))
    x[1, 0] = 1.0
    bad = x.copy()
    bad[0, 1] = np.nan
    with pytest.raises(ValueError, match="x: non-finite"):
        safety_filter(np.zeros((2, 3)), bad, np.zeros((2, 3)), settings=settings(),
                      period_s=T)
    with pytest.raises(ValueError, match="u_nom: non-finite"):
        safety_filter(np.full((2, 3), np.inf), x, np.zeros((2, 3)), settings=settings(),
                      period_s=T)
    # An inactive vehicle may be anything.
    r = safety_filter(np.zeros((2, 3)), bad, np.zeros((2, 3)), settings=settings(),
                      period_s=T, active=np.array([False, True]))
    assert np.isfinite(r.accel_mps2[1]).all()
    with pytest.raises(ValueError, match="brake_mps2"):
        BarrierSettings(collision_distance_m=0.2, obstacle_margin_m=0.2, brake_mps2=0.0)
    with pytest.raises(ValueError, match="collision_distance_m"):
        BarrierSettings(collision_distance_m=float("nan"), obstacle_margin_m=0.2)


def test_controller_reports_the_filter_and_leaves_it_out_when_off() -> None:
    """In the tick: the filtered command is what is sent and the model integrates; the paper
    settings (barrier None) report nothing."""
    from gcs_formation.control import PAPER_GAINS, FormationLaw, Switches, adjacency, pinning

    names = ["a", "b"]
    law = FormationLaw(gains=PAPER_GAINS, switches=Switches.for_variant("improved"),
                       offsets_m=np.array([[0.0, 0, 0], [0.1, 0, 0]]),   # slots too close
                       adjacency=adjacency(names, "ring"), pinning=pinning(names),
                       obstacles=Obstacles.none(), target_m=np.array([5.0, 0, 0]))
    on = LoopSettings(period_s=T, setpoint_form="pos_vel_accel", law_input="model",
                      accel_limit_mps2=5.0, barrier=settings(collision_distance_m=0.3))
    ctl = FormationController(law, leader_start_m=np.zeros(3), settings=on)
    x = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    v = np.zeros((2, 3))
    sep = []
    for k in range(300):
        sp = ctl.tick(k * T, x, v, np.zeros(2), np.ones(2, dtype=bool))
        assert sp.barrier is not None
        x, v = sp.pos_m, sp.vel_mps                  # a vehicle that tracks exactly
        sep.append(float(np.linalg.norm(x[0] - x[1])))
    assert min(sep) >= 0.3 - 1e-6
    off = FormationController(law, leader_start_m=np.zeros(3), settings=on.replace(barrier=None))
    sp = off.tick(0.0, np.array([[0.0, 0, 0], [1.0, 0, 0]]), np.zeros((2, 3)), np.zeros(2),
                  np.ones(2, dtype=bool))
    assert sp.barrier is None


def test_response_offsets_carry_the_vehicles_own_acceleration_on() -> None:
    """A vehicle accelerating at a keeps on for response_s, then ramps down at J: its
    velocity gains a·t_p, t_p = response_s + |a|/(2J); the offsets are relative to its model."""
    from gcs_formation.control.barrier import predicts_response, response_offsets
    s = settings(response_s=0.1, response_jerk_mps3=5.0)
    assert predicts_response(s) and not predicts_response(settings())
    x = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    v = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    a = np.array([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    off_x, off_v = response_offsets(s, x, v, a, x, v)
    tp = 0.1 + 2.0 / (2 * 5.0)
    assert off_v[0] == pytest.approx([2.0 * tp, 0.0, 0.0])
    assert off_x[0] == pytest.approx([0.5 * 2.0 * tp * tp, 0.0, 0.0])
    assert not off_v[1].any() and not off_x[1].any()


def test_a_pair_whose_models_are_safe_brakes_when_the_vehicles_still_close() -> None:
    """Models 1.2 m apart at rest; the vehicles there too but still accelerating toward each
    other (an autopilot's jerk-limited response): the filter brakes them apart."""
    from gcs_formation.control.barrier import response_offsets
    s = settings(collision_distance_m=0.4, response_s=0.12, response_jerk_mps3=5.0)
    x = np.array([[-0.6, 0.0, 0.0], [0.6, 0.0, 0.0]])
    v = np.zeros((2, 3))
    u_nom = np.zeros((2, 3))
    calm = safety_filter(u_nom, x, v, settings=s, period_s=T, cap_mps2=np.full(2, 2.25))
    assert calm.accel_mps2 is u_nom or np.array_equal(calm.accel_mps2, u_nom)
    a = np.array([[2.25, 0.0, 0.0], [-2.25, 0.0, 0.0]])
    vv = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    off_x, off_v = response_offsets(s, x, vv, a, x, v)
    r = safety_filter(u_nom, x, v, settings=s, period_s=T, cap_mps2=np.full(2, 2.25),
                      offset_m=off_x, offset_mps=off_v)
    assert r.accel_mps2[0, 0] < -0.5 and r.accel_mps2[1, 0] > 0.5

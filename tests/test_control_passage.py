"""Narrow passages (control/passage.py), the slot assignment (control/assign.py) and the
passage trap families (simulate/traps.py).

The unit tests check the geometry and the assignment against brute force; one offline flight
with the station's loop (PX4 plant) checks that a line abreast wider than the only gap in a
wall passes it as a column and takes its shape back, where without the passage logic two
followers stay pressed against the wall (issue 22).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from gcs_formation.config import parse_config
from gcs_formation.control import Obstacles, Switches
from gcs_formation.control.assign import (
    assign_offsets,
    assign_slots,
    linear_assignment,
    min_separation_along,
)
from gcs_formation.control.controller import FormationController
from gcs_formation.control.followers import FollowerEscape, FollowerEscapeSettings
from gcs_formation.control.passage import candidates, free_width, slot_clearance
from gcs_formation.simulate import station_run
from gcs_formation.simulate.traps import PASSAGE_FAMILIES, formation, mixed, scene


def _obstacles(raw: dict) -> Obstacles:
    return Obstacles(centers_m=np.array([o["center_m"] for o in raw["obstacles"]]),
                     radii_m=np.array([o["radius_m"] for o in raw["obstacles"]]))


@pytest.mark.parametrize("seed", range(6))
def test_the_assignment_is_the_brute_force_minimum(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 6
    cost = rng.uniform(0.0, 10.0, (n, n))
    if seed == 0:
        cost = np.round(cost)                      # ties
    perm = linear_assignment(cost)
    assert sorted(perm.tolist()) == list(range(n))
    best = min(sum(cost[i, p[i]] for i in range(n)) for p in itertools.permutations(range(n)))
    assert cost[np.arange(n), perm].sum() == pytest.approx(best)


def test_capt_assignment_uncrosses_two_vehicles() -> None:
    starts = np.array([[0.0, 0.0, 0.0], [0.0, 4.0, 0.0]])
    slots = np.array([[10.0, 4.0, 0.0], [10.0, 0.0, 0.0]])
    perm = assign_slots(starts, slots)
    assert perm.tolist() == [1, 0]
    # Crossing paths meet; the assigned ones stay 4 m apart.
    assert min_separation_along(starts, slots) == pytest.approx(0.0, abs=1e-9)
    assert min_separation_along(starts, slots[perm]) == pytest.approx(4.0)


@pytest.mark.parametrize("seed", range(20))
def test_assembly_from_anywhere_keeps_the_capt_separation(seed: int) -> None:
    # Homes random within 20 m, at least 2 m apart; a chevron at metre spacing 30 m away.
    rng = np.random.default_rng(seed)
    starts: list[np.ndarray] = []
    while len(starts) < 6:
        p = rng.uniform(-20.0, 20.0, 3) * [1.0, 1.0, 0.1]
        if all(np.linalg.norm(p - q) >= 2.0 for q in starts):
            starts.append(p)
    x = np.array(starts)
    offsets = np.array(formation("chevron", 6, 1.0))
    reference = np.array([30.0, 0.0, 5.0])
    new, sep = assign_offsets(x, reference, offsets)
    assert sorted(map(tuple, new)) == sorted(map(tuple, offsets))   # the same shape
    spacing = min(np.linalg.norm(a - b) for k, a in enumerate(x) for b in x[k + 1:])
    slot_spacing = min(np.linalg.norm(a - b) for k, a in enumerate(offsets)
                       for b in offsets[k + 1:])
    assert sep >= min(spacing, slot_spacing) / np.sqrt(2.0) - 1e-9
    assert sep == pytest.approx(min_separation_along(x, reference + new))


def test_linear_assignment_refuses_bad_input() -> None:
    with pytest.raises(ValueError, match="square"):
        linear_assignment(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="finite"):
        linear_assignment(np.array([[0.0, np.inf], [1.0, 0.0]]))


def test_free_width_across_a_gate_and_beside_one_obstacle() -> None:
    gate = _obstacles(scene("gate", gap_m=3.6))
    w = free_width(np.array([[8.0, 0.0, 0.0]]), np.array([0.0, 1.0, 0.0]), gate, 50.0)
    assert w[0] == pytest.approx(3.6, abs=0.05)
    assert slot_clearance(np.array([[8.0, 0.0, 0.0]]), gate)[0] == pytest.approx(1.8, abs=0.05)
    one = Obstacles(centers_m=np.array([[0.0, 2.0, 0.0]]), radii_m=np.array([1.0]))
    w = free_width(np.zeros((1, 3)), np.array([0.0, 1.0, 0.0]), one, 10.0)
    assert w[0] == pytest.approx(1.0 + 10.0)       # one side open: capped there
    assert free_width(np.array([[0.0, 2.0, 0.0]]), np.array([0.0, 1.0, 0.0]), one, 10.0)[0] == 0


def test_a_row_of_points_is_a_wall_to_the_probe() -> None:
    ys = np.arange(-4.0, 4.01, 0.8)
    points = Obstacles(centers_m=np.array([[0.0, y, 0.0] for y in ys]),
                       radii_m=np.zeros(len(ys)))
    across = np.array([0.0, 0.0, 1.0])
    # A thin ray between two points sees open space; a probe of 0.75 m does not pass.
    assert free_width(np.array([[0.0, 0.4, -2.0]]), across, points, 5.0)[0] == 10.0
    up = 2.0 - np.sqrt(0.75 ** 2 - 0.4 ** 2)        # where the probe touches the row
    w = free_width(np.array([[0.0, 0.4, -2.0]]), across, points, 5.0, 0.75)[0]
    assert w == pytest.approx(up + 5.0 + 1.5)
    assert free_width(np.array([[0.0, 0.4, 0.0]]), across, points, 5.0, 0.75)[0] == 0.0


def test_templates_keep_the_vehicles_and_the_column_leads() -> None:
    offs = np.array(formation("line", 5, 1.0))
    d = np.array([1.0, 0.0, 0.0])
    temps = dict(candidates(offs, d, spacing_m=1.0))
    assert list(temps) == ["centred", "turned", "scaled 0.75", "scaled 0.5", "column"]
    for t in temps.values():
        assert t.shape == offs.shape
    col = temps["column"]
    assert np.allclose(col[:, 1:], 0.0) and col[:, 0].min() == 0.0 and col[:, 0].max() == 4.0
    turned = temps["turned"]
    assert np.allclose(turned[:, 1], 0.0) and np.ptp(turned[:, 2]) == pytest.approx(4.0)


def test_passage_families_are_narrower_than_their_formations() -> None:
    for params in PASSAGE_FAMILIES["gate"]:
        raw = scene("gate", **params)
        width = np.ptp([v["offset_m"][1] for v in raw["vehicles"]])
        assert width > params["gap_m"]
    for params in PASSAGE_FAMILIES["corridor"]:
        raw = scene("corridor", **params)
        width = np.ptp([v["offset_m"][1] for v in raw["vehicles"]])
        assert width > params["width_m"]
    names = [mixed(s)["name"] for s in range(100)]
    assert len(set(names)) == 100
    for family in ("gate", "corridor", "slalom", "starts"):
        assert any(f"-{family}-" in n for n in names)
    assert mixed(7) == mixed(7)                      # seeded


def test_only_the_improved_variant_reshapes_for_a_passage() -> None:
    assert Switches.for_variant("improved").passage
    assert not Switches.for_variant("paper").passage


def _fly(raw: dict, duration_s: float) -> tuple[dict, object]:
    cfg = parse_config(raw, source="<passage>")
    r = station_run(cfg, "px4", dt_s=0.01, record_every=4, duration_s=duration_s)
    return r.report(), r


#: A line abreast 6 m wide before a wall whose only opening is 4 m (issue 22's first flight).
_GATE = {"gap_m": 4.0, "n": 5, "spacing_m": 1.5, "half_y_m": 7.0, "half_z_m": 4.0}


def _min_separation(r: object) -> float:
    x = r.positions_m  # type: ignore[attr-defined]
    i, j = np.triu_indices(x.shape[1], 1)
    return float(np.linalg.norm(x[:, i] - x[:, j], axis=2).min())


def test_a_line_wider_than_the_gap_passes_as_a_column_and_takes_its_shape_back() -> None:
    rep, r = _fly(scene("gate", **_GATE), 120.0)
    assert rep["settled_time_s"] is not None                   # every vehicle at its slot
    assert rep["final_error_max_m"] < 0.01
    assert rep["post_avoidance_error_mean_m"] < 0.05
    assert _min_separation(r) >= 0.4                          # the collision distance
    assert rep["min_obstacle_clearance_m"] > 1.0
    assert rep["escape"]["events"] == []             # through the gap, not round the wall


def test_without_the_passage_the_line_squeezes_through_the_gap_and_collides() -> None:
    # The safety filter off too: with it the squeeze keeps the collision distance (0.408 m).
    raw = scene("gate", **_GATE)
    raw["switches"] = {"passage": False, "safety_filter": False}
    rep, r = _fly(raw, 40.0)
    assert _min_separation(r) < 0.4
    assert rep["escape"]["events"] == []
    raw["switches"] = {"passage": False}
    _, r = _fly(raw, 40.0)
    assert _min_separation(r) >= 0.4


def test_followers_left_behind_the_wall_are_led_out_along_the_reference_track() -> None:
    # The passage logic off: two followers stay pressed against the wall (issue 22) until the
    # follower escape leads them out, one after the other, while the reference holds.
    raw = scene("gate", gap_m=3.6, n=5, spacing_m=1.5, half_y_m=8.0, half_z_m=5.0)
    raw["switches"] = {"passage": False}
    made: list[FormationController] = []

    def factory(law: object, **kw: object) -> FormationController:
        made.append(FormationController(law, **kw))  # type: ignore[arg-type]
        return made[-1]

    cfg = parse_config(raw, source="<followers>")
    r = station_run(cfg, "px4", dt_s=0.01, record_every=4, duration_s=150.0,
                    controller_factory=factory)
    rep = r.report()
    assert rep["settled_time_s"] is not None
    assert rep["final_error_max_m"] < 0.01
    followers = made[-1].followers
    assert followers is not None
    kinds = [(e.kind, e.vehicle) for e in followers.events]
    assert ("led-out", 0) in kinds and ("led-out", 4) in kinds
    assert all(k != "left" for k, _ in kinds)


def _circle_escape() -> tuple[FollowerEscape, FormationController]:
    """Two vehicles sharing the reference's slot on a 10 m circle round an obstacle of 8 m:
    a vehicle 70° behind on the circle cannot see its slot past the obstacle."""
    from gcs_formation.control import FormationLaw, adjacency
    from gcs_formation.control.tuning import flight_gains

    obstacles = Obstacles(centers_m=np.zeros((1, 3)), radii_m=np.array([8.0]))
    law = FormationLaw(gains=flight_gains(0.02, 0.0, 0.0, accel_limit_mps2=3.0),
                       switches=Switches.for_variant("improved"),
                       offsets_m=np.array([[0.0, 0.0, 0.0], [0.0, 0.5, 0.0]]),
                       adjacency=adjacency(["a", "b"], "ring"), pinning=np.ones(2),
                       obstacles=obstacles, target_m=np.array([0.0, 50.0, 0.0]))
    ctl = FormationController(law, leader_start_m=np.array([10.0, 0.0, 0.0]))
    return FollowerEscape(obstacles=obstacles, settings=FollowerEscapeSettings(), n=2), ctl


def _on_circle(angle: float) -> np.ndarray:
    return np.array([10.0 * np.cos(angle), 10.0 * np.sin(angle), 0.0])


@pytest.mark.parametrize("lagging", [True, False])
def test_a_follower_chasing_its_slot_is_slow_not_stalled(lagging: bool) -> None:
    # The slot runs round the circle at 4 m/s; vehicle 1 follows 70° (12 m) behind, its error
    # never improving: a vehicle that travels is not trapped (ArduCopter SITL's long leg, where
    # one was led 27 m back). Pinned where it is, it is stalled and led out.
    fe, ctl = _circle_escape()
    behind = np.radians(70.0)
    omega = 0.4
    for k in range(int(25.0 / 0.02)):
        t = k * 0.02
        x_d = _on_circle(omega * t)
        x1 = _on_circle(omega * t - behind) if lagging else _on_circle(-behind)
        fe.step(ctl, t, x_d, np.array([x_d, x1 - [0.0, 0.5, 0.0]]), np.ones(2, dtype=bool))
        if fe.events:
            break
    if lagging:
        assert fe.events == []
    else:
        assert [e.kind for e in fe.events] in (["stall"], ["left"])
        assert fe.events[0].vehicle == 1

"""FormationController: the tick shared by the station and the simulator's sampled loop."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_formation.control import FormationLaw, Obstacles, Switches, adjacency
from gcs_formation.control.controller import FormationController, LoopSettings
from gcs_formation.control.tuning import flight_gains
from gcs_formation.errors import SafetyError
from gcs_formation.safety import Fence, clip_to_fence

OFFSETS = np.array([[0, 0, 0], [0.25, 0, 0.5], [0.5, 0.5, 0], [0.75, 0, 1], [1, 1, 0]], float)
NAMES = ["l", "f1", "f2", "f3", "f4"]
GAINS = flight_gains(0.02, 0.02, 0.05)


def make_law(obstacles: Obstacles | None = None, target=(19.0, 19.0, 19.0)) -> FormationLaw:
    if obstacles is None:
        obstacles = Obstacles(centers_m=np.array([[2.0, 2.0, 4.0], [4.5, 4.5, 2.0]]),
                              radii_m=np.zeros(2))
    return FormationLaw(gains=GAINS, switches=Switches.for_variant("improved"),
                        offsets_m=OFFSETS, adjacency=adjacency(NAMES, "ring"),
                        pinning=np.ones(5), obstacles=obstacles, target_m=np.array(target))


def at_slots(ctl: FormationController) -> tuple[np.ndarray, np.ndarray]:
    xd, vd = ctl.leader_state
    return xd + OFFSETS, np.repeat(vd[None], 5, axis=0)


ALL = np.ones(5, dtype=bool)


def run_reference(period_s: float, until_s: float, jitter: float = 0.0, seed: int = 7):
    """Tick a controller at ``period_s`` (optionally jittered) and sample its reference."""
    ctl = FormationController(make_law(), leader_start_m=np.zeros(3),
                              settings=LoopSettings(period_s=period_s), seed=seed)
    rng = np.random.default_rng(1)
    t = 0.0
    samples = {}
    marks = [1.0, 2.5, until_s]
    while t <= until_s + 1e-9:
        x, v = at_slots(ctl)
        sp = ctl.tick(t, x, v, np.zeros(5), ALL)
        for m in marks:
            if abs(t - m) < 1e-9:
                samples[m] = sp.leader_pos_m.copy()
        step = period_s * (1 + jitter * rng.uniform(-1, 1))
        t_old, t = t, round(t + step, 9)
        for m in marks:  # land exactly on the sample times too
            if t_old + 1e-9 < m < t:
                t = m
    return samples


def test_reference_does_not_depend_on_the_tick_rate():
    a = run_reference(0.02, 4.0)
    b = run_reference(0.05, 4.0)
    c = run_reference(0.013, 4.0, jitter=0.4)
    for m in a:
        np.testing.assert_allclose(a[m], b[m], atol=1e-9)
        np.testing.assert_allclose(a[m], c[m], atol=1e-9)
    assert np.linalg.norm(a[4.0]) > 0.2   # it did move toward the target


def test_tick_is_the_law_at_the_predicted_state():
    law = make_law()
    ctl = FormationController(law, leader_start_m=np.zeros(3),
                              settings=LoopSettings(period_s=0.02, predict=True), seed=0)
    rng = np.random.default_rng(2)
    x = OFFSETS + rng.normal(0, 0.05, (5, 3))
    v = rng.normal(0, 0.1, (5, 3))
    first = ctl.tick(0.0, x, v, np.zeros(5), ALL)
    age = np.array([0.0, 0.01, 0.02, 0.03, 0.05])
    sp = ctl.tick(0.02, x, v, age, ALL)
    u0 = first.accel_mps2
    xp = x + v * age[:, None] + 0.5 * u0 * age[:, None] ** 2
    vp = v + u0 * age[:, None]
    expected = law.vehicles(xp, vp, sp.leader_pos_m, sp.leader_vel_mps, sp.leader_accel_mps2)
    np.testing.assert_allclose(sp.accel_mps2, expected, atol=1e-12)
    # Without prediction the ages are ignored.
    plain = FormationController(law, leader_start_m=np.zeros(3),
                                settings=LoopSettings(period_s=0.02, predict=False), seed=0)
    plain.tick(0.0, x, v, np.zeros(5), ALL)
    sp2 = plain.tick(0.02, x, v, age, ALL)
    np.testing.assert_allclose(
        sp2.accel_mps2, law.vehicles(x, v, sp2.leader_pos_m, sp2.leader_vel_mps,
                                     sp2.leader_accel_mps2), atol=1e-12)


def test_inactive_vehicles_leave_the_law_and_get_a_hold():
    law = make_law()
    s = LoopSettings(period_s=0.02, setpoint_form="pos_vel_accel")
    ctl = FormationController(law, leader_start_m=np.zeros(3), settings=s)
    x = OFFSETS + 0.01
    v = np.zeros((5, 3))
    ctl.tick(0.0, x, v, np.zeros(5), ALL)
    active = np.array([True, True, False, True, True])
    x2 = x.copy()
    x2[2] = [np.nan, np.nan, np.nan]  # a stale / broken vehicle may report anything
    sp = ctl.tick(0.02, x2, v, np.zeros(5), active)
    assert np.all(sp.accel_mps2[2] == 0) and np.all(sp.vel_mps[2] == 0)
    np.testing.assert_allclose(sp.pos_m[2], x[2])  # latched where it was last seen
    expected = law.vehicles(np.where(active[:, None], x2, 0.0), v, sp.leader_pos_m,
                            sp.leader_vel_mps, sp.leader_accel_mps2, active=active)
    # The model state equals the measurement here (it has not diverged), so the law saw x.
    np.testing.assert_allclose(sp.accel_mps2[active], expected[active], atol=1e-9)


def test_non_finite_telemetry_of_an_active_vehicle_is_refused():
    ctl = FormationController(make_law(), leader_start_m=np.zeros(3))
    x = OFFSETS.copy()
    x[3, 0] = np.inf
    with pytest.raises(SafetyError, match="active vehicle 3"):
        ctl.tick(0.0, x, np.zeros((5, 3)), np.zeros(5), ALL)
    with pytest.raises(SafetyError, match="age_s"):
        ctl.tick(0.0, OFFSETS, np.zeros((5, 3)), np.full(5, -1.0), ALL)
    with pytest.raises(SafetyError, match="shape"):
        ctl.tick(0.0, OFFSETS[:4], np.zeros((4, 3)), np.zeros(4), ALL[:4])


def test_limits_hold_on_every_output():
    s = LoopSettings(period_s=0.02, accel_limit_mps2=2.0, speed_limit_mps=1.0,
                     setpoint_form="vel_accel")
    ctl = FormationController(make_law(), leader_start_m=np.zeros(3), settings=s)
    rng = np.random.default_rng(5)
    for k in range(50):
        x = OFFSETS + rng.normal(0, 2.0, (5, 3))     # far off the slots: the law asks a lot
        v = rng.normal(0, 0.6, (5, 3))
        sp = ctl.tick(0.02 * k, x, v, np.full(5, 0.02), ALL)
        assert np.all(np.linalg.norm(sp.accel_mps2, axis=1) <= 2.0 + 1e-9)
        assert np.all(np.linalg.norm(sp.vel_mps, axis=1) <= 1.0 + 1e-9)
        assert np.isfinite(sp.accel_mps2).all()


def test_hold_brakes_the_reference_to_rest_and_resume_and_retarget_move_it():
    law = make_law(obstacles=Obstacles.none(), target=(10.0, 0.0, 0.0))
    s = LoopSettings(period_s=0.02, hold_decel_mps2=1.0)
    ctl = FormationController(law, leader_start_m=np.zeros(3), settings=s)
    t = 0.0
    for _ in range(400):   # 8 s of cruise
        x, v = at_slots(ctl)
        sp = ctl.tick(t, x, v, np.zeros(5), ALL)
        t += 0.02
    speed0 = float(np.linalg.norm(sp.leader_vel_mps))
    assert speed0 > 0.05
    ctl.hold()
    prev = speed0
    for _ in range(300):
        x, v = at_slots(ctl)
        sp = ctl.tick(t, x, v, np.zeros(5), ALL)
        speed = float(np.linalg.norm(sp.leader_vel_mps))
        assert speed <= prev + 1e-12 and prev - speed <= 1.0 * 0.02 + 1e-9
        prev = speed
        t += 0.02
    assert sp.held and prev == 0.0
    held_at = sp.leader_pos_m.copy()
    x, v = at_slots(ctl)
    sp = ctl.tick(t + 1.0, x, v, np.zeros(5), ALL)
    np.testing.assert_allclose(sp.leader_pos_m, held_at)
    ctl.retarget(np.array([held_at[0], 10.0, 0.0]))
    ctl.resume()
    t += 1.0
    for _ in range(500):
        x, v = at_slots(ctl)
        sp = ctl.tick(t, x, v, np.zeros(5), ALL)
        t += 0.02
    assert sp.leader_pos_m[1] > held_at[1] + 1.0    # heading to the new target, +y
    assert abs(sp.leader_pos_m[0] - held_at[0]) < 0.05


def test_vel_and_pos_setpoints_follow_the_ideal_model_of_the_commands():
    # The cap keeps u·T inside the velocity radius (the reference starts at α1·d ≈ 33 m/s²).
    s = LoopSettings(period_s=0.02, setpoint_form="pos_vel_accel", model_radius_m=0.5,
                     model_radius_mps=0.5, accel_limit_mps2=5.0)
    ctl = FormationController(make_law(), leader_start_m=np.zeros(3), settings=s)
    x = OFFSETS + 0.02
    v = np.zeros((5, 3))
    sp = ctl.tick(0.0, x, v, np.zeros(5), ALL)
    np.testing.assert_allclose(sp.pos_m, x)
    np.testing.assert_allclose(sp.vel_mps, v)
    # A vehicle that does not move at all: the setpoints run ahead with the commands ...
    u = sp.accel_mps2
    sp2 = ctl.tick(0.02, x, v, np.zeros(5), ALL)
    np.testing.assert_allclose(sp2.pos_m, x + 0.5 * u * 0.02**2, atol=1e-12)
    np.testing.assert_allclose(sp2.vel_mps, u * 0.02, atol=1e-12)
    # ... but never more than the model radii from the measurement.
    for k in range(2, 400):
        sp2 = ctl.tick(0.02 * k, x, v, np.zeros(5), ALL)
        assert np.all(np.linalg.norm(sp2.pos_m - x, axis=1) <= 0.5 + 1e-9)
        assert np.all(np.linalg.norm(sp2.vel_mps - v, axis=1) <= 0.5 + 1e-9)


def test_law_on_the_model_flies_the_formation_when_the_vehicles_track_it():
    """law_input='model' + a vehicle that tracks its setpoints exactly = the ideal loop."""
    law = make_law(obstacles=Obstacles.none(), target=(3.0, 3.0, 3.0))
    s = LoopSettings(period_s=0.02, setpoint_form="pos_vel_accel", law_input="model",
                     internal_step_s=0.005)
    ctl = FormationController(law, leader_start_m=np.zeros(3), settings=s)
    x, v = OFFSETS.copy(), np.zeros((5, 3))
    for k in range(2000):
        sp = ctl.tick(0.02 * k, x, v, np.zeros(5), ALL)
        x, v = sp.pos_m + sp.vel_mps * 0.02 + 0.5 * sp.accel_mps2 * 0.02**2, \
            sp.vel_mps + sp.accel_mps2 * 0.02
    err = np.linalg.norm(x - (sp.leader_pos_m + OFFSETS), axis=1).max()
    assert err < 0.01
    assert np.linalg.norm(sp.leader_pos_m - law.target_m) < 0.2


def test_geofence_keeps_the_reference_and_every_position_setpoint_inside():
    fence = Fence(kind="box", min_m=(-2.0, -2.0, -2.0), max_m=(6.0, 6.0, 6.0))
    law = make_law(obstacles=Obstacles.none())   # target (19, 19, 19) is outside the fence
    s = LoopSettings(period_s=0.04, setpoint_form="pos_vel_accel", geofence=fence,
                     fence_margin_m=0.5, accel_limit_mps2=5.0, internal_step_s=0.01)
    ctl = FormationController(law, leader_start_m=np.zeros(3), settings=s)
    x, v = OFFSETS.copy(), np.zeros((5, 3))
    for k in range(1000):
        sp = ctl.tick(0.04 * k, x, v, np.full(5, 0.0), ALL)
        slots = sp.leader_pos_m + OFFSETS
        np.testing.assert_allclose(clip_to_fence(slots, fence), slots, atol=1e-9)
        np.testing.assert_allclose(clip_to_fence(sp.pos_m, fence), sp.pos_m, atol=1e-9)
        v = v + sp.accel_mps2 * 0.04
        x = x + v * 0.04
    assert np.all(clip_to_fence(x, fence) - x < 0.05)   # the vehicles stayed inside too
    assert sp.leader_pos_m.max() > 4.0                   # pressed against the fence


def test_settings_are_validated_with_one_clear_line():
    with pytest.raises(SafetyError, match="period_s"):
        LoopSettings(period_s=0.0)
    with pytest.raises(SafetyError, match="setpoint_form"):
        LoopSettings(setpoint_form="jerk")  # type: ignore[arg-type]
    with pytest.raises(SafetyError, match="law_input"):
        LoopSettings(law_input="truth")  # type: ignore[arg-type]
    with pytest.raises(SafetyError, match="accel_limit"):
        LoopSettings(accel_limit_mps2=float("nan"))


def test_drag_feed_forward_is_added_to_the_sent_acceleration_only():
    law = make_law(obstacles=Obstacles.none())
    base = LoopSettings(period_s=0.02, setpoint_form="pos_vel_accel", law_input="model",
                        accel_limit_mps2=5.0)
    a = FormationController(law, leader_start_m=np.zeros(3), settings=base)
    b = FormationController(law, leader_start_m=np.zeros(3),
                            settings=base.replace(drag_ff_per_s=1.0))
    x, v = OFFSETS.copy(), np.full((5, 3), 0.3)
    for k in range(3):
        sa = a.tick(0.02 * k, x, v, np.zeros(5), ALL)
        sb = b.tick(0.02 * k, x, v, np.zeros(5), ALL)
    # Same model (the ideal double integrator integrates the net command) ...
    np.testing.assert_allclose(sa.pos_m, sb.pos_m)
    np.testing.assert_allclose(sa.vel_mps, sb.vel_mps)
    # ... and the drag of the model's velocity on top of the command (within the cap).
    expected = sa.accel_mps2 + 1.0 * sa.vel_mps
    norm = np.linalg.norm(expected, axis=1, keepdims=True)
    expected = np.where(norm > 5.0, expected * 5.0 / norm, expected)
    np.testing.assert_allclose(sb.accel_mps2, expected, atol=1e-12)


def test_the_model_moves_on_by_the_real_interval_between_ticks():
    s = LoopSettings(period_s=0.02, setpoint_form="pos_vel_accel", accel_limit_mps2=5.0)
    ctl = FormationController(make_law(), leader_start_m=np.zeros(3), settings=s)
    x, v = OFFSETS.copy(), np.zeros((5, 3))
    t, prev = 0.0, None
    rng = np.random.default_rng(4)
    for _ in range(30):
        sp = ctl.tick(t, x, v, np.zeros(5), ALL)
        if prev is not None:
            dt, p_prev = prev
            np.testing.assert_allclose(
                sp.pos_m, p_prev.pos_m + p_prev.vel_mps * dt + 0.5 * p_prev.accel_mps2 * dt**2,
                atol=1e-12)
            np.testing.assert_allclose(sp.vel_mps, p_prev.vel_mps + p_prev.accel_mps2 * dt,
                                       atol=1e-12)
        dt = 0.02 * rng.uniform(0.5, 1.8)     # a jittery station loop
        prev = (dt, sp)
        x, v = sp.pos_m + sp.vel_mps * dt + 0.5 * sp.accel_mps2 * dt**2, \
            sp.vel_mps + sp.accel_mps2 * dt
        t += dt


def test_the_escape_for_a_retarget_is_built_on_copies_while_the_loop_ticks():
    # The station builds it in a worker thread (seconds over a large field) while the loop
    # goes on ticking the controller: building must not touch the controller, and retarget
    # must take exactly what was built.
    import threading

    ctl = FormationController(make_law(), leader_start_m=np.zeros(3),
                              settings=LoopSettings(period_s=0.02))
    build = ctl.escape_builder(np.array([-5.0, 19.0, 19.0]))
    built: list = []
    worker = threading.Thread(target=lambda: built.append(build()))
    worker.start()
    t = 0.0
    while worker.is_alive() or t < 0.2:
        x, v = at_slots(ctl)
        ctl.tick(t, x, v, np.zeros(5), ALL)
        t += 0.02
    worker.join()
    np.testing.assert_array_equal(ctl.law.target_m, [19.0, 19.0, 19.0])   # untouched
    assert built[0] is not None and built[0] is not ctl.escape
    np.testing.assert_array_equal(built[0].target, [-5.0, 19.0, 19.0])
    ctl.retarget(np.array([-5.0, 19.0, 19.0]), escape=built[0])
    assert ctl.escape is built[0]
    np.testing.assert_array_equal(ctl.law.target_m, [-5.0, 19.0, 19.0])

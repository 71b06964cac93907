"""The offline PX4 / ArduPilot plants respond to each setpoint form like the autopilots.

Reference behaviour (shared/reference/README.md, PX4 PositionControl.cpp, ArduPilot
AC_PosControl.cpp / control.cpp): PX4's velocity PID against SIH's 1 /s drag reaches 79–94 %
of a velocity step after 4 s (recorded estimate 1.58 m/s, truth 1.89 m/s of 2 m/s) and flies
acceleration-only setpoints open loop into the drag; ArduPilot jerk-limits every setpoint
through its kinematic target (≈ 5 m/s³, 2.5 m/s² shaping limit) and tracks the target with its
position / velocity loops. Also the ``run_simulation(settings=...)`` path the demo's
``--compare`` uses.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gcs_formation.config import load_config
from gcs_formation.simulate import SampledLoop, run_simulation, station_run, station_settings
from gcs_formation.simulate.plant import PLANTS, Plant

DT = 0.001
PERIOD = 0.02


def _fly(name: str, seconds: float, setpoint, *, limit: float | None = 5.0):
    """One vehicle from rest at the origin; ``setpoint(t) -> (a, v|None, x|None)`` (3,) ENU is
    sampled every PERIOD and held in between (a new message per tick, as the station sends).
    Returns times (T,), positions, velocities (T, 3) and the kinematic target's acceleration."""
    plant = Plant(PLANTS[name], n=1, dt=DT, lag_s=0.0, accel_limit_mps2=limit)
    x, v = np.zeros((1, 3)), np.zeros((1, 3))
    every = round(PERIOD / DT)
    ts, xs, vs, ats = [], [], [], []
    held = None
    for k in range(round(seconds / DT)):
        t = k * DT
        if k % every == 0:
            a, vel, pos = setpoint(t)
            held = (np.array([a], float), None if vel is None else np.array([vel], float),
                    None if pos is None else np.array([pos], float))
        assert held is not None
        plant.step(plant.cap(plant.command(held[0], v, x, held[1], held[2])), x, v)
        ts.append(t + DT)
        xs.append(x[0].copy())
        vs.append(v[0].copy())
        ats.append(plant.at[0].copy())
    return np.array(ts), np.array(xs), np.array(vs), np.array(ats)


def test_px4_velocity_step_has_the_slow_integrator_tail() -> None:
    """Velocity-only 2 m/s step: 79–94 % after 4 s (the I gain 0.4 against 1 /s drag), the
    setpoint only after tens of seconds."""
    t, _, v, _ = _fly("px4", 40.0, lambda t: ((0, 0, 0), (2.0, 0, 0), None))
    at4 = v[np.searchsorted(t, 4.0), 0]
    assert 0.79 * 2.0 <= at4 <= 0.94 * 2.0, at4
    assert v[-1, 0] == pytest.approx(2.0, abs=0.02)
    assert v[:, 0].max() < 2.0 * 1.05   # no overshoot to speak of


def test_px4_acceleration_only_is_open_loop_into_drag() -> None:
    """Acceleration-only: no velocity feedback, the speed saturates near a/k (≈ 1 m/s per
    m/s² of command against 0.96 /s drag) instead of growing like a·t."""
    t, _, v, _ = _fly("px4", 10.0, lambda t: ((1.0, 0, 0), None, None))
    assert v[-1, 0] == pytest.approx(1.0 / PLANTS["px4"].drag_per_s, rel=0.02)
    assert v[-1, 0] < 0.2 * 1.0 * t[-1]


def test_px4_position_velocity_feed_forward_tracks_a_drag_compensated_path() -> None:
    """pos_vel_accel on a 1 m/s path: with the drag fed forward (a_sp = 1 /s · v, the station's
    PX4 profile) the tracking error is far smaller than without, and both converge."""
    def path(ff: float):
        return lambda t: ((ff * 1.0, 0, 0), (1.0, 0, 0), (1.0 * t, 0, 0))

    def err(ff: float) -> np.ndarray:
        t, x, _, _ = _fly("px4", 12.0, path(ff))
        return np.abs(x[:, 0] - t)

    with_ff, without = err(1.0), err(0.0)
    k2 = round(2.0 / DT)
    assert with_ff[k2] < 0.5 * without[k2]
    assert with_ff[-1] < 0.05 and without[-1] < 0.1


def test_ardupilot_acceleration_only_is_jerk_limited() -> None:
    """Acceleration-only 2 m/s²: the kinematic target's acceleration ramps at ≈ 5 m/s³
    (0.51 m/s² after 0.1 s, 2 m/s² after 0.4 s), and the vehicle's speed follows the ramp's
    integral, not the step's."""
    jerk = PLANTS["ardupilot"].jerk_mps3[0]
    t, _, v, at = _fly("ardupilot", 3.0, lambda t: ((2.0, 0, 0), None, None))
    for when in (0.05, 0.1, 0.2, 0.3):
        k = np.searchsorted(t, when - 1e-9)
        assert at[k, 0] == pytest.approx(min(2.0, jerk * t[k]), abs=0.02), when
    assert at[-1, 0] == pytest.approx(2.0)
    ramp = 2.0 / jerk
    assert v[-1, 0] == pytest.approx(2.0 * (t[-1] - ramp / 2), abs=0.25)
    assert v[-1, 0] < 2.0 * t[-1] - 0.3


def test_ardupilot_velocity_step_is_shaped_by_jerk_and_accel_limits() -> None:
    """Velocity-only 2 m/s: the target's acceleration never exceeds the shaping limit
    (≈ 2.5 m/s²), and the vehicle reaches the setpoint in ~2 s with a small overshoot (≤ 5 %),
    not PX4's slow tail."""
    m = PLANTS["ardupilot"]
    t, _, v, at = _fly("ardupilot", 6.0, lambda t: ((0, 0, 0), (2.0, 0, 0), None))
    assert np.abs(at[:, 0]).max() <= m.shape_accel_mps2[0] + 1e-9
    assert np.abs(np.diff(at[:, 0])).max() <= m.jerk_mps3[0] * DT + 1e-9
    assert v[np.searchsorted(t, 4.0), 0] == pytest.approx(2.0, abs=0.06)
    assert v[:, 0].max() <= 2.0 * 1.05


def test_ardupilot_tracks_a_consistent_trajectory_and_propagates_the_held_command() -> None:
    """pos_vel_accel of a 1 m/s path started at rest: converges onto the path. A command
    held for 4 s (no new message) keeps moving at its velocity, as ArduPilot propagates its
    guided target, so the vehicle does not stop at the last received position."""
    t, x, _, _ = _fly("ardupilot", 10.0, lambda t: ((0, 0, 0), (1.0, 0, 0), (1.0 * t, 0, 0)))
    assert abs(x[-1, 0] - t[-1]) < 0.02
    plant = Plant(PLANTS["ardupilot"], n=1, dt=DT, lag_s=0.0, accel_limit_mps2=None)
    x, v = np.zeros((1, 3)), np.zeros((1, 3))
    a_sp, v_sp, p_sp = np.zeros((1, 3)), np.array([[1.0, 0, 0]]), np.zeros((1, 3))
    for _ in range(round(4.0 / DT)):   # one message, held
        plant.step(plant.command(a_sp, v, x, v_sp, p_sp), x, v)
    assert plant.pc[0, 0] == pytest.approx(4.0, rel=1e-6)
    # Still moving (catching up with the propagated target), not stopped near x = 0.
    assert v[0, 0] > 0.8 and x[0, 0] > 2.5, (x[0, 0], v[0, 0])


def test_ardupilot_form_change_restarts_the_target_on_the_vehicle() -> None:
    """Switching the setpoint form re-initialises the kinematic target from the vehicle
    (init_xy_controller): position and velocity of the vehicle, zero acceleration."""
    plant = Plant(PLANTS["ardupilot"], n=1, dt=DT, lag_s=0.0, accel_limit_mps2=None)
    x, v = np.zeros((1, 3)), np.zeros((1, 3))
    a = np.array([[2.0, 0.0, 0.0]])
    for _ in range(1000):
        plant.step(plant.command(a, v, x), x, v)
    assert plant.at[0, 0] == pytest.approx(2.0)
    x_before, v_before = x.copy(), v.copy()
    plant.command(np.zeros((1, 3)), v, x, v.copy(), x.copy())
    assert plant.vt[0, 0] == pytest.approx(v_before[0, 0], abs=1e-9)
    assert plant.pt[0, 0] == pytest.approx(x_before[0, 0] + v_before[0, 0] * DT, abs=1e-9)
    assert abs(plant.at[0, 0]) <= PLANTS["ardupilot"].jerk_mps3[0] * DT + 1e-12


@pytest.fixture(scope="module")
def demo_config():
    """The paper scenario as the demo flies it: 50 Hz loop, flight gains, 5 m/s² cap."""
    cfg = load_config("vehicles/paper-five.yaml")
    ctl = dataclasses.replace(cfg.control, loop_period_s=PERIOD, latency_s=0.02,
                              plant_lag_s=0.05, gain_profile="flight")
    return dataclasses.replace(cfg, control=ctl,
                               limits=dataclasses.replace(cfg.limits, accel_mps2=5.0))


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_station_settings_run_is_the_autopilot_run(demo_config, autopilot: str) -> None:
    """``run_simulation(settings=station_settings(...))`` (what ``station_run`` and the demo's
    comparison fly) uses those settings unchanged and the autopilot's plant by default, and
    gives the same trajectory as the older ``autopilot=`` + ``SampledLoop`` spelling."""
    settings = station_settings(demo_config, autopilot)
    assert settings.setpoint_form == "pos_vel_accel" and settings.law_input == "model"
    a = station_run(demo_config, autopilot, duration_s=3.0, stop_when_settled=False)
    from gcs_formation.control.tuning import gains_for_config

    b = run_simulation(demo_config, duration_s=3.0, stop_when_settled=False,
                       loop=SampledLoop(period_s=PERIOD, latency_s=0.02,
                                        setpoint_form=settings.setpoint_form),
                       autopilot=autopilot, gains=gains_for_config(demo_config, settings))
    assert a.settings["plant"] == b.settings["plant"] == autopilot
    assert a.settings["setpoint_form"] == "pos_vel_accel"
    np.testing.assert_allclose(a.positions_m, b.positions_m, atol=1e-12)
    ideal = run_simulation(demo_config, duration_s=3.0, stop_when_settled=False,
                           settings=settings, plant="ideal")
    assert np.abs(ideal.positions_m[-1] - a.positions_m[-1]).max() > 1e-3


def test_compare_floors_and_tolerance() -> None:
    """20 % or the absolute floor: mm-level errors agree absolutely, real gaps do not."""
    from gcs_formation.simulate.compare import compare_metrics

    rows = {r["metric"]: r for r in compare_metrics(
        {"post_avoidance_error_mean_m": 0.001, "min_separation_m": 0.30, "collisions": 0,
         "arrival_time_s": 124.2, "settled_time_s": None, "peak_speed_mps": 1.0},
        {"post_avoidance_error_mean_m": 0.003, "min_separation_m": 0.20, "collisions": 1,
         "arrival_time_s": 124.3, "settled_time_s": None, "peak_speed_mps": 1.15})}
    assert rows["post_avoidance_error_mean_m"]["agrees"]          # +200 %, but 2 mm
    assert rows["post_avoidance_error_mean_m"]["rel_diff"] == pytest.approx(2.0)
    assert not rows["min_separation_m"]["agrees"]                  # −33 %, 10 cm
    assert not rows["collisions"]["agrees"]
    assert rows["arrival_time_s"]["agrees"] and rows["settled_time_s"]["agrees"]
    assert rows["peak_speed_mps"]["agrees"]                        # +15 %


def test_compare_command_on_an_offline_flight_agrees(tmp_path, demo_config) -> None:
    """The compare command re-flies a flight file offline over the report's formation time;
    against a report the offline path wrote itself every metric agrees (exit 0), and a
    doctored report is caught (exit 1)."""
    import json

    import yaml

    from gcs_formation.simulate.compare import main

    raw = yaml.safe_load(open("vehicles/paper-five.yaml", encoding="utf-8"))
    for v in raw["vehicles"]:
        v["autopilot"] = "ardupilot"
    raw["control"] = dict(raw.get("control") or {}, gain_profile="flight", loop_period_s=PERIOD,
                          latency_s=0.02, plant_lag_s=0.05)
    raw["limits"] = dict(raw.get("limits") or {}, accel_mps2=5.0)
    (tmp_path / "flight.yaml").write_text(yaml.safe_dump(raw), encoding="utf-8")
    cfg = load_config(tmp_path / "flight.yaml")
    report = station_run(cfg, "ardupilot", duration_s=2.0, stop_when_settled=False).report()
    report["run"]["formation_time_s"] = 2.0
    (tmp_path / "report.json").write_text(json.dumps(report), encoding="utf-8")
    assert main([str(tmp_path)]) == 0
    report["min_separation_m"] *= 0.7
    (tmp_path / "report.json").write_text(json.dumps(report), encoding="utf-8")
    assert main([str(tmp_path)]) == 1
    assert main([str(tmp_path / "missing")]) == 2


def _enu_to_ned(a: np.ndarray) -> np.ndarray:
    return np.array([a[1], a[0], -a[2]])


def _path(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth 3-D path (ENU): position, velocity, acceleration at t (started from rest at
    the origin with a velocity step of ~1.2 m/s, so the loops have something to correct)."""
    w = 0.6
    p = np.array([2 * (1 - np.cos(w * t)), np.sin(w * t), 0.3 * np.sin(2 * w * t)])
    v = np.array([2 * w * np.sin(w * t), w * np.cos(w * t), 0.6 * w * np.cos(2 * w * t)])
    a = np.array([2 * w * w * np.cos(w * t), -w * w * np.sin(w * t),
                  -1.2 * w * w * np.sin(2 * w * t)])
    return p, v, a


# (autopilot, form, drag feed-forward /s, mean |Δv| bound m/s, max |Δx| bound m); measured by
# this test (19:08 UTC, -s prints): px4 ≤ 0.0005 m/s / 0.0014 m, ardupilot 0.0014-0.0235 m/s /
# 0.008-0.071 m.
CROSS = [("px4", "accel", 0.0, 0.005, 0.01), ("px4", "vel_accel", 1.0, 0.005, 0.01),
         ("px4", "pos_vel_accel", 1.0, 0.005, 0.01), ("ardupilot", "accel", 0.0, 0.01, 0.05),
         ("ardupilot", "vel_accel", 0.0, 0.03, 0.1),
         ("ardupilot", "pos_vel_accel", 0.0, 0.05, 0.15)]


@pytest.mark.parametrize(("autopilot", "form", "drag_ff", "dv_bound", "dx_bound"), CROSS)
def test_offline_plant_responds_like_the_emulator(autopilot: str, form: str, drag_ff: float,
                                                  dv_bound: float, dx_bound: float) -> None:
    """The same held 50 Hz setpoints into the offline plant and into the emulator's calibrated
    physics (sim_bridge.physics, the MAVLink path's airframe; imported here only, never by
    gcs_formation): the two were written independently and must fly the same. The ideal plant
    does worse (pos_vel_accel, mean |Δv| measured 19:05 UTC: px4 ideal 0.29 vs model 0.0005 m/s,
    ardupilot ideal 0.075 vs model 0.018 m/s)."""
    from sim_bridge import models, physics

    model = models.calibrated_model(autopilot)
    env = physics.Environment(ground_down_m=100.0)

    def fly(plant_name: str) -> tuple[float, float]:
        s = physics.initial_state((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), on_ground=False,
                                  model=model, env=env)
        plant = Plant(PLANTS[plant_name], n=1, dt=DT, lag_s=0.05, accel_limit_mps2=None)
        x, v = np.zeros((1, 3)), np.zeros((1, 3))
        every = round(PERIOD / DT)
        dv, dx = [], []
        for k in range(round(8.0 / DT)):
            if k % every == 0:
                p, vel, acc = _path(k * DT)
                acc = acc + drag_ff * vel
                kw: dict = {"acc_ned_mps2": tuple(_enu_to_ned(acc))}
                if form != "accel":
                    kw["vel_ned_mps"] = tuple(_enu_to_ned(vel))
                if form == "pos_vel_accel":
                    kw["pos_ned_m"] = tuple(_enu_to_ned(p))
                cmd = physics.Command(form, **kw)
                held = (acc[None].copy(), None if form == "accel" else vel[None].copy(),
                        p[None].copy() if form == "pos_vel_accel" else None)
            s = physics.step(s, cmd, DT, model, env)
            plant.step(plant.cap(plant.command(held[0], v, x, held[1], held[2])), x, v)
            dv.append(np.linalg.norm(np.array(s.vel) - _enu_to_ned(v[0])))
            dx.append(np.linalg.norm(np.array(s.pos) - _enu_to_ned(x[0])))
        return float(np.mean(dv)), float(np.max(dx))

    mean_dv, max_dx = fly(autopilot)
    print(f"{autopilot} {form}: mean |dv| {mean_dv:.4f} m/s, max |dx| {max_dx:.4f} m")
    assert mean_dv < dv_bound and max_dx < dx_bound, (mean_dv, max_dx)
    if form == "pos_vel_accel":
        ideal_dv, ideal_dx = fly("ideal")
        print(f"  ideal plant: mean |dv| {ideal_dv:.4f} m/s, max |dx| {ideal_dx:.4f} m")
        assert ideal_dv > 3 * mean_dv and ideal_dx > max_dx, (ideal_dv, ideal_dx)


def _climb(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A climb peaking at 3 m/s, then a descent peaking at 2 m/s, during a 1.5 m/s horizontal
    leg (ENU): faster than ArduPilot's limits on its position correction (WPNAV_SPEED_UP/DN
    2.5/1.5 m/s). Each half is a cosine bump of w = 0.7 rad/s (4.5 s)."""
    w = 0.7
    half = math.pi / w
    up, down = 3.0 / w, 2.0 / w
    if t < half:
        z, vz, az = up * (1 - math.cos(w * t)), 3.0 * math.sin(w * t), 3.0 * w * math.cos(w * t)
    else:
        u = min(t - half, half)
        on = t - half < half
        z = 2 * up - down * (1 - math.cos(w * u))
        vz = -2.0 * math.sin(w * u) if on else 0.0
        az = -2.0 * w * math.cos(w * u) if on else 0.0
    return np.array([1.5 * t, 0.0, z]), np.array([1.5, 0.0, vz]), np.array([0.0, 0.0, az])


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_offline_plant_climbs_like_the_emulator(autopilot: str) -> None:
    """Issue 28: a climb faster than the autopilots' correction limits. Neither the emulator
    (since the climb/descent caps left its airframe) nor the offline plant caps the vehicle,
    PX4 limits the whole vertical velocity setpoint in both (MPC_Z_VEL_MAX_UP/DN 3/1.5 m/s),
    and both fly PX4's vertical channel on its own fitted lag: they agree (measured 12:02 UTC,
    mean |dv| px4 0.0013 m/s, ardupilot 0.064 m/s; before, with the emulator's airframe caps
    and one lag for every axis, 0.158 and 0.424 m/s: the test fails there)."""
    from sim_bridge import models, physics

    model = models.calibrated_model(autopilot)
    env = physics.Environment(ground_down_m=100.0)
    s = physics.initial_state((0.0, 0.0, 0.0), tuple(_enu_to_ned(np.array([1.5, 0.0, 0.0]))),
                              on_ground=False, model=model, env=env)
    dt = 0.004   # 4x the module's DT: this test's 9 s stay cheap
    plant = Plant(PLANTS[autopilot], n=1, dt=dt, lag_s=0.05, accel_limit_mps2=None)
    x, v = np.zeros((1, 3)), np.array([[1.5, 0.0, 0.0]])
    every = round(PERIOD / dt)
    dv, vz_emu = [], []
    for k in range(round(9.0 / dt)):
        if k % every == 0:
            p, vel, acc = _climb(k * dt)
            cmd = physics.Command("pos_vel_accel", pos_ned_m=tuple(_enu_to_ned(p)),
                                  vel_ned_mps=tuple(_enu_to_ned(vel)),
                                  acc_ned_mps2=tuple(_enu_to_ned(acc)))
            held = (acc[None].copy(), vel[None].copy(), p[None].copy())
        s = physics.step(s, cmd, dt, model, env)
        plant.step(plant.cap(plant.command(held[0], v, x, held[1], held[2])), x, v)
        dv.append(np.linalg.norm(np.array(s.vel) - _enu_to_ned(v[0])))
        vz_emu.append(-s.vel[2])
    mean_dv = float(np.mean(dv))
    print(f"{autopilot}: mean |dv| {mean_dv:.4f} m/s, emulator climb {max(vz_emu):.2f} m/s, "
          f"descent {-min(vz_emu):.2f} m/s")
    assert mean_dv < (0.005 if autopilot == "px4" else 0.08), mean_dv
    if autopilot == "ardupilot":   # past its 2.5 / 1.5 m/s correction limits
        assert max(vz_emu) > 2.7 and min(vz_emu) < -1.7
    else:                          # PX4's setpoint limits hold
        assert max(vz_emu) < 3.2 and min(vz_emu) > -1.7

"""Unit tests of the emulator's pure physics (sim_bridge.physics, sim_bridge.models)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sim_bridge.models import ModelError, ResponseModel, get_model, ideal_model
from sim_bridge.physics import (
    DEFAULT_ENV,
    IDLE,
    Command,
    Environment,
    NoiseModel,
    PhysicsError,
    attitude,
    estimate,
    initial_state,
    is_landed,
    step,
)

DT = 0.02
ALL_MODELS = [("px4", "ideal"), ("px4", "calibrated"), ("ardupilot", "ideal"),
              ("ardupilot", "calibrated")]


def run(state, command, seconds, model, env=DEFAULT_ENV, dt=DT):
    for _ in range(round(seconds / dt)):
        state = step(state, command, dt, model, env)
    return state


def airborne(model, pos=(0.0, 0.0, -50.0), vel=(0.0, 0.0, 0.0)):
    return initial_state(pos, vel, on_ground=False, model=model)


# --- ideal model: exact double integrator, lag ------------------------------------------------


def test_ideal_without_lag_is_an_exact_double_integrator() -> None:
    m = ideal_model(tau_s=0.0, max_accel_mps2=10.0, max_speed_mps=100.0)
    a = np.array([1.5, -0.7, -0.3])
    v0 = np.array([0.4, 0.2, -0.1])
    s = airborne(m, vel=v0)
    rng = np.random.default_rng(1)
    t = 0.0
    cmd = Command("accel", acc_ned_mps2=a)
    for _ in range(200):
        dt = float(rng.uniform(0.005, 0.05))  # uneven steps, sub-stepping included
        s = step(s, cmd, dt, m)
        t += dt
    p0 = np.array([0.0, 0.0, -50.0])
    np.testing.assert_allclose(s.vel_ned_mps, v0 + a * t, atol=1e-9)
    np.testing.assert_allclose(s.pos_ned_m, p0 + v0 * t + 0.5 * a * t * t, atol=1e-9)
    assert s.time_s == pytest.approx(t)


@pytest.mark.parametrize("tau", [0.05, 0.2, 0.5])
def test_first_order_lag_time_constant(tau: float) -> None:
    m = ideal_model(tau_s=tau, max_accel_mps2=10.0)
    s = airborne(m)
    cmd = Command("accel", acc_ned_mps2=(2.0, 0.0, 0.0))
    n = 0
    while s.time_s < tau - 1e-9:
        s = step(s, cmd, tau / 40, m)
        n += 1
    # 63.2 % of the step after one time constant; the velocity is its exact integral.
    assert s.thrust[0] == pytest.approx(2.0 * (1 - math.exp(-1)), rel=1e-9)
    assert s.vel[0] == pytest.approx(2.0 * (tau - tau * (1 - math.exp(-1))), rel=1e-9)


def test_acceleration_and_speed_caps_hold() -> None:
    m = ideal_model(tau_s=0.05, max_accel_mps2=3.0, max_speed_mps=4.0)
    s = airborne(m)
    cmd = Command("accel", acc_ned_mps2=(20.0, 20.0, -20.0))
    for _ in range(500):
        s = step(s, cmd, DT, m)
        assert math.hypot(s.thrust[0], s.thrust[1]) <= 3.0 + 1e-9
        assert abs(s.thrust[2]) <= 3.0 + 1e-9
        assert math.hypot(s.vel[0], s.vel[1]) <= 4.0 + 1e-9
        assert -m.max_speed_up_mps - 1e-9 <= s.vel[2] <= m.max_speed_down_mps + 1e-9
    assert math.hypot(s.vel[0], s.vel[1]) == pytest.approx(4.0)
    assert s.vel[2] == pytest.approx(-m.max_speed_up_mps)


@pytest.mark.parametrize(("personality", "kind"), ALL_MODELS)
def test_pos_command_speed_limit_respected(personality: str, kind: str) -> None:
    m = get_model(personality, kind)
    s = airborne(m)
    cmd = Command("pos", pos_ned_m=(30.0, 0.0, -50.0), max_speed_mps=1.5)
    peak = 0.0
    for _ in range(round(40 / DT)):
        s = step(s, cmd, DT, m)
        peak = max(peak, math.hypot(s.vel[0], s.vel[1]))
    assert peak <= 1.5 * 1.1  # the loops overshoot their limit by a few percent at most
    assert s.pos[0] == pytest.approx(30.0, abs=0.1)


# --- ground contact ---------------------------------------------------------------------------


@pytest.mark.parametrize(("personality", "kind"), ALL_MODELS)
def test_ground_contact(personality: str, kind: str) -> None:
    m = get_model(personality, kind)
    env = Environment(ground_down_m=2.0)
    s = initial_state((0.0, 0.0, 2.0), env=env)
    assert s.on_ground and is_landed(s, env)
    s = run(s, IDLE, 1.0, m, env)
    assert s.pos == (0.0, 0.0, 2.0) and s.vel == (0.0, 0.0, 0.0)
    # Pushing down or sideways on the ground does nothing.
    for cmd in (Command("vel", vel_ned_mps=(1.0, 0.0, 1.0)),
                Command("accel", acc_ned_mps2=(2.0, 0.0, 3.0))):
        s = run(s, cmd, 1.0, m, env)
        assert s.on_ground and s.pos[2] == 2.0 and s.vel == (0.0, 0.0, 0.0)
    assert attitude(s)[:2] == (0.0, 0.0)
    # Wind does not slide a vehicle standing on the ground.
    windy = Environment(ground_down_m=2.0, wind_ned_mps=(5.0, 3.0, 0.0), gust_std_mps=1.0)
    s = run(s, Command("pos", pos_ned_m=(0.0, 0.0, 2.0)), 2.0, m, windy)
    assert s.on_ground and s.pos == (0.0, 0.0, 2.0)
    # Motors off in the air: it falls and stops at the ground, never below.
    s = initial_state((0.0, 0.0, -3.0), on_ground=False, model=m, env=env)
    for _ in range(200):
        s = step(s, IDLE, DT, m, env)
        assert s.pos[2] <= 2.0
    assert s.on_ground and s.vel == (0.0, 0.0, 0.0)


# --- position controller: takeoff, hold, land -------------------------------------------------


@pytest.mark.parametrize(("personality", "kind"), ALL_MODELS)
def test_takeoff_hold_land(personality: str, kind: str) -> None:
    m = get_model(personality, kind)
    env = Environment()
    s = initial_state((5.0, -3.0, 0.0))
    takeoff = Command("pos", pos_ned_m=(5.0, -3.0, -10.0), max_speed_mps=2.0)
    climb = 0.0
    for _ in range(round(20 / DT)):
        s = step(s, takeoff, DT, m, env)
        climb = max(climb, -s.vel[2])
    assert not s.on_ground
    assert s.pos[2] == pytest.approx(-10.0, abs=0.05)
    assert climb <= 2.0 * 1.15  # PX4's velocity PI overshoots the limited setpoint ~11 %
    # Hold where it is.
    hold = Command("pos", pos_ned_m=s.pos)
    held = s.pos
    for _ in range(round(10 / DT)):
        s = step(s, hold, DT, m, env)
        assert np.linalg.norm(np.subtract(s.pos, held)) < 0.05
    # Land: aim below the ground at the land speed; touchdown detected.
    land = Command("pos", pos_ned_m=(5.0, -3.0, 1.0), max_speed_mps=0.7)
    for _ in range(round(40 / DT)):
        s = step(s, land, DT, m, env)
        assert s.pos[2] <= 0.0
        if s.on_ground:
            break
    assert s.on_ground and is_landed(s, env)
    assert s.pos == pytest.approx((5.0, -3.0, 0.0), abs=0.05)


# --- wind, gusts, noise -----------------------------------------------------------------------


def test_wind_pushes_through_drag_and_gusts_are_seeded() -> None:
    m = ideal_model(drag_per_s=0.5)
    calm = run(airborne(m), Command("accel", acc_ned_mps2=(0, 0, 0)), 20.0, m)
    assert calm.vel == pytest.approx((0.0, 0.0, 0.0))
    windy = Environment(wind_ned_mps=(3.0, -1.0, 0.0))
    s = run(airborne(m), Command("accel", acc_ned_mps2=(0, 0, 0)), 20.0, m, windy)
    assert s.vel[:2] == pytest.approx((3.0, -1.0), abs=0.01)  # drifts with the air
    # A velocity hold with an integrator rejects the steady wind.
    px4 = get_model("px4", "calibrated")
    s = run(airborne(px4), Command("vel", vel_ned_mps=(0, 0, 0)), 40.0, px4, windy)
    assert math.hypot(s.vel[0], s.vel[1]) < 0.05

    def trace(seed: int) -> np.ndarray:
        env = Environment(gust_std_mps=1.0, seed=seed)
        s = airborne(m)
        out = []
        for _ in range(500):
            s = step(s, Command("accel", acc_ned_mps2=(0, 0, 0)), DT, m, env)
            out.append(s.vel)
        return np.array(out)

    a, b, c = trace(3), trace(3), trace(4)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.1
    assert 0.2 < a[:, 0].std() < 2.0


def test_estimate_noise_is_seeded_and_sized() -> None:
    m = ideal_model()
    noise = NoiseModel(pos_std_m=0.1, vel_std_mps=0.05)
    s = airborne(m, vel=(1.0, 0.0, 0.0))
    draws = [estimate(s, noise, np.random.default_rng(7)) for _ in range(2)]
    np.testing.assert_array_equal(draws[0][0], draws[1][0])
    np.testing.assert_array_equal(draws[0][1], draws[1][1])
    rng = np.random.default_rng(8)
    errs = np.array([estimate(s, noise, rng)[1] - s.vel_ned_mps for _ in range(4000)])
    assert errs.std() == pytest.approx(0.05, rel=0.1)
    exact = estimate(s, NoiseModel.none(), rng)
    assert exact[0].tolist() == list(s.pos) and exact[1].tolist() == list(s.vel)
    # The slow walk is a function of time and seed: rms near the setting.
    walk = NoiseModel(vel_walk_std_mps=0.25, seed=2)
    ts = np.arange(0.0, 600.0, 0.1)
    vel_err = np.array([walk.estimator_error(float(t))[1] for t in ts])
    assert np.sqrt((vel_err ** 2).mean()) == pytest.approx(0.25, rel=0.3)


def test_px4_estimate_error_is_sized_and_self_consistent() -> None:
    # PX4 SIH with vehicles/px4-sih.params: EKF position error 0.04-0.075 m rms per
    # horizontal axis, velocity 0.05-0.15 m/s (five chevron vehicles' ULogs, docs/sitl.md).
    # The position walk's derivative is in the velocity error, so the reported velocity
    # integrates to the reported position.
    noise = NoiseModel.px4_sih(seed=5)
    slow = NoiseModel(pos_walk_std_m=noise.pos_walk_std_m, walk_period_s=noise.walk_period_s,
                      vel_walk_std_mps=0.0, seed=5)
    rng = np.random.default_rng(0)
    m = ideal_model()
    s = airborne(m, vel=(1.0, 0.0, 0.0))
    pos, vel, full_pos, full_vel = [], [], [], []
    for _ in range(round(300 / DT)):
        s = step(s, Command("vel", vel_ned_mps=(1.0, 0.0, 0.0)), DT, m)
        p, v = estimate(s, slow, rng)
        pos.append(p - s.pos_ned_m)
        vel.append(v - s.vel_ned_mps)
        p, v = estimate(s, noise, rng)
        full_pos.append(p - s.pos_ned_m)
        full_vel.append(v - s.vel_ned_mps)
    pe, ve = np.array(pos), np.array(vel)
    integrated = np.cumsum(ve, axis=0) * DT
    drift = (integrated - (pe - pe[0]))[:: round(4 / DT)]
    assert np.abs(np.diff(drift, axis=0)).max() < 0.005  # < 5 mm per 4 s window
    fp, fv = np.array(full_pos)[:, :2], np.array(full_vel)[:, :2]
    assert np.all((np.sqrt((fp ** 2).mean(axis=0)) > 0.04)
                  & (np.sqrt((fp ** 2).mean(axis=0)) < 0.075))
    assert np.all((np.sqrt((fv ** 2).mean(axis=0)) > 0.05)
                  & (np.sqrt((fv ** 2).mean(axis=0)) < 0.15))
    full = np.array([estimate(s, noise, rng)[1] - s.vel_ned_mps for _ in range(200)])
    assert full.std(axis=0).max() == pytest.approx(0.03, rel=0.3)  # the white part


def test_autopilot_flying_on_a_wrong_estimate_drifts() -> None:
    # The loops see vel + err: holding "zero" the true vehicle moves at -err.
    m = get_model("px4", "calibrated")
    env = Environment(estimator_error=lambda t: ((0, 0, 0), (0.3, 0.0, 0.0), (0, 0, 0)))
    s = run(airborne(m), Command("vel", vel_ned_mps=(0, 0, 0)), 30.0, m, env)
    assert s.vel[0] == pytest.approx(-0.3, abs=0.02)


# --- attitude ---------------------------------------------------------------------------------


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5, math.pi])
def test_attitude_consistent_with_horizontal_acceleration(yaw: float) -> None:
    g = 9.80665
    for a in [(1.0, 0.0, 0.0), (0.0, -2.0, 0.0), (3.0, 4.0, 0.0), (-1.0, 2.0, -1.5)]:
        s = initial_state((0, 0, -10), on_ground=False).__class__(
            pos=(0, 0, -10), thrust=a, yaw_rad=yaw, on_ground=False)
        roll, pitch, y = attitude(s)
        assert y == yaw
        # Body z axis in NED from ZYX Euler; the tilt-implied acceleration gives back a.
        cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch),
                                  math.sin(pitch), math.cos(yaw), math.sin(yaw))
        ez = (cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr)
        scale = (g - a[2]) / g
        assert -g * ez[0] / ez[2] * scale == pytest.approx(a[0], abs=1e-9)
        assert -g * ez[1] / ez[2] * scale == pytest.approx(a[1], abs=1e-9)
        if a[2] == 0.0:
            tilt = math.acos(ez[2])
            assert math.tan(tilt) == pytest.approx(math.hypot(a[0], a[1]) / g, rel=1e-9)
    # Accelerating north with yaw 0 pitches the nose down.
    s = initial_state((0, 0, -10), on_ground=False).__class__(thrust=(2.0, 0, 0),
                                                              on_ground=False)
    assert attitude(s)[1] < 0 and attitude(s)[0] == pytest.approx(0.0)


def test_ardupilot_turns_to_face_travel_px4_does_not() -> None:
    for personality, follows in (("ardupilot", True), ("px4", False)):
        m = get_model(personality, "calibrated")
        s = run(airborne(m), Command("vel", vel_ned_mps=(0.0, 2.0, 0.0)), 5.0, m)
        if follows:
            assert s.yaw_rad == pytest.approx(math.pi / 2, abs=0.1)
        else:
            assert s.yaw_rad == 0.0
    m = get_model("ardupilot", "calibrated")
    s = run(airborne(m), Command("vel", vel_ned_mps=(0.0, 2.0, 0.0), yaw_rad=-1.0), 5.0, m)
    assert s.yaw_rad == pytest.approx(-1.0, abs=1e-6)


# --- calibrated behaviour matches the reference README's headline figures ---------------------


def test_ardupilot_velocity_step_is_the_recorded_s_curve() -> None:
    m = get_model("ardupilot", "calibrated")
    s = airborne(m)
    t, v = [], []
    cmd = Command("vel", vel_ned_mps=(2.0, 0.0, 0.0))
    for _ in range(200):
        s = step(s, cmd, DT, m)
        t.append(s.time_s)
        v.append(s.vel[0])
    v_arr = np.array(v)
    t63 = t[int(np.argmax(v_arr >= 0.63 * 2.0))]
    assert t63 == pytest.approx(0.87, abs=0.1)           # README: t63 0.87 s
    assert np.diff(v_arr).max() / DT < 2.5 * 1.15          # WPNAV_ACCEL 2.5 m/s²
    # Recorded overshoot 0.4 %; the fitted model overshoots ~2 % (docs/emulator-models.md).
    assert v_arr.max() < 2.0 * 1.03
    assert v_arr[-1] == pytest.approx(2.0, abs=0.05)


def test_px4_velocity_step_has_the_slow_integrator_tail() -> None:
    m = get_model("px4", "calibrated")
    s = run(airborne(m), Command("vel", vel_ned_mps=(2.0, 0.0, 0.0)), 4.0, m)
    # README: after 4 s the estimate shows 1.58 m/s (truth 1.89; the EKF was 0.3 m/s off).
    # Without an estimator error the controller sees the truth: between the two.
    assert 1.55 < s.vel[0] < 1.8
    s = run(s, Command("vel", vel_ned_mps=(2.0, 0.0, 0.0)), 30.0, m)
    assert s.vel[0] == pytest.approx(2.0, abs=0.02)


def test_px4_accel_only_is_open_loop_against_drag() -> None:
    m = get_model("px4", "calibrated")
    s = run(airborne(m), Command("accel", acc_ned_mps2=(1.0, 0.0, 0.0)), 8.0, m)
    # Terminal velocity (gain a + trim error) / drag, not a ramp.
    expected = (1.0 * m.plant_gain + m.disturbance_mps2[0]) / m.drag_per_s
    assert s.vel[0] == pytest.approx(expected, abs=0.05)
    assert expected < 1.5  # an ideal integrator would be at 8 m/s


# --- validation and purity --------------------------------------------------------------------


def test_bad_input_is_refused_with_one_clear_message() -> None:
    with pytest.raises(PhysicsError, match="acc_ned_mps2: expected finite"):
        Command("accel", acc_ned_mps2=(float("nan"), 0, 0))
    with pytest.raises(PhysicsError, match="vel_ned_mps is required"):
        Command("vel")
    with pytest.raises(PhysicsError, match="command kind"):
        Command("warp")  # type: ignore[arg-type]
    with pytest.raises(PhysicsError, match="pos_ned_m: expected 3 numbers"):
        Command("pos", pos_ned_m=(1.0, 2.0))
    with pytest.raises(PhysicsError, match="max_speed_mps"):
        Command("pos", pos_ned_m=(1, 2, 3), max_speed_mps=float("inf"))
    m = ideal_model()
    with pytest.raises(PhysicsError, match="dt"):
        step(airborne(m), IDLE, -0.1, m)
    with pytest.raises(ModelError, match="tau_s"):
        ideal_model(tau_s=float("nan"))
    with pytest.raises(ModelError, match="unknown key 'bogus'"):
        ResponseModel.from_dict({"bogus": 1})
    with pytest.raises(ModelError, match="model: expected calibrated"):
        get_model("px4", "fancy")


def test_step_is_pure_and_models_round_trip() -> None:
    m = get_model("ardupilot", "calibrated")
    s0 = airborne(m, vel=(1.0, 0.5, 0.0))
    cmd = Command("vel_accel", vel_ned_mps=(2, 0, 0), acc_ned_mps2=(1, 0, 0))
    a, b = step(s0, cmd, 0.05, m), step(s0, cmd, 0.05, m)
    assert a == b and s0.vel == (1.0, 0.5, 0.0)
    for personality, kind in ALL_MODELS:
        model = get_model(personality, kind)
        again = ResponseModel.from_dict(json.loads(json.dumps(model.to_dict())))
        assert again == model


@pytest.mark.parametrize(("personality", "kind"), ALL_MODELS)
def test_pos_vel_accel_tracks_a_moving_reference(personality: str, kind: str) -> None:
    # A reference circling at 2 m/s (radius 5 m): after 10 s the vehicle is on it.
    m = get_model(personality, kind)
    s = airborne(m, pos=(5.0, 0.0, -20.0))
    r, w = 5.0, 0.4
    worst = 0.0
    for i in range(1, round(30 / DT) + 1):
        t = s.time_s
        ref = (r * math.cos(w * t), r * math.sin(w * t), -20.0)
        vel = (-r * w * math.sin(w * t), r * w * math.cos(w * t), 0.0)
        acc = (-r * w * w * math.cos(w * t), -r * w * w * math.sin(w * t), 0.0)
        s = step(s, Command("pos_vel_accel", pos_ned_m=ref, vel_ned_mps=vel,
                            acc_ned_mps2=acc), DT, m)
        if i * DT > 10.0:
            worst = max(worst, math.dist(s.pos, (r * math.cos(w * s.time_s),
                                                 r * math.sin(w * s.time_s), -20.0)))
    # PX4 SIH: the feed-forward covers the path's acceleration but not the 1 /s drag (2 m/s²
    # at 2 m/s), so the slow PI leaves about a metre (the recorded ramp g ended 0.5 m/s short).
    assert worst < (1.3 if (personality, kind) == ("px4", "calibrated") else 0.3)


@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
def test_position_hold_rejects_steady_wind(personality: str) -> None:
    m = get_model(personality, "calibrated")
    env = Environment(wind_ned_mps=(0.0, 4.0, 0.0))
    s = airborne(m)
    hold = Command("pos", pos_ned_m=s.pos)
    s = run(s, hold, 60.0, m, env)
    assert math.dist(s.pos, (0.0, 0.0, -50.0)) < 0.05
    assert s.thrust[1] == pytest.approx(-4.0 * m.drag_per_s, rel=0.05)  # leaning into it
    assert attitude(s)[0] < 0  # yaw 0: rolled left (west) against an eastward wind

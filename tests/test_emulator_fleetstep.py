"""The vectorised step (sim_bridge.fleetstep / fleetplant) gives the scalar step's states.

For the families in use (ideal, px4, ardupilot: both personalities' calibrated and ideal
models) a fleet of plants in every situation — standing idle, on the ground with a command,
climbing off it, landing onto it, hovering, flying every command kind with and without speed
limit, yaw and feed-forward, switching kinds (ArduPilot's re-init), falling with the motors off,
in a steady wind — is stepped both ways for a few seconds: by ``physics.step`` one by one, and
bound to one ``FleetPhysics``, mixed models in one batch, at the server's 0.01 s and at a dt
that needs sub-steps. Every field of every state must agree to float tolerance at every step.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from sim_bridge import physics
from sim_bridge.fleetplant import FleetPhysics, bind
from sim_bridge.physics import Command, initial_state, replace_state
from sim_bridge.plant import IDLE, Plant

MODELS = [("px4", "calibrated"), ("px4", "ideal"), ("ardupilot", "calibrated"),
          ("ardupilot", "ideal")]


@functools.cache
def _command(i: int, seg: int) -> Command:
    """Vehicle i's command in its seg-th 0.7 s: every kind in turn, from a different one."""
    r = np.random.default_rng(1000 * i + seg)
    k = (i + seg) % 9
    p = r.uniform(-8, 8, 3) + np.array([0.0, 0.0, -6.0])
    v = r.uniform(-3, 3, 3)
    a = r.uniform(-2, 2, 3)
    yaw = float(r.uniform(-3, 3)) if i % 3 == 0 else None
    return [IDLE,
            Command("accel", acc_ned_mps2=a, yaw_rad=yaw),
            Command("vel", vel_ned_mps=v),
            Command("vel_accel", vel_ned_mps=v, acc_ned_mps2=a),
            Command("pos", pos_ned_m=p, max_speed_mps=float(r.uniform(0.5, 4))),
            Command("pos", pos_ned_m=(p[0], p[1], 1.0), max_speed_mps=0.7),    # land
            Command("pos_vel_accel", pos_ned_m=p, vel_ned_mps=v, acc_ned_mps2=a, yaw_rad=yaw),
            Command("pos_vel_accel", pos_ned_m=p, vel_ned_mps=v),
            Command("pos", pos_ned_m=p)][k]


def _start(i: int, model: physics.ResponseModel) -> physics.VehicleState:
    r = np.random.default_rng(i)
    kind = (i // len(MODELS)) % 4     # every model from every start
    if kind == 0:
        return initial_state((0.0, 0.0, 0.0))                        # on the ground
    if kind == 1:
        return initial_state(r.uniform(-5, 5, 3) - (0, 0, 8), r.uniform(-2, 2, 3),
                             on_ground=False, model=model, yaw_rad=float(r.uniform(-3, 3)))
    if kind == 2:
        return initial_state((1.0, 2.0, -0.01), (0.0, 0.0, 0.3), on_ground=False, model=model)
    return initial_state((0.0, 0.0, -10.0), on_ground=False, model=model)  # hover


def _close(a: physics.VehicleState, b: physics.VehicleState, where: str) -> None:
    for f in ("pos", "vel", "acc", "thrust", "delay", "lag", "integ", "kin_pos", "kin_vel",
              "kin_acc"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-9, atol=1e-9,
                                   err_msg=f"{where}: {f}")
    assert math.isclose(a.time_s, b.time_s, abs_tol=1e-12), where
    assert math.isclose(math.cos(a.yaw_rad - b.yaw_rad), 1.0, abs_tol=1e-12), where
    assert (a.on_ground, a.kin_valid, a.mode) == (b.on_ground, b.kin_valid, b.mode), where


@pytest.mark.parametrize("dt", [0.01, 0.05])
def test_vectorised_step_gives_the_scalar_states(dt: float) -> None:
    plants = []
    for i in range(32):
        personality, kind = MODELS[i % len(MODELS)]
        wind = (2.0, -1.0, 0.0) if i % 5 == 0 else (0.0, 0.0, 0.0)
        p = Plant(personality, kind, wind_ned_mps=wind)
        p.state = _start(i, p.model)
        plants.append(p)
    ref = [p.state for p in plants]
    fleet = FleetPhysics(plants)
    seen = {"ground": 0, "air": 0, "touchdown": 0, "liftoff": 0}
    steps = round(3.5 / dt)
    for k in range(steps):
        t = k * dt
        for i, p in enumerate(plants):
            cmd = _command(i, int(t / 0.7))
            before = ref[i]
            ref[i] = physics.step(ref[i], cmd, dt, p.model, p.env)
            p.step(cmd, dt)
            seen["ground" if ref[i].on_ground else "air"] += 1
            if ref[i].on_ground and not before.on_ground:
                seen["touchdown"] += 1
            if before.on_ground and not ref[i].on_ground:
                seen["liftoff"] += 1
        fleet.step(dt)
        for i, p in enumerate(plants):
            _close(p.state, ref[i], f"vehicle {i} {MODELS[i % 4]} step {k}")
    assert all(n > 0 for n in seen.values()), seen   # every situation was stepped


def test_plants_read_their_rows_and_unbind_back() -> None:
    plants = [Plant("px4", "ideal") for _ in range(40)]
    assert bind(plants[:3]) is None                     # too few to be worth it
    fleet = bind(plants)
    assert fleet is not None and all(p._fleet is fleet for p in plants)
    up = Command("vel", vel_ned_mps=(1.0, -0.5, -1.0))
    plants[7].state = replace_state(initial_state((0, 0, -5.0), on_ground=False), yaw_rad=0.3)
    for _ in range(30):
        for p in plants:
            p.step(up, 0.01)
        fleet.step(0.01)
    # A PARAM_SET replaces a plant's model (PX4's gains): the next step flies the new one.
    q = plants[3]
    q.model = q.model.replace(vel_p_xy=7.5, max_speed_xy_mps=0.8)
    want = physics.step(q.state, up, 0.01, q.model, q.env)
    for p in plants:
        p.step(up, 0.01)
    fleet.step(0.01)
    _close(q.state, want, "after a model change")
    p = plants[7]
    s = p.state
    np.testing.assert_array_equal(p.pos_ned_m, s.pos)
    np.testing.assert_array_equal(p.vel_ned_mps, s.vel)
    assert p.on_ground is False and p.yaw_rad == s.yaw_rad
    assert p.estimate_lists() == (list(s.pos), list(s.vel))
    fleet.unbind()
    assert p._fleet is None and p.state == s
    p.step(up, 0.01)                                     # scalar again
    assert p.state.time_s > s.time_s


def test_noisy_or_gusty_plants_keep_the_scalar_step() -> None:
    plants = [Plant("px4", "calibrated", noise="sitl", seed=i) for i in range(20)]
    plants += [Plant("px4", "calibrated", gust_std_mps=1.0) for _ in range(20)]
    plants += [Plant("px4", "calibrated") for _ in range(40)]
    fleet = bind(plants)
    assert fleet is not None and len(fleet.plants) == 40
    assert all(p._fleet is None for p in plants[:40])

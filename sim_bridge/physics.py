"""Emulator physics: a pure, NED, per-vehicle ``step(state, command, dt, model, env)``.

No sockets, no clock, no global state: ``step`` returns a new :class:`VehicleState`. The
MAVLink layer (personalities) decides *which* :class:`Command` applies (OFFBOARD/GUIDED rules,
takeoff, land, RTL, hold) and calls ``step`` at its own rate; this module decides how the
airframe responds, through a :class:`~sim_bridge.models.ResponseModel`.

Signal chain of one step (per sub-step of at most ``model.max_substep_s``)::

    command --autopilot loop (model.family)--> a_des --caps--> delay stage --lag tau-->
        thrust (gravity-compensated rotor acceleration, what the tilt shows)
    dv/dt = plant_gain*thrust + disturbance + drag*(wind - v)        (semi-implicit drag)
    then speed caps, ground contact, yaw.

The pieces live one concern per module, and this one re-exports their public names (so
``from sim_bridge.physics import Command, Environment, ...`` keeps working):
``sim_bridge.state`` (:class:`Command`, :class:`VehicleState`, the conventions),
``sim_bridge.environment`` (wind, gusts, :class:`NoiseModel`, :func:`estimate`),
``sim_bridge.control_loops`` (the autopilot loop of each family) and ``sim_bridge.models``
(the numbers). This module holds the step itself and what reads a state (attitude, landed).

Conventions: NED, metres, seconds; vectors in the state are ``(3,)`` tuples of floats (the hot
path stays in Python floats, ~10x cheaper than 3-element numpy arrays); the ``*_ned_*``
properties give fresh ``np.ndarray`` copies. ``z`` grows downwards; the ground is at
``env.ground_down_m`` (0 = the home altitude).

Autopilot loops by command kind (details per family in ``models.py`` and docs/emulator-models.md):

* ``idle``: motors off. On the ground: stays put, controller state reset. In the air: free fall
  with drag (the personality should never do this on purpose).
* ``accel``: acceleration-only setpoint (ideal: passes through; ardupilot: jerk-limited
  kinematic target tracked in closed loop; px4: open-loop tilt).
* ``vel`` / ``vel_accel``: velocity (+ feed-forward acceleration) setpoint.
* ``pos`` (+ ``max_speed_mps`` for takeoff/land/RTL/hold) and ``pos_vel_accel``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from sim_bridge.control_loops import CONTROLLERS, clip_xy, sqrt_controller
from sim_bridge.environment import DEFAULT_ENV, Environment, NoiseModel, estimate
from sim_bridge.models import ResponseModel
from sim_bridge.state import (
    COMMAND_KINDS,
    GRAVITY_MPS2,
    IDLE,
    TOUCHDOWN_HEIGHT_M,
    ZERO,
    Command,
    CommandKind,
    PhysicsError,
    Vec3,
    VehicleState,
    vec3,
)

# The names this module has always offered (tests, benchmarks and the docs import them from
# here); they live in the modules above.
__all__ = [
    "COMMAND_KINDS", "DEFAULT_ENV", "GRAVITY_MPS2", "IDLE", "TOUCHDOWN_HEIGHT_M", "ZERO",
    "Command", "CommandKind", "Environment", "NoiseModel", "PhysicsError", "ResponseModel",
    "Vec3", "VehicleState", "attitude", "estimate", "height_m", "initial_state", "is_landed",
    "replace_state", "sqrt_controller", "step",
]


def initial_state(pos_ned_m: Sequence[float] | np.ndarray = ZERO,
                  vel_ned_mps: Sequence[float] | np.ndarray = ZERO, *, yaw_rad: float = 0.0,
                  on_ground: bool | None = None, time_s: float = 0.0,
                  model: ResponseModel | None = None,
                  env: Environment | None = None) -> VehicleState:
    """A state at ``pos_ned_m`` moving at ``vel_ned_mps``.

    ``on_ground`` defaults to "at (or below) the ground and not moving". An airborne state is
    trimmed for ``model``: the velocity integrator already cancels the airframe disturbance and
    the rotors produce it, so a hover stays a hover (as after a real take-off).
    """
    pos = vec3(pos_ned_m, "pos_ned_m")
    vel = vec3(vel_ned_mps, "vel_ned_mps")
    assert pos is not None and vel is not None
    ground = (env or DEFAULT_ENV).ground_down_m
    if on_ground is None:
        on_ground = pos[2] >= ground - 1e-6 and vel == ZERO
    if on_ground:
        return VehicleState(time_s=time_s, pos=(pos[0], pos[1], max(pos[2], ground)),
                            yaw_rad=yaw_rad, on_ground=True)
    dist = model.disturbance_mps2 if model is not None else ZERO
    gain = model.plant_gain if model is not None and model.plant_gain > 0 else 1.0
    trim = (-dist[0], -dist[1], -dist[2])
    lag = (trim[0] / gain, trim[1] / gain, trim[2] / gain)
    return VehicleState(time_s=time_s, pos=pos, vel=vel, thrust=trim, yaw_rad=yaw_rad,
                        on_ground=False, delay=lag, lag=lag, integ=trim, mode="vel")


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _substep(s: VehicleState, cmd: Command, h: float, m: ResponseModel,
             env: Environment) -> VehicleState:
    ground = env.ground_down_m
    t_next = s.time_s + h
    if cmd.kind == "idle":
        if s.on_ground:
            return VehicleState(time_s=t_next, pos=s.pos, yaw_rad=s.yaw_rad, on_ground=True)
        # Motors off in the air: ballistic with drag.
        a_des = ZERO
        integ, kin_valid, kp, kv, ka = ZERO, False, ZERO, ZERO, ZERO
        d = lag = thrust = (0.0, 0.0, env.gravity_mps2)
        force = thrust
        stuck = False
    else:
        est = env.estimator_error
        if est is not None:
            pe, ve, te = est(s.time_s)
            p, v = s.pos, s.vel
            seen_pos = (p[0] + pe[0], p[1] + pe[1], p[2] + pe[2])
            seen_vel = (v[0] + ve[0], v[1] + ve[1], v[2] + ve[2])
        else:
            seen_pos, seen_vel, te = s.pos, s.vel, ZERO
        a_des, integ, kin_valid, kp, kv, ka = CONTROLLERS[m.family](s, seen_pos, seen_vel, cmd,
                                                                      h, m)
        ax, ay = clip_xy(a_des[0], a_des[1], m.max_accel_xy_mps2)
        az = max(-m.max_accel_z_mps2, min(m.max_accel_z_mps2, a_des[2]))
        # Horizontal (tilt) and vertical (collective thrust) each through its own delay
        # stage and lag (ResponseModel.tau_z_s).
        dz_s, tz_s = m.lag_z_s
        d0 = s.delay
        if m.delay_s > 0:
            e = math.exp(-h / m.delay_s)
            dx, dy = ax + (d0[0] - ax) * e, ay + (d0[1] - ay) * e
        else:
            dx, dy = ax, ay
        dz = az + (d0[2] - az) * math.exp(-h / dz_s) if dz_s > 0 else az
        d = (dx, dy, dz)
        l0 = s.lag
        if m.tau_s > 0:
            e = math.exp(-h / m.tau_s)
            c = m.tau_s / h * (1.0 - e)  # mean of the exponential over the step (exact)
            lx, ly = d[0] + (l0[0] - d[0]) * e, d[1] + (l0[1] - d[1]) * e
            mx, my = d[0] + (l0[0] - d[0]) * c, d[1] + (l0[1] - d[1]) * c
        else:
            lx, mx, ly, my = d[0], d[0], d[1], d[1]
        if tz_s > 0:
            e = math.exp(-h / tz_s)
            c = tz_s / h * (1.0 - e)
            lz, mz = d[2] + (l0[2] - d[2]) * e, d[2] + (l0[2] - d[2]) * c
        else:
            lz = mz = d[2]
        lag, mean = (lx, ly, lz), (mx, my, mz)
        g = m.plant_gain
        thrust = (g * lag[0], g * lag[1], g * lag[2])
        dist = m.disturbance_mps2
        # Rotors not lifting: nothing (trim, estimator error, wind) moves a vehicle that
        # stands on the ground.
        stuck = s.on_ground and mean[2] >= 0.0
        if stuck:
            force = ZERO
        else:
            force = (g * mean[0] + dist[0] + te[0], g * mean[1] + dist[1] + te[1],
                     g * mean[2] + dist[2] + te[2])
    # Plant: semi-implicit linear drag relative to the air.
    k = m.drag_per_s
    v0, p0 = s.vel, s.pos
    if stuck:
        vx = vy = vz = 0.0
    elif k > 0:
        w = env.wind_at(s.time_s)
        den = 1.0 + k * h
        vx = (v0[0] + h * (force[0] + k * w[0])) / den
        vy = (v0[1] + h * (force[1] + k * w[1])) / den
        vz = (v0[2] + h * (force[2] + k * w[2])) / den
    else:
        vx, vy, vz = v0[0] + h * force[0], v0[1] + h * force[1], v0[2] + h * force[2]
    # Speed caps. The climb and descent limits are the airframe's only in the ideal model;
    # the autopilots apply theirs in their loops (control_loops: PX4 to the whole velocity
    # setpoint, ArduPilot to the position correction only), and a feed-forward velocity or an
    # acceleration setpoint takes the real vehicle past them (measured: ArduCopter descended
    # at 2.03 m/s with WPNAV_SPEED_DN 1.5 m/s, tests/data/sitl-ardupilot-vertical.npz).
    vx, vy = clip_xy(vx, vy, m.max_speed_xy_mps)
    if cmd.kind != "idle" and m.family == "ideal":
        vz = max(-m.max_speed_up_mps, min(m.max_speed_down_mps, vz))
    px = p0[0] + 0.5 * (v0[0] + vx) * h
    py = p0[1] + 0.5 * (v0[1] + vy) * h
    pz = p0[2] + 0.5 * (v0[2] + vz) * h
    acc = ((vx - v0[0]) / h, (vy - v0[1]) / h, (vz - v0[2]) / h)
    # Ground contact: cannot go below; on the ground everything stops.
    on_ground = False
    if pz >= ground or (pz >= ground - TOUCHDOWN_HEIGHT_M and vz >= 0.0
                        and (s.on_ground or force[2] >= 0.0)):
        on_ground = True
        pz = ground
        vx = vy = vz = 0.0
        acc = ZERO
        # Standing on the ground the airframe is level whatever the loops ask.
        thrust = d = lag = ZERO
        # A vehicle standing on the ground neither winds up its integrators nor keeps a
        # kinematic target running away from it.
        integ, kin_valid = ZERO, False
    # Yaw.
    yaw = s.yaw_rad
    target = cmd.yaw_rad
    if target is None and m.yaw_follows_travel and not on_ground:
        if vx * vx + vy * vy > m.yaw_follow_min_speed_mps ** 2:
            target = math.atan2(vy, vx)
    if target is not None and not on_ground:
        err = _wrap_pi(target - yaw)
        r = m.yaw_rate_max_radps * h
        yaw = _wrap_pi(yaw + max(-r, min(r, err)))
    return VehicleState(time_s=t_next, pos=(px, py, pz), vel=(vx, vy, vz), acc=acc,
                        thrust=thrust, yaw_rad=yaw, on_ground=on_ground, delay=d, lag=lag,
                        integ=integ, kin_valid=kin_valid, kin_pos=kp, kin_vel=kv,
                        kin_acc=ka, mode=cmd.kind)


def step(state: VehicleState, command: Command, dt: float, model: ResponseModel,
         env: Environment = DEFAULT_ENV) -> VehicleState:
    """Advance ``state`` by ``dt`` seconds under ``command``; returns a new state.

    ``dt`` is split into equal sub-steps of at most ``model.max_substep_s`` (the command is
    held over ``dt``). Pure: same inputs, same output. Raises :class:`PhysicsError` for a
    negative or non-finite ``dt``.
    """
    if not (dt >= 0.0 and math.isfinite(dt)):
        raise PhysicsError(f"dt: expected a finite number >= 0 (got {dt!r})")
    if dt == 0.0:
        return state
    n = 1 if dt <= model.max_substep_s else math.ceil(dt / model.max_substep_s - 1e-9)
    h = dt / n
    if command.kind == "idle" and state.on_ground:
        # Motors off on the ground: every sub-step gives this (what _substep returns); the
        # common case of a fleet waiting on the ground, without n calls.
        t = state.time_s
        for _ in range(n):
            t += h
        return VehicleState(time_s=t, pos=state.pos, yaw_rad=state.yaw_rad, on_ground=True)
    for _ in range(n):
        state = _substep(state, command, h, model, env)
    return state


def attitude(state: VehicleState, gravity_mps2: float = GRAVITY_MPS2) -> tuple[float, float,
                                                                               float]:
    """(roll, pitch, yaw) in rad, ZYX Euler, consistent with the rotor acceleration.

    The thrust axis points along ``(0, 0, -g) + thrust`` (NED); seen in the heading frame
    (forward, right), pitch = atan2(-a_fwd, g - a_down) and roll = asin(a_right / |f|), so
    that ``tilt-implied a = -g (R e_z)_NE / (R e_z)_D`` gives back the horizontal thrust
    acceleration exactly (as the reference README computes it).
    """
    ax, ay, az = state.thrust
    yaw = state.yaw_rad
    c, s = math.cos(yaw), math.sin(yaw)
    fwd = c * ax + s * ay
    right = -s * ax + c * ay
    down = gravity_mps2 - az
    n = math.sqrt(fwd * fwd + right * right + down * down)
    if n < 1e-9:
        return 0.0, 0.0, yaw
    return math.asin(max(-1.0, min(1.0, right / n))), math.atan2(-fwd, down), yaw


def height_m(state: VehicleState, env: Environment = DEFAULT_ENV) -> float:
    """Height above the ground, m (positive up)."""
    return env.ground_down_m - state.pos[2]


def is_landed(state: VehicleState, env: Environment = DEFAULT_ENV, *,
              height_tol_m: float = 0.05, speed_tol_mps: float = 0.2) -> bool:
    """Landed detector for the personalities (auto-disarm, EXTENDED_SYS_STATE landed_state):
    on the ground, or within ``height_tol_m`` of it and slower than ``speed_tol_mps``."""
    if state.on_ground:
        return True
    v = state.vel
    return (height_m(state, env) <= height_tol_m
            and v[0] * v[0] + v[1] * v[1] + v[2] * v[2] < speed_tol_mps ** 2)


def replace_state(state: VehicleState, **changes: object) -> VehicleState:
    """A copy of ``state`` with fields changed (e.g. teleport for tests or --offset)."""
    return replace(state, **changes)  # type: ignore[arg-type]


def _bench(n: int = 20000) -> None:
    """``python -m sim_bridge.physics``: CPU time per step() / estimate() call, one vehicle."""
    import time

    from sim_bridge.models import get_model

    cmds = {"accel": Command("accel", acc_ned_mps2=(0.5, -0.2, 0.0)),
            "vel": Command("vel", vel_ned_mps=(1.0, 0.5, 0.0)),
            "pos": Command("pos", pos_ned_m=(10.0, 5.0, -10.0), max_speed_mps=3.0)}
    print(f"CPU us per call (time.process_time, {n} calls, dt 0.01 s)")
    print(f"{'model':<22}{'env':<18}" + "".join(f"{k:>8}" for k in cmds))
    for personality in ("px4", "ardupilot"):
        noise = (NoiseModel.px4_sih(1) if personality == "px4" else NoiseModel.ardupilot_sitl(1))
        for kind in ("calibrated", "ideal"):
            m = get_model(personality, kind)
            for env_name, env in (("plain", DEFAULT_ENV),
                                  ("estimator_error", Environment(
                                      estimator_error=noise.estimator_error))):
                row = []
                for c in cmds.values():
                    s = initial_state((0, 0, -10), on_ground=False, model=m)
                    t0 = time.process_time()
                    for _ in range(n):
                        s = step(s, c, 0.01, m, env)
                    row.append((time.process_time() - t0) / n * 1e6)
                print(f"{personality + '/' + kind:<22}{env_name:<18}"
                      + "".join(f"{x:>8.1f}" for x in row))
    s = initial_state((0, 0, -10), on_ground=False)
    rng = np.random.default_rng(0)
    noise = NoiseModel.px4_sih(1)
    t0 = time.process_time()
    for i in range(n):
        estimate(replace(s, time_s=i * 0.02), noise, rng)
    print(f"estimate(px4_sih), new instant each call (incl. a state copy): "
          f"{(time.process_time() - t0) / n * 1e6:.1f} us")
    t0 = time.process_time()
    for _ in range(n):
        attitude(s)
    print(f"attitude(): {(time.process_time() - t0) / n * 1e6:.1f} us")


if __name__ == "__main__":
    _bench()

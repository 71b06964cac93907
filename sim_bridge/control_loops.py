"""The autopilot's loops inside the physics, one per model family (ideal, px4, ardupilot).

Each ``_ctl_*`` turns a :class:`~sim_bridge.state.Command` into the desired acceleration
``a_des`` for one sub-step, from what the autopilot sees (position and velocity, NED) and its
controller state in the :class:`~sim_bridge.state.VehicleState`; :data:`CONTROLLERS` maps
``ResponseModel.family`` to it. Families in detail: ``models.py`` and
docs/emulator-models.md. Pure functions over Python floats (the step's hot path).
"""

from __future__ import annotations

import math

from sim_bridge.models import ResponseModel
from sim_bridge.state import ZERO, Command, Vec3, VehicleState


def sqrt_controller(error: float, p: float, accel_limit: float, dt: float) -> float:
    """ArduPilot's sqrt controller: linear (gain ``p``) near zero, ``sqrt(2 a |e|)`` far away.

    Gives the velocity that brings ``error`` to zero without exceeding ``accel_limit``; never
    more than ``|error|/dt`` so it does not step past the target in one sample.
    """
    if accel_limit <= 0:
        out = error * p
    elif p <= 0:
        out = math.copysign(math.sqrt(2.0 * accel_limit * abs(error)), error)
    else:
        linear = accel_limit / (p * p)
        if error > linear:
            out = math.sqrt(2.0 * accel_limit * (error - 0.5 * linear))
        elif error < -linear:
            out = -math.sqrt(2.0 * accel_limit * (-error - 0.5 * linear))
        else:
            out = error * p
    if dt > 0:
        lim = abs(error) / dt
        out = max(-lim, min(lim, out))
    return out


def clip_xy(x: float, y: float, limit: float) -> tuple[float, float]:
    """``(x, y)`` scaled down to length ``limit`` if longer (a horizontal cap)."""
    n2 = x * x + y * y
    if n2 > limit * limit and n2 > 0:
        s = limit / math.sqrt(n2)
        return x * s, y * s
    return x, y


def _speed_limits(model: ResponseModel, cmd: Command) -> tuple[float, float, float]:
    """(horizontal, up, down) speed limits for position commands."""
    h, up, down = model.max_speed_xy_mps, model.max_speed_up_mps, model.max_speed_down_mps
    if cmd.max_speed_mps is not None:
        m = cmd.max_speed_mps
        h, up, down = min(h, m), min(up, m), min(down, m)
    return h, up, down


def _pos_to_vel(model: ResponseModel, cmd: Command, pos: Vec3, h: float,
                use_sqrt: bool) -> Vec3:
    """Velocity setpoint from a position setpoint (+ its velocity feed-forward), limited."""
    p = cmd._pos
    assert p is not None
    ex, ey, ez = p[0] - pos[0], p[1] - pos[1], p[2] - pos[2]
    if use_sqrt:
        vx = sqrt_controller(ex, model.pos_p_xy, model.shape_accel_xy_mps2, h)
        vy = sqrt_controller(ey, model.pos_p_xy, model.shape_accel_xy_mps2, h)
        vz = sqrt_controller(ez, model.pos_p_z, model.shape_accel_z_mps2, h)
    else:
        vx, vy, vz = model.pos_p_xy * ex, model.pos_p_xy * ey, model.pos_p_z * ez
    vmax, up, down = _speed_limits(model, cmd)
    vx, vy = clip_xy(vx, vy, vmax)
    vz = max(-up, min(down, vz))
    if cmd.kind == "pos_vel_accel" and cmd._vel is not None:
        vx, vy, vz = vx + cmd._vel[0], vy + cmd._vel[1], vz + cmd._vel[2]
    return (vx, vy, vz)


def _move_toward(value: float, target: float, max_delta: float) -> float:
    d = target - value
    if d > max_delta:
        return value + max_delta
    if d < -max_delta:
        return value - max_delta
    return target


def _clamp_integ(i: float, lim: float) -> float:
    return max(-lim, min(lim, i))


# ---------------------------------------------------------------------------------------------
# Autopilot families: each returns (a_des, integ, kin_valid, kin_pos, kin_vel, kin_acc).

_Ctl = tuple[Vec3, Vec3, bool, Vec3, Vec3, Vec3]


def _ctl_ideal(s: VehicleState, pos: Vec3, vel: Vec3, cmd: Command, h: float,
               m: ResponseModel) -> _Ctl:
    kind = cmd.kind
    if kind == "accel":
        a = cmd._acc
        assert a is not None
        return a, s.integ, False, ZERO, ZERO, ZERO
    if kind in ("pos", "pos_vel_accel"):
        vsp = _pos_to_vel(m, cmd, pos, h, use_sqrt=(kind == "pos"))
    else:
        vsp = cmd._vel  # type: ignore[assignment]
    ff = cmd._acc if (kind in ("vel_accel", "pos_vel_accel") and cmd._acc is not None) else ZERO
    v = vel
    a = (ff[0] + m.vel_p_xy * (vsp[0] - v[0]),
         ff[1] + m.vel_p_xy * (vsp[1] - v[1]),
         ff[2] + m.vel_p_z * (vsp[2] - v[2]))
    return a, s.integ, False, ZERO, ZERO, ZERO


def _ctl_px4(s: VehicleState, pos: Vec3, vel: Vec3, cmd: Command, h: float,
             m: ResponseModel) -> _Ctl:
    kind = cmd.kind
    integ = s.integ
    if kind == "accel":
        a = cmd._acc
        assert a is not None
        if m.integrator_in_accel == "reset":
            integ = ZERO
        elif m.integrator_in_accel == "keep":
            a = (a[0] + integ[0], a[1] + integ[1], a[2] + integ[2])
        return a, integ, False, ZERO, ZERO, ZERO
    if kind in ("pos", "pos_vel_accel"):
        vsp = _pos_to_vel(m, cmd, pos, h, use_sqrt=False)
    else:
        vsp = cmd._vel  # type: ignore[assignment]
    # PositionControl::_positionControl: the whole vertical velocity setpoint (correction +
    # feed-forward) within MPC_Z_VEL_MAX_UP / _DN; the airframe itself has no such cap.
    _, up, down = _speed_limits(m, cmd)
    vsp = (vsp[0], vsp[1], max(-up, min(down, vsp[2])))
    ff = cmd._acc if (kind in ("vel_accel", "pos_vel_accel") and cmd._acc is not None) else ZERO
    v, acc = vel, s.acc
    lim = m.integ_limit_mps2
    ex, ey, ez = vsp[0] - v[0], vsp[1] - v[1], vsp[2] - v[2]
    ix = _clamp_integ(integ[0] + m.vel_i_xy * ex * h, lim)
    iy = _clamp_integ(integ[1] + m.vel_i_xy * ey * h, lim)
    iz = _clamp_integ(integ[2] + m.vel_i_z * ez * h, lim)
    a = (ff[0] + m.vel_p_xy * ex + ix - m.vel_d_xy * acc[0],
         ff[1] + m.vel_p_xy * ey + iy - m.vel_d_xy * acc[1],
         ff[2] + m.vel_p_z * ez + iz - m.vel_d_z * acc[2])
    return a, (ix, iy, iz), False, ZERO, ZERO, ZERO


def _ctl_ardupilot(s: VehicleState, pos: Vec3, vel: Vec3, cmd: Command, h: float,
                   m: ResponseModel) -> _Ctl:
    kind = cmd.kind
    integ = s.integ
    if not s.kin_valid or (m.reinit_on_kind_change and kind != s.mode):
        # AC_PosControl::init_*_controller: target = current state, desired accel zero, the
        # velocity integrator takes over the current rotor acceleration (no jump).
        kp, kv, ka = pos, vel, ZERO
        integ = s.thrust
    else:
        kp, kv, ka = s.kin_pos, s.kin_vel, s.kin_acc
    jx, jz = m.jerk_xy_mps3 * h, m.jerk_z_mps3 * h
    if kind == "accel":
        a_in = cmd._acc
        assert a_in is not None
        ka = (_move_toward(ka[0], a_in[0], jx), _move_toward(ka[1], a_in[1], jx),
              _move_toward(ka[2], a_in[2], jz))
    else:
        if kind in ("pos", "pos_vel_accel"):
            vin = _pos_to_vel(m, cmd, kp, h, use_sqrt=True)
        else:
            vin = cmd._vel  # type: ignore[assignment]
        ff = cmd._acc if (kind != "pos" and cmd._acc is not None) else ZERO
        axy, az = m.shape_accel_xy_mps2, m.shape_accel_z_mps2
        kxy = m.jerk_xy_mps3 / axy if axy > 0 else 0.0
        kz = m.jerk_z_mps3 / az if az > 0 else 0.0
        new = []
        for i in range(3):
            amax, k, jd = (az, kz, jz) if i == 2 else (axy, kxy, jx)
            tgt = sqrt_controller(vin[i] - kv[i], k, m.jerk_z_mps3 if i == 2 else m.jerk_xy_mps3,
                                  h)
            tgt = max(-amax, min(amax, tgt)) + ff[i]
            new.append(_move_toward(ka[i], tgt, jd))
        ka = (new[0], new[1], new[2])
    hh = 0.5 * h * h
    kp = (kp[0] + kv[0] * h + ka[0] * hh, kp[1] + kv[1] * h + ka[1] * hh,
          kp[2] + kv[2] * h + ka[2] * hh)
    kv = (kv[0] + ka[0] * h, kv[1] + ka[1] * h, kv[2] + ka[2] * h)
    # Tracking loop: position P (into a velocity correction), velocity PID, accel feed-forward.
    p, v, acc = pos, vel, s.acc
    lim = m.integ_limit_mps2
    out = []
    ints = []
    for i in range(3):
        pp, vp, vi, vd = ((m.pos_p_z, m.vel_p_z, m.vel_i_z, m.vel_d_z) if i == 2 else
                          (m.pos_p_xy, m.vel_p_xy, m.vel_i_xy, m.vel_d_xy))
        ev = kv[i] + pp * (kp[i] - p[i]) - v[i]
        ii = _clamp_integ(integ[i] + vi * ev * h, lim)
        ints.append(ii)
        out.append(m.accel_ff_gain * ka[i] + vp * ev + ii + vd * (ka[i] - acc[i]))
    return ((out[0], out[1], out[2]), (ints[0], ints[1], ints[2]), True, kp, kv, ka)


CONTROLLERS = {"ideal": _ctl_ideal, "px4": _ctl_px4, "ardupilot": _ctl_ardupilot}

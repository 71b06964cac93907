"""``physics.step`` for many vehicles at once: the same equations on (n,) and (n, 3) arrays.

The scalar :func:`sim_bridge.physics.step` stays the reference: this module repeats its
signal chain line for line (same operations in the same order, so the states agree to the
last bits in practice and to float tolerance by contract; tests/test_emulator_fleetstep.py
compares every field for the ideal, px4 and ardupilot families, every command kind, on the
ground and in the air). Branches become masks: every row runs every family's loop and
``np.where`` keeps its own (cheaper than Python per vehicle from a few dozen vehicles up).

Only a *plain* environment is vectorised: no estimator error (``--noise sitl``, the jump
fault) and no gusts (a steady wind is fine). :class:`sim_bridge.fleetplant.FleetPhysics`
decides which vehicles qualify; the others keep the scalar step.

State arrays (:data:`VEC_FIELDS` (n, 3), :data:`SCALAR_FIELDS` (n,)) mirror
:class:`~sim_bridge.physics.VehicleState`; ``mode`` is the index of the command kind in
:data:`~sim_bridge.physics.COMMAND_KINDS`. Commands are arrays too (:class:`Commands`), the
model's numbers one column per field (:func:`model_row`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_bridge.models import ResponseModel
from sim_bridge.state import COMMAND_KINDS, TOUCHDOWN_HEIGHT_M, Command

VEC_FIELDS = ("pos", "vel", "acc", "thrust", "delay", "lag", "integ", "kin_pos", "kin_vel",
              "kin_acc")
SCALAR_FIELDS = ("time_s", "yaw_rad", "on_ground", "kin_valid", "mode")
KIND = {k: i for i, k in enumerate(COMMAND_KINDS)}
IDLE, ACCEL, VEL, VEL_ACCEL, POS, PVA = (KIND[k] for k in COMMAND_KINDS)
FAMILY = {"ideal": 0, "px4": 1, "ardupilot": 2}
INTEG_IN_ACCEL = {"drop": 0, "reset": 1, "keep": 2}

#: Model numbers used by the step, in column order of :func:`model_row`.
MODEL_FIELDS = ("tau_s", "delay_s", "plant_gain", "drag_per_s", "max_accel_xy_mps2",
                "max_accel_z_mps2", "max_speed_xy_mps", "max_speed_up_mps",
                "max_speed_down_mps", "pos_p_xy", "pos_p_z", "vel_p_xy", "vel_i_xy",
                "vel_d_xy", "vel_p_z", "vel_i_z", "vel_d_z", "integ_limit_mps2",
                "jerk_xy_mps3", "jerk_z_mps3", "shape_accel_xy_mps2", "shape_accel_z_mps2",
                "accel_ff_gain", "yaw_follow_min_speed_mps", "yaw_rate_max_radps",
                "dist_n", "dist_e", "dist_d", "family", "integrator_in_accel",
                "reinit_on_kind_change", "yaw_follows_travel", "delay_z_eff", "tau_z_eff")
_COL = {name: i for i, name in enumerate(MODEL_FIELDS)}


def model_row(m: ResponseModel) -> list[float]:
    """One vehicle's model as the numbers :func:`substep` reads (codes for the enums)."""
    plain = [float(getattr(m, f)) for f in MODEL_FIELDS[:25]]
    return plain + [float(x) for x in m.disturbance_mps2] + [
        float(FAMILY[m.family]), float(INTEG_IN_ACCEL[m.integrator_in_accel]),
        float(m.reinit_on_kind_change), float(m.yaw_follows_travel), *m.lag_z_s]


@dataclass
class Commands:
    """n commands as arrays: ``kind`` codes, the three vectors with their presence flags
    (absent = 0), ``max_speed`` and ``yaw`` (NaN = not given)."""

    kind: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    has_pos: np.ndarray
    has_vel: np.ndarray
    has_acc: np.ndarray
    max_speed: np.ndarray
    yaw: np.ndarray

    @classmethod
    def empty(cls, n: int) -> Commands:
        z3 = np.zeros((n, 3))
        return cls(np.zeros(n, dtype=np.int64), z3.copy(), z3.copy(), z3.copy(),
                   np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool), np.full(n, np.nan),
                   np.full(n, np.nan))

    def set(self, i: int, c: Command) -> None:
        """Row ``i`` from a (validated) :class:`~sim_bridge.physics.Command`."""
        self.kind[i] = KIND[c.kind]
        for vec, has, v in ((self.pos, self.has_pos, c._pos), (self.vel, self.has_vel, c._vel),
                            (self.acc, self.has_acc, c._acc)):
            if v is None:
                has[i] = False
                vec[i] = 0.0
            else:
                has[i] = True
                vec[i] = v
        self.max_speed[i] = np.nan if c.max_speed_mps is None else c.max_speed_mps
        self.yaw[i] = np.nan if c.yaw_rad is None else c.yaw_rad

    def take(self, idx: np.ndarray) -> Commands:
        return Commands(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))


def _col(mp: np.ndarray, name: str) -> np.ndarray:
    return mp[:, _COL[name]]


def _xyz(xy: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.stack([xy, xy, z], axis=1)


def _sqrt_controller(e: np.ndarray, p: np.ndarray, a: np.ndarray, dt: float) -> np.ndarray:
    """control_loops.sqrt_controller per element (p, a broadcast against e)."""
    p = np.broadcast_to(p, e.shape)
    a = np.broadcast_to(a, e.shape)
    safe_p = np.where(p > 0, p, 1.0)
    linear = a / (safe_p * safe_p)
    sq_pos = np.sqrt(np.maximum(2.0 * a * (e - 0.5 * linear), 0.0))
    sq_neg = -np.sqrt(np.maximum(2.0 * a * (-e - 0.5 * linear), 0.0))
    pd = np.where(e > linear, sq_pos, np.where(e < -linear, sq_neg, e * p))
    p0 = np.copysign(np.sqrt(2.0 * a * np.abs(e)), e)
    out = np.where(a <= 0, e * p, np.where(p <= 0, p0, pd))
    if dt > 0:
        lim = np.abs(e) / dt
        out = np.maximum(-lim, np.minimum(lim, out))
    return out


def _clip_xy(x: np.ndarray, y: np.ndarray, limit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n2 = x * x + y * y
    over = (n2 > limit * limit) & (n2 > 0)
    s = np.where(over, limit / np.sqrt(np.where(over, n2, 1.0)), 1.0)
    return np.where(over, x * s, x), np.where(over, y * s, y)


def _move_toward(value: np.ndarray, target: np.ndarray, md: np.ndarray) -> np.ndarray:
    d = target - value
    return np.where(d > md, value + md, np.where(d < -md, value - md, target))


def _pos_to_vel(mp: np.ndarray, c: Commands, pos: np.ndarray, h: float,
                use_sqrt: np.ndarray) -> np.ndarray:
    e = c.pos - pos
    pp = _xyz(_col(mp, "pos_p_xy"), _col(mp, "pos_p_z"))
    sa = _xyz(_col(mp, "shape_accel_xy_mps2"), _col(mp, "shape_accel_z_mps2"))
    v = np.where(use_sqrt[:, None], _sqrt_controller(e, pp, sa, h), pp * e)
    ms = c.max_speed
    given = ~np.isnan(ms)
    vmax = np.where(given, np.minimum(_col(mp, "max_speed_xy_mps"), np.where(given, ms, 0.0)),
                    _col(mp, "max_speed_xy_mps"))
    up, down = _vz_limits(mp, c)
    vx, vy = _clip_xy(v[:, 0], v[:, 1], vmax)
    vz = np.maximum(-up, np.minimum(down, v[:, 2]))
    out = np.stack([vx, vy, vz], axis=1)
    ff = (c.kind == PVA) & c.has_vel
    return np.where(ff[:, None], out + c.vel, out)


def _ctl_ideal(s: dict, c: Commands, h: float, mp: np.ndarray, ff: np.ndarray,
               pos_kind: np.ndarray) -> tuple[np.ndarray, ...]:
    kind, pos, vel = c.kind, s["pos"], s["vel"]
    vp = _xyz(_col(mp, "vel_p_xy"), _col(mp, "vel_p_z"))
    vsp = np.where(pos_kind[:, None], _pos_to_vel(mp, c, pos, h, kind == POS), c.vel) \
        if pos_kind.any() else c.vel
    a = np.where((kind == ACCEL)[:, None], c.acc, ff + vp * (vsp - vel))
    zero3 = np.zeros_like(pos)
    return a, s["integ"], np.zeros(len(kind), bool), zero3, zero3, zero3


def _vz_limits(mp: np.ndarray, c: Commands) -> tuple[np.ndarray, np.ndarray]:
    """(up, down) speed limits of each row's command (physics._speed_limits)."""
    ms = c.max_speed
    given = ~np.isnan(ms)
    up = np.where(given, np.minimum(_col(mp, "max_speed_up_mps"), np.where(given, ms, 0.0)),
                  _col(mp, "max_speed_up_mps"))
    down = np.where(given, np.minimum(_col(mp, "max_speed_down_mps"),
                                      np.where(given, ms, 0.0)), _col(mp, "max_speed_down_mps"))
    return up, down


def _ctl_px4(s: dict, c: Commands, h: float, mp: np.ndarray, ff: np.ndarray,
             pos_kind: np.ndarray) -> tuple[np.ndarray, ...]:
    kind, pos, vel, acc, integ = c.kind, s["pos"], s["vel"], s["acc"], s["integ"]
    n = len(kind)
    vsp = np.where(pos_kind[:, None], _pos_to_vel(mp, c, pos, h, np.zeros(n, bool)), c.vel) \
        if pos_kind.any() else c.vel
    up, down = _vz_limits(mp, c)
    vsp = np.stack([vsp[:, 0], vsp[:, 1], np.maximum(-up, np.minimum(down, vsp[:, 2]))],
                   axis=1)
    vp = _xyz(_col(mp, "vel_p_xy"), _col(mp, "vel_p_z"))
    vi = _xyz(_col(mp, "vel_i_xy"), _col(mp, "vel_i_z"))
    vd = _xyz(_col(mp, "vel_d_xy"), _col(mp, "vel_d_z"))
    lim = _col(mp, "integ_limit_mps2")[:, None]
    ex = vsp - vel
    ip = np.maximum(-lim, np.minimum(lim, integ + vi * ex * h))
    a_pid = ff + vp * ex + ip - vd * acc
    mode_acc = _col(mp, "integrator_in_accel")[:, None]
    is_acc = (kind == ACCEL)[:, None]
    zero3 = np.zeros_like(pos)
    a = np.where(is_acc, np.where(mode_acc == 2, c.acc + integ, c.acc), a_pid)
    i_out = np.where(is_acc, np.where(mode_acc == 1, zero3, integ), ip)
    return a, i_out, np.zeros(n, bool), zero3, zero3, zero3


def _ctl_ardupilot(s: dict, c: Commands, h: float, mp: np.ndarray, ff: np.ndarray,
                   pos_kind: np.ndarray) -> tuple[np.ndarray, ...]:
    kind, pos, vel, acc, integ = c.kind, s["pos"], s["vel"], s["acc"], s["integ"]
    n = len(kind)
    zero3 = np.zeros_like(pos)
    reinit = ~s["kin_valid"] | ((_col(mp, "reinit_on_kind_change") > 0) & (kind != s["mode"]))
    r3 = reinit[:, None]
    kp = np.where(r3, pos, s["kin_pos"])
    kv = np.where(r3, vel, s["kin_vel"])
    ka = np.where(r3, zero3, s["kin_acc"])
    ia = np.where(r3, s["thrust"], integ)
    jxy, jz = _col(mp, "jerk_xy_mps3"), _col(mp, "jerk_z_mps3")
    jd = _xyz(jxy * h, jz * h)
    is_acc = (kind == ACCEL)[:, None]
    ka_acc = _move_toward(ka, c.acc, jd)
    vin = np.where(pos_kind[:, None], _pos_to_vel(mp, c, kp, h, np.ones(n, bool)), c.vel) \
        if pos_kind.any() else c.vel
    ff_a = np.where(((kind != POS) & c.has_acc)[:, None], c.acc, zero3)
    axy, az = _col(mp, "shape_accel_xy_mps2"), _col(mp, "shape_accel_z_mps2")
    kxy = np.where(axy > 0, jxy / np.where(axy > 0, axy, 1.0), 0.0)
    kz = np.where(az > 0, jz / np.where(az > 0, az, 1.0), 0.0)
    tgt = _sqrt_controller(vin - kv, _xyz(kxy, kz), _xyz(jxy, jz), h)
    amax = _xyz(axy, az)
    tgt = np.maximum(-amax, np.minimum(amax, tgt)) + ff_a
    ka = np.where(is_acc, ka_acc, _move_toward(ka, tgt, jd))
    hh = 0.5 * h * h
    kp = kp + kv * h + ka * hh
    kv = kv + ka * h
    pp = _xyz(_col(mp, "pos_p_xy"), _col(mp, "pos_p_z"))
    vp = _xyz(_col(mp, "vel_p_xy"), _col(mp, "vel_p_z"))
    vi = _xyz(_col(mp, "vel_i_xy"), _col(mp, "vel_i_z"))
    vd = _xyz(_col(mp, "vel_d_xy"), _col(mp, "vel_d_z"))
    lim = _col(mp, "integ_limit_mps2")[:, None]
    ev = kv + pp * (kp - pos) - vel
    ii = np.maximum(-lim, np.minimum(lim, ia + vi * ev * h))
    a = _col(mp, "accel_ff_gain")[:, None] * ka + vp * ev + ii + vd * (ka - acc)
    return a, ii, np.ones(n, bool), kp, kv, ka


_FAMILY_CTL = (_ctl_ideal, _ctl_px4, _ctl_ardupilot)


def _controllers(s: dict, c: Commands, h: float, mp: np.ndarray
                 ) -> tuple[np.ndarray, ...]:
    """a_des, integ, kin_valid, kin_pos, kin_vel, kin_acc for every row, each row by its
    family (control_loops._ctl_ideal / _ctl_px4 / _ctl_ardupilot); a family absent from the rows
    costs nothing."""
    kind = c.kind
    pos_kind = (kind == POS) | (kind == PVA)
    ff_kind = ((kind == VEL_ACCEL) | (kind == PVA)) & c.has_acc
    ff = np.where(ff_kind[:, None], c.acc, 0.0)
    fam = _col(mp, "family")
    present = np.unique(fam).astype(int).tolist()
    if len(present) == 1:
        return _FAMILY_CTL[present[0]](s, c, h, mp, ff, pos_kind)
    out: list[np.ndarray] | None = None
    for f in present:
        res = _FAMILY_CTL[f](s, c, h, mp, ff, pos_kind)
        if out is None:
            out = list(res)
            continue
        rows = fam == f
        for j, arr in enumerate(res):
            sel = rows[:, None] if arr.ndim == 2 else rows
            out[j] = np.where(sel, arr, out[j])
    assert out is not None
    return tuple(out)


def _rest(s: dict, h: float) -> dict:
    """physics._substep's first return for every row: idle, standing on the ground."""
    n = len(s["time_s"])
    out = {f: np.zeros((n, 3)) for f in VEC_FIELDS}
    out.update(time_s=s["time_s"] + h, pos=s["pos"].copy(), yaw_rad=s["yaw_rad"].copy(),
               on_ground=np.ones(n, bool), kin_valid=np.zeros(n, bool),
               mode=np.full(n, IDLE, np.int64))
    return out


def substep(s: dict, c: Commands, h: float, mp: np.ndarray, wind: np.ndarray,
            ground: np.ndarray, gravity: np.ndarray) -> dict:
    """physics._substep for every row (plain environment: ``wind`` (n, 3) steady, ``ground``
    and ``gravity`` (n,)); returns the new state arrays. Rows standing idle on the ground
    (a fleet waiting for take-off) take the short way."""
    rest = (c.kind == IDLE) & s["on_ground"]
    if not rest.any():
        return _moving(s, c, h, mp, wind, ground, gravity)
    out = _rest(s, h)
    if rest.all():
        return out
    act = np.flatnonzero(~rest)
    moved = _moving({k: v[act] for k, v in s.items()}, c.take(act), h, mp[act], wind[act],
                    ground[act], gravity[act])
    for k, v in moved.items():
        out[k][act] = v
    return out


def _wrap_pi(a: np.ndarray) -> np.ndarray:
    return np.remainder(a + math.pi, 2.0 * math.pi) - math.pi


def _moving(s: dict, c: Commands, h: float, mp: np.ndarray, wind: np.ndarray,
            ground: np.ndarray, gravity: np.ndarray) -> dict:
    """physics._substep for rows that are not standing idle on the ground."""
    n = len(c.kind)
    zero3 = np.zeros((n, 3))
    kind = c.kind
    idle = kind == IDLE
    was_ground = s["on_ground"]
    t_next = s["time_s"] + h
    with np.errstate(all="ignore"):
        a_des, integ, kin_valid, kp, kv, ka = _controllers(s, c, h, mp)
        ax, ay = _clip_xy(a_des[:, 0], a_des[:, 1], _col(mp, "max_accel_xy_mps2"))
        mz = _col(mp, "max_accel_z_mps2")
        az = np.maximum(-mz, np.minimum(mz, a_des[:, 2]))
        a = np.stack([ax, ay, az], axis=1)
        # Horizontal and vertical lags apart (physics.py, ResponseModel.tau_z_s).
        delay = _xyz(_col(mp, "delay_s"), _col(mp, "delay_z_eff"))
        e = np.exp(-h / np.where(delay > 0, delay, 1.0))
        d = np.where(delay > 0, a + (s["delay"] - a) * e, a)
        tau = _xyz(_col(mp, "tau_s"), _col(mp, "tau_z_eff"))
        safe_tau = np.where(tau > 0, tau, 1.0)
        e = np.exp(-h / safe_tau)
        cmean = safe_tau / h * (1.0 - e)
        l0 = s["lag"]
        lag = np.where(tau > 0, d + (l0 - d) * e, d)
        mean = np.where(tau > 0, d + (l0 - d) * cmean, d)
        g = _col(mp, "plant_gain")[:, None]
        thrust = g * lag
        dist = mp[:, _COL["dist_n"]:_COL["dist_d"] + 1]
        stuck = was_ground & (mean[:, 2] >= 0.0) & ~idle
        force = np.where(stuck[:, None], zero3, g * mean + dist + zero3)
        # Motors off in the air: ballistic with drag (no loops, no kinematic target).
        idle3 = idle[:, None]
        fall = np.zeros((n, 3))
        fall[:, 2] = gravity
        d = np.where(idle3, fall, d)
        lag = np.where(idle3, fall, lag)
        thrust = np.where(idle3, fall, thrust)
        force = np.where(idle3, fall, force)
        integ = np.where(idle3, zero3, integ)
        kin_valid = kin_valid & ~idle
        kp = np.where(idle3, zero3, kp)
        kv = np.where(idle3, zero3, kv)
        ka = np.where(idle3, zero3, ka)
        # Plant: semi-implicit linear drag relative to the air.
        k = _col(mp, "drag_per_s")[:, None]
        v0, p0 = s["vel"], s["pos"]
        v_drag = (v0 + h * (force + k * wind)) / (1.0 + k * h)
        v = np.where(k > 0, v_drag, v0 + h * force)
        v = np.where(stuck[:, None], zero3, v)
        vx, vy = _clip_xy(v[:, 0], v[:, 1], _col(mp, "max_speed_xy_mps"))
        # The climb/descent caps are the airframe's only in the ideal family (physics.py).
        capped = ~idle & (_col(mp, "family") == FAMILY["ideal"])
        vz = np.where(capped, np.maximum(-_col(mp, "max_speed_up_mps"),
                                         np.minimum(_col(mp, "max_speed_down_mps"), v[:, 2])),
                      v[:, 2])
        v = np.stack([vx, vy, vz], axis=1)
        p = p0 + 0.5 * (v0 + v) * h
        acc = (v - v0) / h
        pz = p[:, 2]
        on_ground = (pz >= ground) | ((pz >= ground - TOUCHDOWN_HEIGHT_M) & (vz >= 0.0)
                                      & (was_ground | (force[:, 2] >= 0.0)))
        g3 = on_ground[:, None]
        p[:, 2] = np.where(on_ground, ground, pz)
        v = np.where(g3, zero3, v)
        acc = np.where(g3, zero3, acc)
        thrust = np.where(g3, zero3, thrust)
        d = np.where(g3, zero3, d)
        lag = np.where(g3, zero3, lag)
        integ = np.where(g3, zero3, integ)
        kin_valid = kin_valid & ~on_ground
        # Yaw.
        yaw = s["yaw_rad"]
        has_yaw = ~np.isnan(c.yaw)
        follow = (~has_yaw & (_col(mp, "yaw_follows_travel") > 0) & ~on_ground
                  & (v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1]
                     > _col(mp, "yaw_follow_min_speed_mps") ** 2))
        target = np.where(has_yaw, c.yaw, np.arctan2(v[:, 1], v[:, 0]))
        turn = (has_yaw | follow) & ~on_ground
        err = _wrap_pi(target - yaw)
        r = _col(mp, "yaw_rate_max_radps") * h
        yaw = np.where(turn, _wrap_pi(yaw + np.maximum(-r, np.minimum(r, err))), yaw)
    out = {"time_s": t_next, "pos": p, "vel": v, "acc": acc, "thrust": thrust, "yaw_rad": yaw,
           "on_ground": on_ground, "delay": d, "lag": lag, "integ": integ,
           "kin_valid": kin_valid, "kin_pos": kp, "kin_vel": kv, "kin_acc": ka,
           "mode": kind.copy()}
    return out

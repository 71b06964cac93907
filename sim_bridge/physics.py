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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from sim_bridge.models import ResponseModel

Vec3 = tuple[float, float, float]
CommandKind = Literal["idle", "accel", "vel", "vel_accel", "pos", "pos_vel_accel"]
COMMAND_KINDS = ("idle", "accel", "vel", "vel_accel", "pos", "pos_vel_accel")
GRAVITY_MPS2 = 9.80665
ZERO: Vec3 = (0.0, 0.0, 0.0)
# Within this height of the ground, not climbing, counts as touched down (a P or sqrt position
# loop aimed exactly at the ground would otherwise approach it asymptotically).
TOUCHDOWN_HEIGHT_M = 0.02

_REQUIRED = {
    "idle": (),
    "accel": ("acc_ned_mps2",),
    "vel": ("vel_ned_mps",),
    "vel_accel": ("vel_ned_mps", "acc_ned_mps2"),
    "pos": ("pos_ned_m",),
    "pos_vel_accel": ("pos_ned_m", "vel_ned_mps"),
}


class PhysicsError(ValueError):
    """Bad input to the physics (non-finite setpoint, wrong shape, unknown kind, dt < 0)."""


def _vec3(value: object, name: str) -> Vec3 | None:
    if value is None:
        return None
    try:
        seq = value.tolist() if isinstance(value, np.ndarray) else list(value)  # type: ignore[attr-defined]
        x, y, z = (float(v) for v in seq)
    except (TypeError, ValueError) as exc:
        raise PhysicsError(f"{name}: expected 3 numbers (got {value!r})") from exc
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise PhysicsError(f"{name}: expected finite numbers (got {value!r})")
    return (x, y, z)


@dataclass(frozen=True, slots=True)
class Command:
    """What the autopilot layer asks the airframe to do (NED; SI units).

    Validated on construction: the kind must be known, the fields it needs present, every
    number finite (a NaN setpoint is refused with :class:`PhysicsError`). Fields a kind does
    not use are ignored. ``pos_vel_accel`` without ``acc_ned_mps2`` means zero feed-forward.
    ``yaw_rad`` (optional) is a heading target; ``None`` = yaw not commanded.
    """

    kind: CommandKind
    pos_ned_m: np.ndarray | Sequence[float] | None = None
    vel_ned_mps: np.ndarray | Sequence[float] | None = None
    acc_ned_mps2: np.ndarray | Sequence[float] | None = None
    max_speed_mps: float | None = None
    yaw_rad: float | None = None
    _pos: Vec3 | None = field(init=False, repr=False, compare=False, default=None)
    _vel: Vec3 | None = field(init=False, repr=False, compare=False, default=None)
    _acc: Vec3 | None = field(init=False, repr=False, compare=False, default=None)

    def __post_init__(self) -> None:
        if self.kind not in _REQUIRED:
            raise PhysicsError(f"command kind: expected one of {', '.join(COMMAND_KINDS)} "
                               f"(got {self.kind!r})")
        object.__setattr__(self, "_pos", _vec3(self.pos_ned_m, "pos_ned_m"))
        object.__setattr__(self, "_vel", _vec3(self.vel_ned_mps, "vel_ned_mps"))
        object.__setattr__(self, "_acc", _vec3(self.acc_ned_mps2, "acc_ned_mps2"))
        for name in _REQUIRED[self.kind]:
            if getattr(self, name) is None:
                raise PhysicsError(f"command {self.kind}: {name} is required")
        for name in ("max_speed_mps", "yaw_rad"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise PhysicsError(f"command {self.kind}: {name}: expected a finite number "
                                   f"(got {v!r})")
        if self.max_speed_mps is not None and self.max_speed_mps <= 0:
            raise PhysicsError(f"command {self.kind}: max_speed_mps: expected > 0 "
                               f"(got {self.max_speed_mps!r})")


IDLE = Command("idle")


@dataclass(frozen=True, slots=True)
class VehicleState:
    """True state of one airframe plus its autopilot's internal controller state.

    Public: ``time_s``, ``pos``/``vel``/``acc`` (true NED position m, velocity m/s, net
    acceleration dv/dt m/s²), ``thrust`` (rotor acceleration with gravity compensated, NED
    m/s²: what the attitude shows, see :func:`attitude`), ``yaw_rad``, ``on_ground``.
    ``delay``/``lag``/``integ``/``kin_*``/``mode`` are the model's internal state; treat them
    as opaque. Build with :func:`initial_state`.
    """

    time_s: float = 0.0
    pos: Vec3 = ZERO
    vel: Vec3 = ZERO
    acc: Vec3 = ZERO
    thrust: Vec3 = ZERO
    yaw_rad: float = 0.0
    on_ground: bool = True
    delay: Vec3 = ZERO
    lag: Vec3 = ZERO
    integ: Vec3 = ZERO
    kin_valid: bool = False
    kin_pos: Vec3 = ZERO
    kin_vel: Vec3 = ZERO
    kin_acc: Vec3 = ZERO
    mode: str = "idle"

    @property
    def pos_ned_m(self) -> np.ndarray:
        """True position, NED m, a fresh (3,) array."""
        return np.array(self.pos)

    @property
    def vel_ned_mps(self) -> np.ndarray:
        """True velocity, NED m/s, a fresh (3,) array."""
        return np.array(self.vel)

    @property
    def acc_ned_mps2(self) -> np.ndarray:
        """Net acceleration dv/dt over the last step, NED m/s², a fresh (3,) array."""
        return np.array(self.acc)

    @property
    def thrust_acc_ned_mps2(self) -> np.ndarray:
        """Gravity-compensated rotor acceleration, NED m/s² (hover = 0), a fresh (3,) array."""
        return np.array(self.thrust)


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
    pos = _vec3(pos_ned_m, "pos_ned_m")
    vel = _vec3(vel_ned_mps, "vel_ned_mps")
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


# ---------------------------------------------------------------------------------------------
# Environment: wind and gusts, deterministic functions of time (so step stays pure).


class _Sines:
    """Sum of K seeded sinusoids per axis: a smooth, reproducible noise of given rms."""

    __slots__ = ("amps", "omegas", "phases")

    def __init__(self, std: Vec3, period_s: float, seed: int, k: int = 5) -> None:
        rng = np.random.default_rng(seed)
        self.omegas = 2 * math.pi / period_s * rng.uniform(0.3, 3.0, (3, k))
        self.phases = rng.uniform(0.0, 2 * math.pi, (3, k))
        # Each sine has variance A²/2, K of them sum to std².
        self.amps = np.array(std, dtype=float)[:, None] * math.sqrt(2.0 / k)

    def at(self, t: float) -> Vec3:
        x, y, z = (self.amps * np.sin(self.omegas * t + self.phases)).sum(axis=1).tolist()
        return (x, y, z)


@dataclass(frozen=True)
class Environment:
    """World around the airframe.

    ``wind_ned_mps`` steady wind (the air's velocity); ``gust_std_mps`` rms of gusts on each
    horizontal axis (half of it vertically), band-limited around ``gust_period_s``, seeded by
    ``seed`` (give each vehicle its own seed). Wind acts through the model's ``drag_per_s``,
    so it does nothing to a drag-free model. ``ground_down_m``: NED z of the ground.

    ``estimator_error`` (optional) makes the autopilot fly on a wrong estimate, as real ones do:
    a function of time returning ``(pos_err_m, vel_err_mps, thrust_err_mps2)`` (NED tuples):
    the loops see ``pos + pos_err`` and ``vel + vel_err``, and the rotors deliver
    ``thrust_err`` more than the autopilot believes (its attitude estimate is off). PX4 SIH's
    EKF is off by ≈0.25 m/s and 2° of pitch, so in velocity holds the true vehicle drifts while
    the reported velocity is zero. :meth:`NoiseModel.estimator_error` gives a matching one, and
    the replay test injects the recorded EKF error this way.
    """

    wind_ned_mps: Vec3 = ZERO
    gust_std_mps: float = 0.0
    gust_period_s: float = 5.0
    seed: int = 0
    ground_down_m: float = 0.0
    gravity_mps2: float = GRAVITY_MPS2
    estimator_error: Callable[[float], tuple[Vec3, Vec3, Vec3]] | None = field(
        default=None, compare=False)
    _gusts: _Sines | None = field(init=False, repr=False, compare=False, default=None)

    def __post_init__(self) -> None:
        wind = _vec3(self.wind_ned_mps, "wind_ned_mps")
        object.__setattr__(self, "wind_ned_mps", wind)
        for name in ("gust_std_mps", "gust_period_s", "ground_down_m", "gravity_mps2"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise PhysicsError(f"environment {name}: expected a finite number (got {v!r})")
        if self.gust_std_mps < 0 or self.gust_period_s <= 0:
            raise PhysicsError("environment: gust_std_mps must be >= 0, gust_period_s > 0")
        if self.gust_std_mps > 0:
            s = self.gust_std_mps
            object.__setattr__(self, "_gusts",
                               _Sines((s, s, 0.5 * s), self.gust_period_s, self.seed))

    def wind_at(self, t_s: float) -> Vec3:
        """Air velocity (NED m/s) at time ``t_s``: steady wind plus gusts."""
        w = self.wind_ned_mps
        if self._gusts is None:
            return w
        g = self._gusts.at(t_s)
        return (w[0] + g[0], w[1] + g[1], w[2] + g[2])


DEFAULT_ENV = Environment()


@dataclass(frozen=True)
class NoiseModel:
    """Sensor/estimator error added by :func:`estimate` (what the autopilot reports).

    White parts (``pos_std_m``, ``vel_std_mps``) are drawn from the caller's generator; the
    slow parts are seeded smooth functions of time, like an EKF's wandering error: a position
    walk of rms ``pos_walk_std_m`` (periods around ``walk_period_s``) whose exact time
    derivative is added to the velocity, so that the reported velocity integrates to the
    reported position, plus an independent velocity walk ``vel_walk_std_mps``. The PX4 SIH
    reference shows an EKF velocity error of 0.24/0.31/0.23 m/s rms (N/E/D) and position
    within ±0.6 m: :meth:`px4_sih` reproduces that order.
    """

    pos_std_m: float = 0.0
    vel_std_mps: float = 0.0
    pos_walk_std_m: float = 0.0
    vel_walk_std_mps: float = 0.0
    walk_period_s: float = 8.0
    seed: int = 0
    _walk: tuple[np.ndarray, ...] | None = field(init=False, repr=False, compare=False,
                                                 default=None)
    _cache: list = field(init=False, repr=False, compare=False, default_factory=list)
    _white: np.ndarray | None = field(init=False, repr=False, compare=False, default=None)

    def estimator_error(self, t_s: float) -> tuple[Vec3, Vec3, Vec3]:
        """The slow (walk) part of the error at ``t_s`` as ``Environment.estimator_error``
        wants it: ``(pos_err, vel_err, (0, 0, 0))``. Pass ``Environment(estimator_error=
        noise.estimator_error)`` so the true vehicle drifts the way the reported one does not.
        Memoised for the last ``t_s`` (the physics step and ``estimate`` ask for the same
        instants)."""
        cache = self._cache
        if cache[0] == t_s:
            return cache[1]
        if self._walk is None:
            out: tuple[Vec3, Vec3, Vec3] = (ZERO, ZERO, ZERO)
        else:
            omegas, phases, m_sin, m_cos = self._walk
            arg = omegas * t_s + phases
            e = (m_sin @ np.sin(arg) + m_cos @ np.cos(arg)).tolist()
            out = ((e[0], e[1], e[2]), (e[3], e[4], e[5]), ZERO)
        cache[0], cache[1] = t_s, out
        return out

    def __post_init__(self) -> None:
        for name in ("pos_std_m", "vel_std_mps", "pos_walk_std_m", "vel_walk_std_mps",
                     "walk_period_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise PhysicsError(f"noise {name}: expected a finite number >= 0 (got {v!r})")
        if self.walk_period_s <= 0:
            raise PhysicsError("noise walk_period_s: expected > 0")
        object.__setattr__(self, "_white", np.array([[self.pos_std_m] * 3,
                                                     [self.vel_std_mps] * 3]))
        object.__setattr__(self, "_cache", [None, None])
        if self.pos_walk_std_m > 0 or self.vel_walk_std_mps > 0:
            # One flat bank of sines: rows 0-2 of the matrices give the position error, rows
            # 3-5 the velocity error (the position walk's derivative plus the velocity walk).
            sp, sv = self.pos_walk_std_m, self.vel_walk_std_mps
            pw = _Sines((sp, sp, sp), self.walk_period_s, self.seed + 7919)
            vw = _Sines((sv, sv, sv), self.walk_period_s / 2, self.seed + 104729)
            k = pw.omegas.shape[1]
            omegas = np.concatenate([pw.omegas.ravel(), vw.omegas.ravel()])
            phases = np.concatenate([pw.phases.ravel(), vw.phases.ravel()])
            m_sin = np.zeros((6, 6 * k))
            m_cos = np.zeros((6, 6 * k))
            for axis in range(3):
                sl = slice(axis * k, (axis + 1) * k)
                m_sin[axis, sl] = pw.amps[axis, 0]
                m_cos[3 + axis, sl] = pw.amps[axis, 0] * pw.omegas[axis]
                m_sin[3 + axis, slice(3 * k + axis * k, 3 * k + (axis + 1) * k)] = vw.amps[axis, 0]
            object.__setattr__(self, "_walk", (omegas, phases, m_sin, m_cos))

    @classmethod
    def none(cls) -> NoiseModel:
        """No error: the estimate is the truth."""
        return cls()

    @classmethod
    def px4_sih(cls, seed: int = 0) -> NoiseModel:
        """About the EKF-vs-truth error of PX4 SIH booted with ``vehicles/px4-sih.params``
        (EKF2 told SIH's IMU noise; docs/sitl.md): in the ULogs of the five vehicles of two
        chevron flights (benchmarks/sitl_flight.py, 2026-12-17 11:41 and 11:44 UTC) position
        0.042-0.052 m rms north, 0.059-0.074 m east, velocity 0.05-0.07 m/s north,
        0.14-0.15 m/s east, decorrelated within ~2 s. This model is isotropic: 0.055 m and
        0.11 m/s per axis (their rms). Stock SIH's was ~3x larger (one-vehicle hold:
        position 0.11 / 0.20 m, velocity 0.16 / 0.31 m/s)."""
        return cls(pos_std_m=0.01, vel_std_mps=0.03, pos_walk_std_m=0.055,
                   walk_period_s=12.0, vel_walk_std_mps=0.10, seed=seed)

    @classmethod
    def ardupilot_sitl(cls, seed: int = 0) -> NoiseModel:
        """ArduPilot SITL's estimate is close to the truth (small white error only)."""
        return cls(pos_std_m=0.005, vel_std_mps=0.01, seed=seed)


def estimate(state: VehicleState, noise: NoiseModel,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """What the autopilot reports: ``(pos_ned_m (3,), vel_ned_mps (3,))`` = truth + error.

    ``rng`` supplies the white part (seed it for reproducible runs); the slow part depends on
    ``state.time_s`` and ``noise.seed`` only.
    """
    out = np.array((state.pos, state.vel))
    if noise.pos_std_m > 0 or noise.vel_std_mps > 0:
        out += rng.standard_normal((2, 3)) * noise._white
    if noise._walk is not None:
        pe, ve, _ = noise.estimator_error(state.time_s)
        out += (pe, ve)
    return out[0], out[1]


# ---------------------------------------------------------------------------------------------
# Helpers of the autopilot loops.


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


def _clip_xy(x: float, y: float, limit: float) -> tuple[float, float]:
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
    vx, vy = _clip_xy(vx, vy, vmax)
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


_CONTROLLERS = {"ideal": _ctl_ideal, "px4": _ctl_px4, "ardupilot": _ctl_ardupilot}


# ---------------------------------------------------------------------------------------------
# The step.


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
        a_des, integ, kin_valid, kp, kv, ka = _CONTROLLERS[m.family](s, seen_pos, seen_vel, cmd,
                                                                      h, m)
        ax, ay = _clip_xy(a_des[0], a_des[1], m.max_accel_xy_mps2)
        az = max(-m.max_accel_z_mps2, min(m.max_accel_z_mps2, a_des[2]))
        if m.delay_s > 0:
            e = math.exp(-h / m.delay_s)
            d0 = s.delay
            d = (ax + (d0[0] - ax) * e, ay + (d0[1] - ay) * e, az + (d0[2] - az) * e)
        else:
            d = (ax, ay, az)
        l0 = s.lag
        if m.tau_s > 0:
            e = math.exp(-h / m.tau_s)
            c = m.tau_s / h * (1.0 - e)  # mean of the exponential over the step (exact)
            lag = (d[0] + (l0[0] - d[0]) * e, d[1] + (l0[1] - d[1]) * e,
                   d[2] + (l0[2] - d[2]) * e)
            mean = (d[0] + (l0[0] - d[0]) * c, d[1] + (l0[1] - d[1]) * c,
                    d[2] + (l0[2] - d[2]) * c)
        else:
            lag = mean = d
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
    # Speed caps.
    vx, vy = _clip_xy(vx, vy, m.max_speed_xy_mps)
    if cmd.kind != "idle":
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

"""The world around the airframe and the error of the autopilot's estimate of it.

:class:`Environment`: steady wind and gusts (deterministic functions of time, so the step
stays pure), the ground, gravity and an optional estimator error the loops fly on.
:class:`NoiseModel` and :func:`estimate`: what the autopilot reports (truth plus a white and a
slowly wandering error). NED, SI units, vectors as ``(3,)`` tuples (``sim_bridge.state``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sim_bridge.state import GRAVITY_MPS2, ZERO, PhysicsError, Vec3, VehicleState, vec3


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
        wind = vec3(self.wind_ned_mps, "wind_ned_mps")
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

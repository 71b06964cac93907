"""The airframe as the autopilot layer sees it: one object per vehicle around the physics step.

The physics itself (``sim_bridge.physics``, owned by emu-physics) is a pure
``step(state, command, dt, model, env)``. This module adapts it to the per-vehicle loop and, while
that module is not importable, falls back to a small private double integrator with a
first-order acceleration lag, so the protocol side can run on its own. Everything is NED metres
relative to the vehicle's own EKF origin (its home on the ground), SI units.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

GRAVITY_MPS2 = 9.80665

try:  # the real physics, when it has landed
    from sim_bridge import physics as _physics  # type: ignore[attr-defined]

    Command = _physics.Command
    HAVE_PHYSICS = True
except ImportError:
    _physics = None
    HAVE_PHYSICS = False

    @dataclass(frozen=True)
    class Command:  # type: ignore[no-redef]
        """Same shape as ``sim_bridge.physics.Command`` (docs/contracts.md)."""

        kind: str
        pos_ned_m: np.ndarray | None = None
        vel_ned_mps: np.ndarray | None = None
        acc_ned_mps2: np.ndarray | None = None
        max_speed_mps: float | None = None


IDLE = Command(kind="idle")


class _FallbackPlant:
    """Double integrator + first-order lag + caps; ground at d = 0. Used only without physics.py.

    The position and velocity loops are plain P controllers (pos gain 1 s⁻¹, vel gain 2.5 s⁻¹)
    feeding the lagged acceleration; good enough to exercise the protocol.
    """

    def __init__(self, lag_s: float = 0.05, acc_cap_mps2: float = 5.0,
                 speed_cap_mps: float = 12.0) -> None:
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.acc = np.zeros(3)
        self.lag_s = lag_s
        self.acc_cap = acc_cap_mps2
        self.speed_cap = speed_cap_mps
        self.on_ground = True
        self.yaw_rad = 0.0

    def _desired_acc(self, cmd: Any) -> np.ndarray:
        kind = cmd.kind
        if kind == "idle":
            return np.zeros(3)
        acc_ff = np.zeros(3) if cmd.acc_ned_mps2 is None else np.asarray(cmd.acc_ned_mps2, float)
        if kind == "accel":
            return acc_ff
        vel_des = np.zeros(3) if cmd.vel_ned_mps is None else np.asarray(cmd.vel_ned_mps, float)
        if kind in ("pos", "pos_vel_accel") and cmd.pos_ned_m is not None:
            vel_des = vel_des + 1.0 * (np.asarray(cmd.pos_ned_m, float) - self.pos)
            if cmd.max_speed_mps is not None:
                speed = float(np.linalg.norm(vel_des))
                if speed > cmd.max_speed_mps > 0:
                    vel_des *= cmd.max_speed_mps / speed
        return acc_ff + 2.5 * (vel_des - self.vel)

    def step(self, cmd: Any, dt: float) -> None:
        if cmd.kind == "idle" and self.on_ground:
            self.vel[:] = 0.0
            self.acc[:] = 0.0
            return
        want = self._desired_acc(cmd) if cmd.kind != "idle" else np.array([0, 0, GRAVITY_MPS2])
        norm = float(np.linalg.norm(want))
        if cmd.kind != "idle" and norm > self.acc_cap:
            want *= self.acc_cap / norm
        self.acc += (want - self.acc) * min(1.0, dt / self.lag_s)
        self.vel += self.acc * dt
        speed = float(np.linalg.norm(self.vel))
        if speed > self.speed_cap:
            self.vel *= self.speed_cap / speed
        self.pos += self.vel * dt
        if self.pos[2] >= 0.0:
            self.pos[2] = 0.0
            if self.vel[2] > 0.0:
                self.vel[2] = 0.0
            self.on_ground = self.acc[2] >= -1e-3 and abs(self.vel[2]) < 0.05
            if self.on_ground:
                self.vel[:2] *= 0.0
        else:
            self.on_ground = False


class Plant:
    """One vehicle's airframe: the true state, stepped at the fixed internal rate.

    ``personality`` ('px4' | 'ardupilot') and ``model`` ('calibrated' | 'ideal') select the
    response model in ``sim_bridge.models`` when it exists. Attributes are true values:
    ``pos_ned_m``, ``vel_ned_mps``, ``acc_ned_mps2`` (each (3,) float), ``on_ground``, ``yaw_rad``.
    """

    def __init__(self, personality: str, model: str = "calibrated", seed: int = 0) -> None:
        self.personality = personality
        self.model_name = model
        self._rng = np.random.default_rng(seed)
        self._real = None
        if HAVE_PHYSICS:
            try:
                self._real = _RealPhysics(personality, model, seed)
            except Exception as exc:
                log.warning("sim_bridge.physics present but not usable (%s); using fallback", exc)
                self._real = None
        self._fb = None if self._real is not None else _FallbackPlant()

    @property
    def backend(self) -> str:
        """'physics' when sim_bridge.physics drives the airframe, else 'fallback'."""
        return "physics" if self._real is not None else "fallback"

    def step(self, cmd: Any, dt: float) -> None:
        """Advance the true state by ``dt`` seconds under ``cmd``."""
        if self._real is not None:
            self._real.step(cmd, dt)
        else:
            self._fb.step(cmd, dt)

    @property
    def pos_ned_m(self) -> np.ndarray:
        return self._real.pos if self._real is not None else self._fb.pos

    @property
    def vel_ned_mps(self) -> np.ndarray:
        return self._real.vel if self._real is not None else self._fb.vel

    @property
    def acc_ned_mps2(self) -> np.ndarray:
        return self._real.acc if self._real is not None else self._fb.acc

    @property
    def on_ground(self) -> bool:
        return self._real.on_ground if self._real is not None else self._fb.on_ground

    @property
    def yaw_rad(self) -> float:
        return self._real.yaw if self._real is not None else self._fb.yaw_rad

    def attitude(self) -> tuple[float, float, float] | None:
        """(roll, pitch, yaw) rad consistent with the rotor acceleration; None = compute it."""
        return self._real.attitude() if self._real is not None else None

    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """What the autopilot's estimator reports: (pos (3,), vel (3,)) NED."""
        if self._real is not None:
            return self._real.estimate(self._rng)
        return self._fb.pos.copy(), self._fb.vel.copy()


class _RealPhysics:
    """Adapter to ``sim_bridge.physics`` / ``sim_bridge.models`` (docs/notes/emu-protocol.md)."""

    def __init__(self, personality: str, model: str, seed: int) -> None:
        from sim_bridge import models as _models

        phys = _physics
        self._phys = phys
        try:
            self.model = _models.get_model(personality, model)
        except ValueError as exc:
            log.warning("model %s/%s unavailable (%s); using ideal", personality, model, exc)
            self.model = _models.get_model(personality, "ideal")
        if personality == "px4":
            self.noise = phys.NoiseModel.px4_sih(seed=seed)
        else:
            self.noise = phys.NoiseModel.ardupilot_sitl(seed=seed)
        # The autopilot flies on its estimate (as real ones do): the loops see truth + the
        # estimator's slow error, so the *reported* state follows the setpoints and the truth
        # drifts by that error (the truth file shows it). Requested by station/emu-physics.
        self.env = phys.Environment(estimator_error=self.noise.estimator_error)
        self.state = phys.initial_state((0.0, 0.0, 0.0), model=self.model)

    def step(self, cmd: Any, dt: float) -> None:
        self.state = self._phys.step(self.state, cmd, dt, self.model, self.env)

    @property
    def pos(self) -> np.ndarray:
        return self.state.pos_ned_m

    @property
    def vel(self) -> np.ndarray:
        return self.state.vel_ned_mps

    @property
    def acc(self) -> np.ndarray:
        return self.state.acc_ned_mps2

    @property
    def on_ground(self) -> bool:
        return bool(self.state.on_ground)

    @property
    def yaw(self) -> float:
        return float(self.state.yaw_rad)

    def attitude(self) -> tuple[float, float, float]:
        return self._phys.attitude(self.state)

    def estimate(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        return self._phys.estimate(self.state, self.noise, rng)

"""The offline plant: what a vehicle does with a setpoint, in ENU, vectorised over vehicles.

Why several models: the continuous paper reproduction wants an ideal double integrator, but
comparing the offline sampled loop with a flight (or the emulator) needs the autopilot's own
loop, its response delay and lag, and the airframe's drag. Presets:

- ``ideal``: u goes straight to the double integrator (optionally through the caller's
  first-order lag); velocity / position setpoints are tracked with PX4's default cascade gains.
- ``px4``, ``ardupilot``: the autopilot cascade ``v' = v_sp + K_p (x_sp − x)``,
  ``thrust = ff·a_sp + K_v (v' − v) + I − K_d·a``, ``I += K_i (v' − v)·dt`` (clamped), the
  acceleration-only mode passing ``a_sp`` through (PX4 resets I there), then a first-order
  "delay" stage and a first-order lag, the plant gain, a constant trim disturbance and linear
  drag (semi-implicit). Numbers copied from ``sim_bridge/calibration/{px4,ardupilot}.json``
  (fitted to the PX4 SIH / ArduCopter SITL recordings; NED converted to ENU). Not modelled:
  ArduPilot's jerk-limited kinematic target and sqrt controller, speed caps, per-axis
  acceleration caps, estimator noise, yaw.

One step: ``v ← (v + dt·(g·lag + d)) / (1 + k·dt)``, ``x ← x + dt·v`` (semi-implicit Euler; with
no drag and no disturbance exactly the ideal ``v += a·dt; x += v·dt``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["PLANTS", "Plant", "PlantModel"]


@dataclass(frozen=True, kw_only=True)
class PlantModel:
    """Per-vehicle airframe and autopilot constants (SI, ENU; (3,) tuples are x, y, z)."""

    name: str
    delay_s: float = 0.0              # first first-order stage ("delay")
    lag_s: float | None = None        # second stage; None: the run's plant_lag_s
    plant_gain: float = 1.0           # achieved / commanded acceleration
    drag_per_s: float = 0.0           # linear drag k: dv/dt = ... − k·v
    disturbance_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_ff_gain: float = 1.0        # weight of a_sp when velocity is also commanded
    pos_p: tuple[float, float, float] = (0.95, 0.95, 1.0)
    vel_p: tuple[float, float, float] = (1.8, 1.8, 4.0)
    vel_i: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel_d: tuple[float, float, float] = (0.0, 0.0, 0.0)
    integ_limit_mps2: float = 6.0
    reset_integrator_in_accel: bool = True


#: Named plant models (``--plant``). ``ideal`` is the default and the paper reproduction's.
PLANTS: dict[str, PlantModel] = {
    "ideal": PlantModel(name="ideal"),
    # sim_bridge/calibration/px4.json (fitted to px4-step-responses-groundtruth.csv).
    "px4": PlantModel(
        name="px4", delay_s=0.1071, lag_s=0.123, plant_gain=0.9932, drag_per_s=0.9569,
        disturbance_mps2=(-0.0041, 0.0107, 0.2644), accel_ff_gain=1.0,
        pos_p=(0.95, 0.95, 1.0), vel_p=(1.8, 1.8, 4.0), vel_i=(0.4, 0.4, 2.0),
        vel_d=(0.2, 0.2, 0.0), integ_limit_mps2=6.0, reset_integrator_in_accel=True),
    # sim_bridge/calibration/ardupilot.json (cascade gains only; see the module docstring).
    "ardupilot": PlantModel(
        name="ardupilot", delay_s=0.0484, lag_s=0.073, plant_gain=1.0, drag_per_s=0.29,
        accel_ff_gain=0.9559, pos_p=(0.7385, 0.7385, 1.4978), vel_p=(1.8145, 1.8145, 4.099),
        vel_i=(1.0677, 1.0677, 1.0), vel_d=(0.0004, 0.0004, 0.0), integ_limit_mps2=6.0,
        reset_integrator_in_accel=False),
}


def _gain(dt: float, tau: float) -> float:
    """Exact discretisation of a first-order stage: y += (u − y)·(1 − e^(−dt/τ))."""
    return 1.0 if tau <= 0 else -math.expm1(-dt / tau)


class Plant:
    """The state of n vehicles' autopilots and airframes; :meth:`step` advances them by dt.

    ``x``, ``v`` (n, 3) are updated in place (they are the caller's arrays).
    """

    def __init__(self, model: PlantModel, *, n: int, dt: float, lag_s: float,
                 accel_limit_mps2: float | None):
        self.model = model
        self.dt = dt
        self.limit = accel_limit_mps2
        lag = lag_s if model.lag_s is None else model.lag_s
        self.lag_s = lag
        self.g1 = _gain(dt, model.delay_s)
        self.g2 = _gain(dt, lag)
        self.s1 = np.zeros((n, 3))
        self.s2 = np.zeros((n, 3))
        self.acc = np.zeros((n, 3))
        self.integ = np.zeros((n, 3))
        self.kp = np.array(model.pos_p)
        self.kv = np.array(model.vel_p)
        self.ki = np.array(model.vel_i)
        self.kd = np.array(model.vel_d)
        self.dist = np.array(model.disturbance_mps2)
        self.ideal_dynamics = (model.drag_per_s == 0 and model.plant_gain == 1.0
                               and not self.dist.any())

    def command(self, a_sp: np.ndarray, v: np.ndarray, x: np.ndarray,
                vel_sp: np.ndarray | None = None, pos_sp: np.ndarray | None = None
                ) -> np.ndarray:
        """The autopilot's acceleration demand (n, 3) for these setpoints (before the cap)."""
        m = self.model
        if vel_sp is None and pos_sp is None:
            if m.reset_integrator_in_accel:
                self.integ[:] = 0.0
                return a_sp
            return a_sp + self.integ
        vsp = v if vel_sp is None else vel_sp
        if pos_sp is not None:
            vsp = vsp + self.kp * (pos_sp - x)
        err = vsp - v
        lim = m.integ_limit_mps2
        self.integ = np.clip(self.integ + self.ki * err * self.dt, -lim, lim)
        return m.accel_ff_gain * a_sp + self.kv * err + self.integ - self.kd * self.acc

    def cap(self, u: np.ndarray) -> np.ndarray:
        """Norm-cap each row at the acceleration limit (a copy when anything changes)."""
        if self.limit is None:
            return u
        norm = np.sqrt(np.einsum("ij,ij->i", u, u))
        over = norm > self.limit
        if over.any():
            u = u.copy()
            u[over] *= (self.limit / norm[over])[:, None]
        return u

    def step(self, demand: np.ndarray, x: np.ndarray, v: np.ndarray) -> None:
        """Advance by dt under ``demand`` (n, 3), already capped; updates x, v in place."""
        dt, m = self.dt, self.model
        if self.g1 < 1.0:
            self.s1 += (demand - self.s1) * self.g1
            d = self.s1
        else:
            d = demand
        if self.g2 < 1.0:
            self.s2 += (d - self.s2) * self.g2
            a = self.s2
        else:
            a = d
        if self.ideal_dynamics:
            v += a * dt
            self.acc = a
        else:
            force = m.plant_gain * a + self.dist
            v_new = (v + dt * force) / (1.0 + m.drag_per_s * dt)
            self.acc = (v_new - v) / dt
            v[:] = v_new
        x += v * dt

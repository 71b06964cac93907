"""The offline plant: what a vehicle does with a setpoint, in ENU, vectorised over vehicles.

Why several models: the continuous paper reproduction wants an ideal double integrator, but
comparing the offline sampled loop with a flight (or the emulator) needs the autopilot's own
loop, its response delay and lag, and the airframe's drag. Presets:

- ``ideal``: u goes straight to the double integrator (optionally through the caller's
  first-order lag); velocity / position setpoints are tracked with PX4's default cascade gains.
- ``px4`` (PX4 ``PositionControl``, OFFBOARD): ``v' = v_sp + K_p (x_sp − x)`` (no position term
  when the setpoint carries no position), ``demand = a_sp + K_v (v' − v) + I − K_d·a`` with
  ``I += K_i (v' − v)·dt`` (clamped), i.e. the feed-forward acceleration is added to the
  velocity PID's output; acceleration-only setpoints pass straight through, the integrator
  reset. The airframe: a first-order "delay" stage, a first-order lag, the plant gain, a
  constant trim disturbance and SIH's linear drag (≈ 1 /s). The vehicle starts trimmed (the
  integrator holding the trim, as in a hover before the formation starts).
- ``ardupilot`` (ArduCopter ``AC_PosControl`` in GUIDED): every setpoint drives a jerk-limited
  **kinematic target** (p_t, v_t, a_t). The held command (position, velocity, acceleration) is
  itself propagated between messages (``update_pos_vel_accel``); each step the target moves
  on its own acceleration, then ``a_t`` is shaped towards
  ``a_cmd + K_a (v_cmd + sqrt_ctl(x_cmd − p_t, K_pv, ¾A) − v_t)`` (``K_a = J/A``,
  ``K_pv = J/(4A)``, correction clamped to A) moving by at most ``J·dt``
  (``shape_pos_vel_accel``); velocity-only setpoints drop the position term, acceleration-only
  ones shape ``a_t`` towards ``a_cmd`` alone. The vehicle tracks the target with
  ``v' = v_t + sqrt_ctl(p_t − x, K_p, A)``, ``demand = ff·a_t + K_v (v' − v) + I − K_d·a``. A
  change of setpoint form re-initialises the target from the vehicle (position, velocity,
  zero acceleration). Horizontal axes share one vector limit, z has its own.

Numbers: PX4's documented defaults (MPC_XY_P 0.95, MPC_XY_VEL_P/I/D_ACC 1.8/0.4/0.2, MPC_Z_P 1,
MPC_Z_VEL_P/I_ACC 4/2) and the fitted airframe of ``sim_bridge/calibration/px4.json``;
ArduPilot's PSC/WPNAV values as fitted in ``sim_bridge/calibration/ardupilot.json`` (jerk
5.14 / 3.48 m/s³, shaping acceleration 2.48 / 1.08 m/s², near the defaults PSC_JERK_XY 5,
WPNAV_ACCEL 2.5, WPNAV_ACCEL_Z 1). Numbers only: the code is written from the autopilots'
public sources (PX4 PositionControl.cpp, ArduPilot AC_PosControl.cpp / control.cpp), not from
the emulator, which stays an independent check. The vertical axis has its own delay and lag
(``delay_z_s``, ``lag_z_s``: thrust, not tilt) and PX4 limits its vertical velocity setpoint
(``vel_z_limits_mps``); no climb or descent cap is the airframe's (ArduPilot's WPNAV_SPEED_UP/DN
bound only the position correction, which this plant does not cap). Not modelled: horizontal
speed caps, per-axis acceleration caps, estimator noise, yaw, the limit vectors of
``AC_PosControl``.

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
    # The vertical axis's own stages (collective thrust needs no tilt first: PX4 SIH answers
    # a climb step within a few samples); None: the horizontal ones above.
    delay_z_s: float | None = None
    lag_z_s: float | None = None
    # PX4 PositionControl: the whole vertical velocity setpoint (feed-forward + position
    # correction) within (MPC_Z_VEL_MAX_DN, MPC_Z_VEL_MAX_UP), ENU m/s; None: no limit.
    vel_z_limits_mps: tuple[float, float] | None = None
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
    # ArduPilot's jerk-limited kinematic target (None: the setpoints drive the loop directly).
    kinematic_target: bool = False
    jerk_mps3: tuple[float, float] = (5.0, 5.0)          # (horizontal, vertical)
    shape_accel_mps2: tuple[float, float] = (2.5, 1.0)   # A of the shaping (horizontal, vertical)
    # The vehicle starts trimmed: integrator and stages holding −disturbance / gain.
    start_trimmed: bool = True


#: Named plant models (``--plant``). ``ideal`` is the default and the paper reproduction's.
PLANTS: dict[str, PlantModel] = {
    "ideal": PlantModel(name="ideal"),
    # sim_bridge/calibration/px4.json (fitted to px4-step-responses-groundtruth.csv and the SIH
    # step recording tests/data/sitl-px4-steps.npz; the vertical stages to
    # tests/data/sitl-px4-vertical.npz).
    "px4": PlantModel(
        name="px4", delay_s=0.11, lag_s=0.1358, plant_gain=1.0215, drag_per_s=1.0154,
        disturbance_mps2=(-0.0137, -0.0009, 0.202), accel_ff_gain=1.0,
        pos_p=(0.95, 0.95, 1.0), vel_p=(1.8, 1.8, 4.0), vel_i=(0.4, 0.4, 2.0),
        vel_d=(0.2, 0.2, 0.0), integ_limit_mps2=6.0, reset_integrator_in_accel=True,
        delay_z_s=0.0, lag_z_s=0.005, vel_z_limits_mps=(-1.5, 3.0)),
    # sim_bridge/calibration/ardupilot.json numbers; AC_PosControl's kinematic target.
    "ardupilot": PlantModel(
        name="ardupilot", delay_s=0.0484, lag_s=0.073, plant_gain=1.0, drag_per_s=0.29,
        accel_ff_gain=0.9559, pos_p=(0.7385, 0.7385, 1.4978), vel_p=(1.8145, 1.8145, 4.099),
        vel_i=(1.0677, 1.0677, 1.0), vel_d=(0.0004, 0.0004, 0.0), integ_limit_mps2=6.0,
        reset_integrator_in_accel=False, kinematic_target=True, jerk_mps3=(5.14, 3.48),
        shape_accel_mps2=(2.48, 1.08)),
}


def _gain(dt: float, tau: float) -> float:
    """Exact discretisation of a first-order stage: y += (u − y)·(1 − e^(−dt/τ))."""
    return 1.0 if tau <= 0 else -math.expm1(-dt / tau)


def _sqrt_rate(err: np.ndarray, p: float, lim: float, dt: float) -> np.ndarray:
    """ArduPilot's ``sqrt_controller`` on error lengths ``err`` (k,) >= 0: linear (p·e) inside
    lim/p², square root outside (bounded second derivative lim), never more than e/dt."""
    linear = lim / (p * p)
    rate = np.where(err > linear, np.sqrt(2.0 * lim * np.maximum(err - 0.5 * linear, 0.0)),
                    err * p)
    return np.minimum(rate, err / dt)


def _sqrt_xy(err: np.ndarray, p: float, lim: float, dt: float) -> np.ndarray:
    """``sqrt_controller`` on the horizontal vectors ``err`` (n, 2): along each error."""
    length = np.sqrt(np.einsum("ij,ij->i", err, err))
    safe = np.where(length > 0, length, 1.0)
    return err * (_sqrt_rate(length, p, lim, dt) / safe)[:, None]


def _sqrt_z(err: np.ndarray, p: float, lim: float, dt: float) -> np.ndarray:
    """``sqrt_controller`` on the vertical errors ``err`` (n,)."""
    return np.sign(err) * _sqrt_rate(np.abs(err), p, lim, dt)


def _limit_rows(a: np.ndarray, limit: float) -> np.ndarray:
    """Each row's norm capped at ``limit`` (a copy)."""
    norm = np.sqrt(np.einsum("ij,ij->i", a, a))
    scale = np.minimum(1.0, limit / np.where(norm > 0, norm, 1.0))
    return a * scale[:, None]


class Plant:
    """The state of n vehicles' autopilots and airframes; :meth:`step` advances them by dt.

    ``x``, ``v`` (n, 3) are updated in place (they are the caller's arrays). Call
    :meth:`command` once per step with the setpoints in force (the same array objects while a
    setpoint is held: a new object is a new message), then :meth:`step` with the capped demand.
    """

    def __init__(self, model: PlantModel, *, n: int, dt: float, lag_s: float,
                 accel_limit_mps2: float | None):
        self.model = model
        self.dt = dt
        self.limit = accel_limit_mps2
        lag = lag_s if model.lag_s is None else model.lag_s
        self.lag_s = lag
        dz = model.delay_s if model.delay_z_s is None else model.delay_z_s
        lz = lag if model.lag_z_s is None else model.lag_z_s
        # Per axis (x, y, z): the vertical stages may differ from the horizontal ones.
        self.g1 = np.array([_gain(dt, model.delay_s)] * 2 + [_gain(dt, dz)])
        self.g2 = np.array([_gain(dt, lag)] * 2 + [_gain(dt, lz)])
        self.kp = np.array(model.pos_p)
        self.kv = np.array(model.vel_p)
        self.ki = np.array(model.vel_i)
        self.kd = np.array(model.vel_d)
        self.dist = np.array(model.disturbance_mps2)
        self.ideal_dynamics = (model.drag_per_s == 0 and model.plant_gain == 1.0
                               and not self.dist.any())
        # Trimmed start: the demand that holds the vehicle still against the disturbance.
        trim = (-self.dist / model.plant_gain if model.start_trimmed and model.plant_gain
                else np.zeros(3))
        self.s1 = np.repeat(trim[None], n, axis=0)
        self.s2 = self.s1.copy()
        self.integ = self.s1.copy()
        self.acc = np.zeros((n, 3))
        # ArduPilot's kinematic target and the propagated held command.
        self.form: str | None = None
        self._last: np.ndarray | None = None
        self.pt = np.zeros((n, 3))
        self.vt = np.zeros((n, 3))
        self.at = np.zeros((n, 3))
        self.pc = np.zeros((n, 3))
        self.vc = np.zeros((n, 3))
        self.ac = np.zeros((n, 3))

    def command(self, a_sp: np.ndarray, v: np.ndarray, x: np.ndarray,
                vel_sp: np.ndarray | None = None, pos_sp: np.ndarray | None = None
                ) -> np.ndarray:
        """The autopilot's acceleration demand (n, 3) for these setpoints (before the cap)."""
        if self.model.kinematic_target:
            return self._command_target(a_sp, v, x, vel_sp, pos_sp)
        m = self.model
        if vel_sp is None and pos_sp is None:
            if m.reset_integrator_in_accel:
                self.integ[:] = 0.0
                return a_sp
            return a_sp + self.integ
        vsp = v if vel_sp is None else vel_sp
        if pos_sp is not None:
            vsp = vsp + self.kp * (pos_sp - x)
        if m.vel_z_limits_mps is not None:
            vsp = vsp.copy()
            vsp[:, 2] = np.clip(vsp[:, 2], *m.vel_z_limits_mps)
        err = vsp - v
        lim = m.integ_limit_mps2
        self.integ = np.clip(self.integ + self.ki * err * self.dt, -lim, lim)
        return m.accel_ff_gain * a_sp + self.kv * err + self.integ - self.kd * self.acc

    def _command_target(self, a_sp: np.ndarray, v: np.ndarray, x: np.ndarray,
                        vel_sp: np.ndarray | None, pos_sp: np.ndarray | None) -> np.ndarray:
        """ArduPilot: shape the kinematic target towards the held command, then track it."""
        m, dt = self.model, self.dt
        form = ("accel" if vel_sp is None and pos_sp is None
                else "vel_accel" if pos_sp is None else "pos_vel_accel")
        if form != self.form:
            # init_xy_controller / init_z_controller: the target starts on the vehicle.
            self.pt[:] = x
            self.vt[:] = v
            self.at[:] = 0.0
            self.form = form
            self._last = None
        if a_sp is not self._last:
            # A new message: the guided target restarts from it.
            self._last = a_sp
            self.ac[:] = a_sp
            self.vc[:] = v if vel_sp is None else vel_sp
            self.pc[:] = x if pos_sp is None else pos_sp
        # The target moves on its own acceleration (update_pos_vel_accel).
        self.pt += self.vt * dt + 0.5 * self.at * dt * dt
        self.vt += self.at * dt
        target_acc = np.empty_like(self.at)
        if form == "accel":
            target_acc[:] = self.ac
        else:
            vel_in = self.vc.copy()
            for ax, sl in ((0, slice(0, 2)), (1, slice(2, 3))):
                j, a = m.jerk_mps3[ax], m.shape_accel_mps2[ax]
                if form == "pos_vel_accel":
                    err = self.pc[:, sl] - self.pt[:, sl]
                    corr = (_sqrt_xy(err, j / (4.0 * a), 0.75 * a, dt) if ax == 0
                            else _sqrt_z(err[:, 0], j / (4.0 * a), 0.75 * a, dt)[:, None])
                    vel_in[:, sl] += corr
                acc_corr = (j / a) * (vel_in[:, sl] - self.vt[:, sl])
                acc_corr = (_limit_rows(acc_corr, a) if ax == 0
                            else np.clip(acc_corr, -a, a))
                target_acc[:, sl] = acc_corr + self.ac[:, sl]
        # Jerk limit (shape_accel): a_t moves towards the target at most J·dt per step.
        for ax, sl in ((0, slice(0, 2)), (1, slice(2, 3))):
            step = target_acc[:, sl] - self.at[:, sl]
            self.at[:, sl] += _limit_rows(step, m.jerk_mps3[ax] * dt)
        # The held command is propagated as ArduPilot propagates the guided target.
        self.pc += self.vc * dt + 0.5 * self.ac * dt * dt
        self.vc += self.ac * dt
        # The position / velocity loop tracks the target (update_xy_controller / _z_).
        lim_xy, lim_z = m.shape_accel_mps2
        vsp = self.vt.copy()
        vsp[:, 0:2] += _sqrt_xy(self.pt[:, 0:2] - x[:, 0:2], self.kp[0], lim_xy, dt)
        vsp[:, 2] += _sqrt_z(self.pt[:, 2] - x[:, 2], self.kp[2], lim_z, dt)
        err = vsp - v
        lim = m.integ_limit_mps2
        self.integ = np.clip(self.integ + self.ki * err * dt, -lim, lim)
        return m.accel_ff_gain * self.at + self.kv * err + self.integ - self.kd * self.acc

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
        if (self.g1 < 1.0).any():
            self.s1 += (demand - self.s1) * self.g1
            self.s1[:, self.g1 >= 1.0] = demand[:, self.g1 >= 1.0]   # no stage: exactly it
            d = self.s1
        else:
            d = demand
        if (self.g2 < 1.0).any():
            self.s2 += (d - self.s2) * self.g2
            self.s2[:, self.g2 >= 1.0] = d[:, self.g2 >= 1.0]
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

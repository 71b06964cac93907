"""The airframe as the autopilot layer sees it: one object per vehicle around the physics step.

The physics itself (``sim_bridge.physics`` + ``sim_bridge.models``, owned by emu-physics) is a
pure ``step(state, command, dt, model, env)``; this module holds one vehicle's state, model,
environment and noise, and gives the personalities NED arrays. Everything is NED metres
relative to the vehicle's own EKF origin (its home on the ground), SI units.

Estimator noise is optional (``--noise none|sitl``, default none: the estimate is the truth).
With ``sitl`` the autopilot flies on its estimate, as real ones do: the environment's
``estimator_error`` is the noise model's slow error, so the loops see truth + error, the
*reported* state follows the setpoints and the true state (``--truth``) drifts by that error.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from typing import Protocol

import numpy as np

from sim_bridge import models, physics
from sim_bridge.physics import IDLE, Command

__all__ = ["GRAVITY_MPS2", "HAVE_PHYSICS", "IDLE", "Command", "FleetRows", "Plant"]

log = logging.getLogger(__name__)

GRAVITY_MPS2 = physics.GRAVITY_MPS2
HAVE_PHYSICS = True   # kept for callers written while physics.py did not exist yet


class FleetRows(Protocol):
    """What holds a plant's state while it is stepped with the fleet (the vectorised
    ``sim_bridge.fleetplant.FleetPhysics``, which binds plants, so this module names only
    what it asks of it): the state arrays, one row per plant, and row access."""

    s: dict[str, np.ndarray]

    def state_of(self, i: int) -> physics.VehicleState: ...

    def set_state(self, i: int, st: physics.VehicleState) -> None: ...

    def set_command(self, i: int, cmd: Command) -> None: ...


class Plant:
    """One vehicle's airframe: the true state, stepped at the fixed internal rate.

    ``personality`` ('px4' | 'ardupilot') and ``model`` ('calibrated' | 'ideal') select the
    response model; ``noise`` 'none' (estimate = truth) or 'sitl' (NoiseModel.px4_sih /
    ardupilot_sitl, the SITL reference's estimator error). Properties
    are true values as fresh arrays: ``pos_ned_m``, ``vel_ned_mps``, ``acc_ned_mps2`` (3,);
    ``on_ground``, ``yaw_rad``. ``wind_ned_mps`` / ``gust_std_mps``: the air's steady
    velocity and its gusts' rms per horizontal axis (physics ``Environment``); ``gust_seed``
    draws the gusts: the fleet passes one seed to every vehicle, because a gust is larger than
    a formation a few metres wide (independent gusts 0.3 m apart would be a wind field no
    atmosphere makes).
    """

    @property
    def backend(self) -> str:
        """What steps it (the startup line): ``physics``, or ``physics (vectorised)`` when
        stepped with the fleet (sim_bridge.fleetplant)."""
        return "physics" if self._fleet is None else "physics (vectorised)"

    def __init__(self, personality: str, model: str = "calibrated", seed: int = 0,
                 noise: str = "none", wind_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 gust_std_mps: float = 0.0, gust_seed: int = 0,
                 jump_ned_m: Callable[[float], tuple[float, float] | None] | None = None
                 ) -> None:
        self.personality = personality
        self.model_name = model
        self._rng = np.random.default_rng(seed)
        try:
            self.model = models.get_model(personality, model)
        except ValueError as exc:
            log.warning("model %s/%s unavailable (%s); using ideal", personality, model, exc)
            self.model = models.get_model(personality, "ideal")
        if noise == "none":
            # The default (lead decision): the estimate is the truth, no walk, no white noise.
            self.noise = physics.NoiseModel.none()
            self.env = physics.DEFAULT_ENV
        else:
            self.noise = (physics.NoiseModel.px4_sih(seed=seed) if personality == "px4"
                          else physics.NoiseModel.ardupilot_sitl(seed=seed))
            self.env = physics.Environment(estimator_error=self.noise.estimator_error)
        if any(wind_ned_mps) or gust_std_mps > 0:
            # The wind fault (sim_bridge.faults): the air moves; it acts through the drag.
            self.env = physics.Environment(wind_ned_mps=tuple(map(float, wind_ned_mps)),
                                           gust_std_mps=float(gust_std_mps), seed=gust_seed,
                                           estimator_error=self.env.estimator_error)
        self._jump = jump_ned_m
        if jump_ned_m is not None:
            # The jump fault: the estimator took in a position offset; the loops fly on it.
            base = self.env.estimator_error
            self.env = dataclasses.replace(self.env, estimator_error=_with_jump(base, jump_ned_m))
        self._state = physics.initial_state((0.0, 0.0, 0.0), model=self.model)
        # Set by sim_bridge.fleetplant when this plant is stepped with the fleet: the state
        # then lives in row _row of the fleet's arrays.
        self._fleet: FleetRows | None = None
        self._row = 0
        n = self.noise
        self._exact = n.pos_std_m == 0 and n.vel_std_mps == 0 and n._walk is None

    def believed_pos_ned_m(self) -> np.ndarray:
        """Where the autopilot believes it is (the true position plus a position jump in
        progress): hold, land and OFFBOARD/GUIDED entry capture this, so that a vehicle whose
        estimate jumped holds where it physically is."""
        p = self.state.pos_ned_m
        j = self._jump(self.state.time_s) if self._jump is not None else None
        if j is not None:
            p = p + np.array([j[0], j[1], 0.0])
        return p

    @property
    def state(self) -> physics.VehicleState:
        """The true state (physics.VehicleState); assigning one sets it."""
        f = self._fleet
        return self._state if f is None else f.state_of(self._row)

    @state.setter
    def state(self, value: physics.VehicleState) -> None:
        if self._fleet is None:
            self._state = value
        else:
            self._fleet.set_state(self._row, value)

    def step(self, cmd: Command, dt: float) -> None:
        """Advance the true state by ``dt`` sim seconds under ``cmd`` (stepped with the fleet:
        only record ``cmd``; ``FleetPhysics.step`` advances every plant of the tick)."""
        f = self._fleet
        if f is None:
            self._state = physics.step(self._state, cmd, dt, self.model, self.env)
        else:
            f.set_command(self._row, cmd)

    def _vec(self, name: str) -> np.ndarray:
        f = self._fleet
        return np.array(getattr(self._state, name)) if f is None else f.s[name][self._row].copy()

    @property
    def pos_ned_m(self) -> np.ndarray:
        return self._vec("pos")

    @property
    def vel_ned_mps(self) -> np.ndarray:
        return self._vec("vel")

    @property
    def acc_ned_mps2(self) -> np.ndarray:
        return self._vec("acc")

    @property
    def on_ground(self) -> bool:
        f = self._fleet
        return bool(self._state.on_ground if f is None else f.s["on_ground"][self._row])

    @property
    def yaw_rad(self) -> float:
        f = self._fleet
        return float(self._state.yaw_rad if f is None else f.s["yaw_rad"][self._row])

    def attitude(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) rad consistent with the rotor acceleration."""
        return physics.attitude(self.state)

    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """What the autopilot's estimator reports: (pos (3,), vel (3,)) NED."""
        return physics.estimate(self.state, self.noise, self._rng)

    def estimate_lists(self) -> tuple[list[float], list[float]]:
        """:meth:`estimate` as two lists of 3 Python floats (what the message builders use).
        Without noise the estimate is the state itself: no arrays built, no draw taken (the
        generator is untouched either way, as :func:`physics.estimate` leaves it)."""
        if self._exact:
            f = self._fleet
            if f is not None:
                return f.s["pos"][self._row].tolist(), f.s["vel"][self._row].tolist()
            s = self._state
            return list(s.pos), list(s.vel)
        pos, vel = self.estimate()
        return pos.tolist(), vel.tolist()


def _with_jump(base: Callable[[float], tuple] | None,
               jump: Callable[[float], tuple[float, float] | None]) -> Callable[[float], tuple]:
    zero = (0.0, 0.0, 0.0)

    def err(t: float) -> tuple:
        pe, ve, te = base(t) if base is not None else (zero, zero, zero)
        j = jump(t)
        if j is not None:
            pe = (pe[0] + j[0], pe[1] + j[1], pe[2])
        return pe, ve, te
    return err

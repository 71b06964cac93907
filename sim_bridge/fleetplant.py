"""All vehicles of one physics tick stepped together (:mod:`sim_bridge.fleetstep`).

:class:`FleetPhysics` takes over the true state of the :class:`~sim_bridge.plant.Plant`\\ s
bound to it: their states live in its arrays, one row each, and ``Plant.step`` only records
the command; :meth:`FleetPhysics.step` then advances every row at once. The plant's
properties read the row (``Plant.state`` builds a :class:`~sim_bridge.physics.VehicleState`
on demand and writes one back), so the personalities, the telemetry and the truth recorder see
what they saw before.

Which plants are bound (:func:`eligible`): a plain environment (no estimator error, no gusts),
and only when at least :data:`MIN_BATCH` of them would be: below that the numpy calls cost
more than the scalar step per vehicle. Everything else keeps the scalar
:func:`sim_bridge.physics.step`, which stays the reference.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

import numpy as np

from sim_bridge import fleetstep as fs
from sim_bridge.state import COMMAND_KINDS, PhysicsError, VehicleState

if TYPE_CHECKING:
    from sim_bridge.plant import Plant
    from sim_bridge.state import Command

log = logging.getLogger(__name__)

#: Fewest plants worth a vectorised step (measured: the step's ~150 numpy calls cost about
#: what the scalar step costs for 30 vehicles).
MIN_BATCH = 32


def eligible(plant: Plant) -> bool:
    """A plant the vectorised step reproduces: plain environment (steady wind allowed)."""
    env = plant.env
    return env.estimator_error is None and env._gusts is None


class FleetPhysics:
    """The true states of ``plants`` as arrays, stepped together (module docstring)."""

    def __init__(self, plants: list[Plant]) -> None:
        n = len(plants)
        self.plants = plants
        self.s: dict[str, np.ndarray] = {f: np.zeros((n, 3)) for f in fs.VEC_FIELDS}
        self.s.update(time_s=np.zeros(n), yaw_rad=np.zeros(n), on_ground=np.zeros(n, bool),
                      kin_valid=np.zeros(n, bool), mode=np.zeros(n, np.int64))
        self.cmds = fs.Commands.empty(n)
        self._last_cmd: list[Command | None] = [None] * n
        self._models: list[object] = [None] * n
        self.mp = np.zeros((n, len(fs.MODEL_FIELDS)))
        self._max_substep = np.zeros(n)
        self.wind = np.array([p.env.wind_ned_mps for p in plants], dtype=float).reshape(n, 3)
        self.ground = np.array([p.env.ground_down_m for p in plants], dtype=float)
        self.gravity = np.array([p.env.gravity_mps2 for p in plants], dtype=float)
        for i, p in enumerate(plants):
            self.set_state(i, p._state)
            p._fleet, p._row = self, i

    # ------------------------------------------------------------ rows <-> objects
    def state_of(self, i: int) -> VehicleState:
        s = self.s
        return VehicleState(
            time_s=float(s["time_s"][i]), pos=tuple(s["pos"][i].tolist()),
            vel=tuple(s["vel"][i].tolist()), acc=tuple(s["acc"][i].tolist()),
            thrust=tuple(s["thrust"][i].tolist()), yaw_rad=float(s["yaw_rad"][i]),
            on_ground=bool(s["on_ground"][i]), delay=tuple(s["delay"][i].tolist()),
            lag=tuple(s["lag"][i].tolist()), integ=tuple(s["integ"][i].tolist()),
            kin_valid=bool(s["kin_valid"][i]), kin_pos=tuple(s["kin_pos"][i].tolist()),
            kin_vel=tuple(s["kin_vel"][i].tolist()), kin_acc=tuple(s["kin_acc"][i].tolist()),
            mode=COMMAND_KINDS[int(s["mode"][i])])

    def set_state(self, i: int, st: VehicleState) -> None:
        s = self.s
        for f in fs.VEC_FIELDS:
            s[f][i] = getattr(st, f)
        s["time_s"][i] = st.time_s
        s["yaw_rad"][i] = st.yaw_rad
        s["on_ground"][i] = st.on_ground
        s["kin_valid"][i] = st.kin_valid
        s["mode"][i] = fs.KIND[st.mode]

    def set_command(self, i: int, cmd: Command) -> None:
        if cmd is not self._last_cmd[i]:
            self.cmds.set(i, cmd)
            self._last_cmd[i] = cmd

    def unbind(self) -> None:
        """Give every plant its state back as an object (the scalar step from now on)."""
        for i, p in enumerate(self.plants):
            p._state = self.state_of(i)
            p._fleet = None

    # ------------------------------------------------------------ the step
    def _refresh_models(self) -> None:
        models = self._models
        for i, p in enumerate(self.plants):
            m = p.model
            if m is not models[i]:   # a PARAM_SET replaced it (PX4 gains)
                self.mp[i] = fs.model_row(m)
                self._max_substep[i] = m.max_substep_s
                models[i] = m

    def step(self, dt: float) -> None:
        """Every row by ``dt`` under its last command (physics.step, vectorised)."""
        if not (dt >= 0.0 and math.isfinite(dt)):
            raise PhysicsError(f"dt: expected a finite number >= 0 (got {dt!r})")
        if dt == 0.0:
            return
        self._refresh_models()
        ms = self._max_substep
        n_sub = np.where(dt <= ms, 1, np.ceil(dt / ms - 1e-9)).astype(np.int64)
        for n in np.unique(n_sub).tolist():
            rows = None if len(n_sub) and (n_sub == n).all() else np.flatnonzero(n_sub == n)
            self._advance(rows, int(n), dt / n)

    def _advance(self, rows: np.ndarray | None, n: int, h: float) -> None:
        if rows is None:
            s, c, mp = self.s, self.cmds, self.mp
            wind, ground, gravity = self.wind, self.ground, self.gravity
        else:
            s = {k: v[rows] for k, v in self.s.items()}
            c, mp = self.cmds.take(rows), self.mp[rows]
            wind, ground, gravity = self.wind[rows], self.ground[rows], self.gravity[rows]
        for _ in range(n):
            s = fs.substep(s, c, h, mp, wind, ground, gravity)
        if rows is None:
            self.s = s
        else:
            for k, v in s.items():
                self.s[k][rows] = v


def bind(plants: list[Plant]) -> FleetPhysics | None:
    """Bind the eligible plants to one :class:`FleetPhysics` if there are enough of them."""
    ok = [p for p in plants if eligible(p)]
    if len(ok) < MIN_BATCH:
        return None
    log.info("vectorised physics for %d of %d vehicles", len(ok), len(plants))
    return FleetPhysics(ok)


def _bench() -> None:
    """``python -m sim_bridge.fleetplant``: CPU per physics tick, one by one vs vectorised."""
    import time

    from sim_bridge.physics import Command, initial_state
    from sim_bridge.plant import IDLE, Plant

    fly = Command("vel_accel", vel_ned_mps=(1.0, 0.5, -1.0), acc_ned_mps2=(0.2, 0.0, 0.0))
    print("CPU ms per tick (time.process_time, dt 0.01 s, 200 ticks)")
    print(f"{'model':<22}{'vehicles':>9}{'situation':>12}{'one by one':>12}{'vectorised':>12}")
    for personality, kind in (("px4", "ideal"), ("px4", "calibrated"),
                              ("ardupilot", "calibrated")):
        for n in (32, 200, 500, 1000):
            for label, cmd in (("idle", IDLE), ("flying", fly)):
                row = []
                for vectorised in (False, True):
                    plants = [Plant(personality, kind) for _ in range(n)]
                    if cmd is not IDLE:
                        for p in plants:
                            p.state = initial_state((0.0, 0.0, -10.0), on_ground=False,
                                                    model=p.model)
                    fleet = FleetPhysics(plants) if vectorised else None
                    t0 = time.process_time()
                    for _ in range(200):
                        for p in plants:
                            p.step(cmd, 0.01)
                        if fleet is not None:
                            fleet.step(0.01)
                    row.append((time.process_time() - t0) / 200 * 1e3)
                print(f"{personality + '/' + kind:<22}{n:>9}{label:>12}{row[0]:>12.3f}"
                      f"{row[1]:>12.3f}")


if __name__ == "__main__":
    _bench()

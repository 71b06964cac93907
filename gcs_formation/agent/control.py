"""The controller of one agent (the distributed mode, docs/distributed.md).

An agent evaluates the same ``FormationController`` as the central station over the fleet as
it sees it: its own vehicle (measured over its MAVLink link) and its neighbours (their states
from the broker); only its own row is sent. Two things differ, both here:

* **The leader reference.** The reference agent integrates it as the station does; every other
  agent *follows* the reference the reference agent publishes (position, velocity,
  acceleration and their time), extrapolated by its age. When that stream is stale the
  follower brakes its last copy to rest at ``hold_decel_mps2`` (what ``hold`` does to the
  station's reference), so every agent stops the same way without hearing from the others.
* **The neighbours' rows of the law.** With ``law_input: model`` the law runs on each
  vehicle's ideal model; a neighbour's model is its own agent's (published with its
  acceleration), moved forward by its age, not a copy integrated here from a command this
  agent guessed for it.

Pure: no I/O, no clock (the caller passes the published samples with station-time stamps).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from gcs_formation.control.controller import FormationController


@dataclass(frozen=True)
class Sample:
    """A published state: (3,) ENU arrays, ``t_s`` the station time it is valid at."""

    pos_m: np.ndarray
    vel_mps: np.ndarray
    accel_mps2: np.ndarray
    t_s: float
    held: bool = False

    def at(self, now_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(position, velocity) extrapolated to ``now_s`` under the sample's acceleration."""
        dt = max(0.0, now_s - self.t_s)
        return (self.pos_m + self.vel_mps * dt + 0.5 * self.accel_mps2 * dt * dt,
                self.vel_mps + self.accel_mps2 * dt)


def brake(x: np.ndarray, v: np.ndarray, decel_mps2: float, dt_s: float
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, v, a) after braking for ``dt_s`` at ``decel_mps2`` along -v, stopping at rest."""
    speed = float(np.linalg.norm(v))
    if speed <= 0 or dt_s <= 0:
        return x.copy(), v.copy(), (np.zeros(3) if speed <= 0 else -decel_mps2 * v / speed)
    u = v / speed
    t_stop = speed / decel_mps2
    tau = min(dt_s, t_stop)
    x2 = x + u * (speed * tau - 0.5 * decel_mps2 * tau * tau)
    if tau >= t_stop:
        return x2, np.zeros(3), np.zeros(3)
    return x2, u * (speed - decel_mps2 * tau), -decel_mps2 * u


class AgentController(FormationController):
    """``FormationController`` for agent ``own``.

    ``reference``: None for the reference agent (it integrates the reference itself), else a
    callable returning the latest published reference :class:`Sample` (or None) and whether it
    is fresh. ``neighbour_law(j, now_s)``: neighbour ``j``'s published model state at
    ``now_s`` (or None: use the measurement, as the station would).
    """

    def __init__(self, law: Any, *, leader_start_m: np.ndarray, settings: Any, seed: int,
                 own: int,
                 reference: Callable[[], tuple[Sample | None, bool]] | None = None,
                 neighbour_law: Callable[[int, float], tuple[np.ndarray, np.ndarray] | None]
                 | None = None):
        super().__init__(law, leader_start_m=leader_start_m, settings=settings, seed=seed)
        self.own = int(own)
        self.reference = reference
        self.neighbour_law = neighbour_law
        #: Follower: True while the reference stream is fresh and followed.
        self.following = False
        self._now: float | None = None
        if reference is not None:
            self.escape = None     # the reference agent leaves local minima for everyone

    @property
    def follower(self) -> bool:
        return self.reference is not None

    def hold(self) -> None:
        if not self.follower:
            super().hold()
            return
        # The published reference is the formation's; a follower's own hold only marks it
        # (the reference agent holds the reference when it hears of it).
        self._held = True

    def resume(self) -> None:
        if not self.follower:
            super().resume()
            return
        self._held = False

    def retarget(self, target_m: np.ndarray) -> None:
        if not self.follower:
            super().retarget(target_m)
            return
        self.law = self.law.with_target(np.array(target_m, dtype=np.float64).reshape(3))

    def _advance_reference(self, now_s: float) -> tuple[np.ndarray, np.ndarray]:
        if self.reference is None:
            return super()._advance_reference(now_s)
        if self._t_ref is None:
            self._t_ref = now_s
        sample, fresh = self.reference()
        if sample is not None and fresh:
            x, v = sample.at(now_s)
            self._xd, self._vd = x, v
            self._ad = np.array(sample.accel_mps2, dtype=float)
            self._t_ref = now_s
            self.following = True
            return x.copy(), v.copy()
        self.following = False
        self._xd, self._vd, self._ad = brake(self._xd, self._vd,
                                             self.settings.hold_decel_mps2,
                                             max(0.0, now_s - self._t_ref))
        self._t_ref = now_s
        return self._xd.copy(), self._vd.copy()

    def tick(self, now_s: float, pos_m: np.ndarray, vel_mps: np.ndarray, age_s: np.ndarray,
             active: np.ndarray) -> Any:
        self._now = now_s
        return super().tick(now_s, pos_m, vel_mps, age_s, active)

    def _model_state(self, x: np.ndarray, v: np.ndarray, act: np.ndarray, dt: float
                     ) -> tuple[np.ndarray, np.ndarray]:
        mx, mv = super()._model_state(x, v, act, dt)
        if self.neighbour_law is None or self._now is None:
            return mx, mv
        for j in range(self.n):
            if j == self.own or not act[j]:
                continue
            got = self.neighbour_law(j, self._now)
            if got is not None:
                mx[j], mv[j] = got
        return mx, mv

    def own_model(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(position, velocity, acceleration) of this agent's own model after the last tick:
        what its neighbours' laws should see of it."""
        if self._model_x is None or self._model_v is None:
            return None
        i = self.own
        return self._model_x[i].copy(), self._model_v[i].copy(), self._u_prev[i].copy()

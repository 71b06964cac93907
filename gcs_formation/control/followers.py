"""No follower left behind: a follower stalled in its own local minimum is led out along the
leader reference's own track (switch ``follower_escape``; docs/control.md "Narrow passages").

The escape (escape.py) takes the leader reference out of a local minimum, and the passage
logic (passage.py) reshapes the formation where the way is narrower than it; a follower can
still be pressed against a wall its slot lies behind (no template fitted, an obstacle the
look-ahead did not see, a start behind a wall). ``FollowerEscape.step`` runs in the tick:

1. **Breadcrumbs.** The reference's positions every ``crumb_m`` of its travel: a path that
   the reference itself has flown, so one that goes round (or through) whatever is there.
2. **Stall detection**, per vehicle, as the escape does for the reference: a slot error above
   ``stall_error_m`` that has not improved by ``stall_progress_m`` for ``stall_window_s``
   while the vehicle has travelled less than ``stall_travel_m`` (one that travels is chasing
   a slot that moves away: slow, not trapped; the clocks stop while the formation is held or
   reshaping).
3. **Sub-goals.** From the stalled vehicle, the latest breadcrumb it can reach in a straight
   line keeping ``clearance_m`` from every surface, then line of sight along the breadcrumbs
   to the first point from which its slot is in view, then the slot. A vehicle whose slot is
   in plain view is slow, not trapped: it is left to the law.
4. **Led out at rest.** The reference holds; the vehicle's offset alone is moved, leg by leg,
   to each sub-goal (the controller's ``reshape`` at ``lead_speed_mps``, each leg refused
   unless it keeps the operator's reshape separation check to every other slot); at its slot
   the offset is its own again and the reference resumes. A vehicle that cannot be led out
   (no breadcrumb in reach, a leg refused, ``max_leads`` tries) is reported and left.

Pure numpy over the controller's public interface; no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gcs_formation.control.shapes import pair_min_along, required_separation_m

from .forces import Obstacles
from .passage import slot_clearance

__all__ = ["FollowerEscape", "FollowerEscapeSettings", "FollowerEvent", "make_follower_escape"]


@dataclass(frozen=True, kw_only=True)
class FollowerEscapeSettings:
    """Tuning (units in the names)."""

    collision_distance_m: float = 0.2
    #: Above the deformation round an obstacle at Table 1's speed (1.06 m measured for 10 s
    #: in the paper scenario): a stall is a vehicle held well off its slot.
    stall_error_m: float = 2.0
    stall_window_s: float = 10.0
    stall_progress_m: float = 0.25
    #: A vehicle that has travelled this far (m) since its error last improved is following
    #: a slot that moves away, not pressed into a minimum: its window starts again. On
    #: ArduCopter SITL a follower lagging at 4 m/s behind a fast reference was taken for
    #: stalled and led 27 m back (docs/control.md "The long leg").
    stall_travel_m: float = 5.0
    crumb_m: float = 0.5
    #: Every leg of a vehicle's way out keeps this much from every surface.
    clearance_m: float = 0.75
    #: A sub-goal is reached within this (m), or after ``leg_timeout_s`` past its blend.
    reach_m: float = 0.3
    leg_timeout_s: float = 10.0
    check_every_s: float = 0.2
    max_leads: int = 3
    #: Peak speed and acceleration of the led vehicle's slot (m/s, m/s²). Faster than the
    #: operator's reshape (0.25 m/s, set so that slots moving in a moving formation keep their
    #: margins): here the formation is at rest and only this one slot moves.
    lead_speed_mps: float = 1.0
    lead_accel_mps2: float = 1.0

    def duration_s(self, move_m: float) -> float:
        """The smoothstep's length for a move: peak speed 1.5·D/T, acceleration 6·D/T²."""
        return max(1.0, 1.5 * move_m / self.lead_speed_mps,
                   math.sqrt(6.0 * move_m / self.lead_accel_mps2))


@dataclass(frozen=True)
class FollowerEvent:
    """``t_s``, ``kind`` (``stall``, ``led-out``, ``left``), ``vehicle`` index, ``detail``."""

    t_s: float
    kind: str
    vehicle: int
    detail: str


def _segment_clear(a: np.ndarray, b: np.ndarray, obstacles: Obstacles, clearance: float
                   ) -> bool:
    n = max(2, math.ceil(float(np.linalg.norm(b - a)) / 0.25) + 1)
    pts = a + np.outer(np.linspace(0.0, 1.0, n), b - a)
    return bool(slot_clearance(pts, obstacles).min() >= clearance)


@dataclass
class FollowerEscape:
    """The follower escape of one flight: ``step`` once per tick (see the module docstring)."""

    obstacles: Obstacles
    settings: FollowerEscapeSettings
    n: int
    events: list[FollowerEvent] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.need_m = required_separation_m(self.settings.collision_distance_m)
        self.crumbs: list[np.ndarray] = []
        self._best = np.full(self.n, np.inf)
        self._best_t = np.full(self.n, np.nan)
        self._best_x = np.full((self.n, 3), np.nan)
        self._leads = np.zeros(self.n, dtype=int)
        self._next = -math.inf
        # The vehicle being led: (index, remaining sub-goals, its own offset, leg start time).
        self._lead: tuple[int, list[np.ndarray], np.ndarray, float | None] | None = None

    @property
    def leading(self) -> int | None:
        """The vehicle being led out now, or None."""
        return None if self._lead is None else self._lead[0]

    def path(self, x_m: np.ndarray, slot_m: np.ndarray) -> list[np.ndarray] | None:
        """Sub-goals from ``x_m`` to ``slot_m`` along the breadcrumbs (the slot last), or None
        when no breadcrumb is in reach."""
        c = self.settings.clearance_m
        if _segment_clear(x_m, slot_m, self.obstacles, c):
            return [slot_m]
        k = next((j for j in range(len(self.crumbs) - 1, -1, -1)
                  if _segment_clear(x_m, self.crumbs[j], self.obstacles, c)), None)
        if k is None:
            return None
        out = [self.crumbs[k]]
        while not _segment_clear(out[-1], slot_m, self.obstacles, c):
            j = next((j for j in range(len(self.crumbs) - 1, k, -1)
                      if _segment_clear(self.crumbs[k], self.crumbs[j], self.obstacles, c)),
                     None)
            if j is None:
                return None
            k = j
            out.append(self.crumbs[k])
        out.append(slot_m)
        return out

    def _event(self, t: float, kind: str, i: int, detail: str) -> None:
        self.events.append(FollowerEvent(t, kind, i, detail))

    def step(self, ctl: Any, t_s: float, x_d: np.ndarray, x_m: np.ndarray,
             active: np.ndarray) -> None:
        """Drop a breadcrumb, watch the followers, lead a stalled one out."""
        if not self.crumbs or np.linalg.norm(x_d - self.crumbs[-1]) >= self.settings.crumb_m:
            self.crumbs.append(np.array(x_d, dtype=float))
        if self._lead is not None:
            self._lead_on(ctl, t_s, x_d, x_m)
            return
        if ctl.reshaping or ctl.held:
            # Stalls are judged in free flight only: the clocks start again after.
            self._best[:] = np.inf
            return
        if t_s < self._next:
            return
        self._next = t_s + self.settings.check_every_s
        s = self.settings
        err = np.linalg.norm(x_m - (x_d + ctl.offsets_m), axis=1)
        travelled = np.linalg.norm(x_m - self._best_x, axis=1) >= s.stall_travel_m
        better = (err < self._best - s.stall_progress_m) | travelled
        self._best = np.where(better, err, self._best)
        self._best_t = np.where(better, t_s, self._best_t)
        self._best_x = np.where(better[:, None], x_m, self._best_x)
        stalled = (active & (err > s.stall_error_m) & (t_s - self._best_t >= s.stall_window_s)
                   & (self._leads < s.max_leads))
        if stalled.any():
            self._start(ctl, t_s, x_d, x_m, np.where(stalled, err, -np.inf))

    def _start(self, ctl: Any, t: float, x_d: np.ndarray, x_m: np.ndarray, err: np.ndarray
               ) -> bool:
        """Lead out the vehicle of largest ``err`` (n,) (−inf: not a candidate); True if
        started (the reference is then held)."""
        i = int(np.argmax(err))
        own = ctl.offsets_m[i].copy()
        self._leads[i] += 1
        self._best[i] = np.inf
        path = self.path(x_m[i], x_d + own)
        if path is not None and len(path) == 1:
            # Its slot is in plain view: slow (a cap, a neighbour), not trapped behind an
            # obstacle; holding the formation for it would not lead it anywhere.
            self._leads[i] -= 1
            self._best_t[i] = t
            return False
        if path is None:
            self._event(t, "left", i, f"vehicle {i} stalled {err[i]:.2f} m from its slot at "
                        f"{np.round(x_m[i], 2).tolist()}; no way to its slot along the "
                        "reference's track")
            return False
        self._event(t, "stall", i, f"vehicle {i} stalled {err[i]:.2f} m from its slot at "
                    f"{np.round(x_m[i], 2).tolist()}: leading it out by {len(path)} sub-goals")
        ctl.hold()
        self._lead = (i, path, own, None)
        self._leg(ctl, t, x_d)
        return True

    def _leg(self, ctl: Any, t: float, x_d: np.ndarray) -> None:
        """Start the next leg: vehicle i's offset to its next sub-goal (refused legs end it)."""
        assert self._lead is not None
        i, path, own, _ = self._lead
        offsets = ctl.offsets_m
        new = offsets.copy()
        new[i] = own if len(path) == 1 else path[0] - x_d
        others = np.arange(self.n) != i
        if others.any():
            gap = pair_min_along(offsets[i] - offsets[others], new[i] - new[others]).min()
            if gap < self.need_m:
                self._event(t, "left", i, f"vehicle {i}: the leg to "
                            f"{np.round(path[0], 2).tolist()} would pass {gap:.2f} m from "
                            f"another slot (< {self.need_m:.3g} m)")
                self._end(ctl, t, back=True)
                return
        move = float(np.linalg.norm(new[i] - offsets[i]))
        ctl.reshape(new, self.settings.duration_s(move))
        self._lead = (i, path, own, None)

    def _lead_on(self, ctl: Any, t: float, x_d: np.ndarray, x_m: np.ndarray) -> None:
        assert self._lead is not None
        i, path, own, done_at = self._lead
        if ctl.reshaping:
            return
        if done_at is None:
            self._lead = (i, path, own, t)
            done_at = t
        target = x_d + ctl.offsets_m[i]
        reached = float(np.linalg.norm(x_m[i] - target)) <= self.settings.reach_m
        if not reached and t - done_at < self.settings.leg_timeout_s:
            return
        path = path[1:]
        if not path:
            self._event(t, "led-out", i, f"vehicle {i} back at its slot")
            self._lead = None
            # Others left behind too are led out before the formation flies on.
            err = np.linalg.norm(x_m - (x_d + ctl.offsets_m), axis=1)
            far = (err > self.settings.stall_error_m) & (self._leads < self.settings.max_leads)
            if far.any() and self._start(ctl, t, x_d, x_m, np.where(far, err, -np.inf)):
                return
            self._lead = (i, [], own, None)
            self._end(ctl, t, back=False)
            return
        self._lead = (i, path, own, None)
        self._leg(ctl, t, x_d)

    def _end(self, ctl: Any, t: float, *, back: bool) -> None:
        assert self._lead is not None
        i, _, own, _ = self._lead
        self._lead = None
        self._best[:] = np.inf
        if back:
            new = ctl.offsets_m.copy()
            new[i] = own
            move = float(np.linalg.norm(new[i] - ctl.offsets_m[i]))
            ctl.reshape(new, self.settings.duration_s(move))
        if ctl.escape is not None:
            ctl.escape.reset_progress()
        ctl.resume()


def make_follower_escape(law: Any, settings: FollowerEscapeSettings | None
                         ) -> FollowerEscape | None:
    """The follower escape for ``law``, or None when off (settings None, switch
    ``follower_escape`` off) or there are no obstacles."""
    if (settings is None or not getattr(law.switches, "follower_escape", False)
            or not len(law.obstacles) or law.n < 2):
        return None
    return FollowerEscape(obstacles=law.obstacles, settings=settings, n=law.n)

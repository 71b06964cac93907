"""Narrow passages: the formation changes shape where the way ahead is narrower than it, and
takes its shape back after (switch ``passage``; docs/control.md "Narrow passages").

The law deforms a formation round an isolated obstacle, but where the free space ahead is
narrower than the formation on *both* sides (a gate in a wall, a corridor) a vehicle whose
slot lies inside the wall is pressed against it for good: its own local minimum, which the
leader reference's escape (escape.py) does not see. Following Alonso-Mora et al. ("Multi-robot
formation control and object transport in dynamic environments via constrained
optimization", IJRR 2017: choose the formation template that fits the free region ahead),
``Passage.step`` runs in the controller's tick every ``check_every_s``:

1. **Narrow ahead?** Along the straight line from the reference towards its goal (the
   escape's waypoint, else the target), for ``lookahead`` metres (the formation's radius +
   the obstacle influence range d_o + the braking distance + ``lookahead_m``), rays across the
   direction of travel (horizontal and vertical) measure the free width at each sample. The
   way is narrow where a width is less than the formation's extent across it plus twice
   ``fit_clearance_m``: an obstacle on one side only leaves room (the law deforms round it)
   and never triggers.
2. **A template that fits.** Candidates, in order of preference: the current shape centred on
   the reference's path, the same turned 90° about the direction of travel, scaled to 0.75 and
   0.5, and a column along the direction of travel, ahead of the reference. A candidate's score
   is the smallest clearance of any of its slots to an obstacle's surface along the look-ahead;
   the first whose score reaches ``fit_clearance_m`` and is within ``prefer_within_m`` of the
   best is taken, else the best if it beats the current shape by ``hysteresis_m``. Slots are
   assigned to vehicles by the minimum sum of squared moves (assign.py, CAPT), and a candidate
   is refused unless every pair keeps ``shapes.required_separation_m(collision
   distance)`` on the way (the operator's reshape check, ``pair_min_along``) and in the new
   shape keeps twice that.
3. **Reshape at rest.** The reference holds (brakes to rest), the offsets blend in over
   ``shapes.blend_duration_s`` of the largest move (the operator's reshape speed),
   the reference resumes (the escape's stall clock restarted, so the wait is not a stall).
4. **Back to shape.** Once the nominal shape clears ``fit_clearance_m`` along the look-ahead
   and every intermediate shape of the blend back clears the margin where the reference
   is, the reference holds again and the nominal shape blends back.

Pure numpy over the controller's public interface (``hold``, ``resume``, ``reshape``,
``offsets_m``, ``reshaping``, ``held``, ``escape``, ``law``); no I/O, no clock (times are the
tick's). Arrays (n, 3) ENU m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gcs_formation.control.shapes import blend_duration_s, required_separation_m

from .assign import assign_slots, min_separation_along
from .forces import Obstacles

__all__ = ["Passage", "PassageEvent", "PassageSettings", "candidates", "free_width",
           "make_passage", "slot_clearance"]

_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True, kw_only=True)
class PassageSettings:
    """Tuning of the passage logic (units in the names)."""

    #: ``limits.collision_distance_m``: the reshape's separation check is 1.25 × this.
    collision_distance_m: float = 0.2
    #: ``limits.obstacle_margin_m`` (None: the collision distance): the least clearance of
    #: a slot on the way back to shape.
    obstacle_margin_m: float | None = None
    #: A template fits where every slot keeps this much from every surface: about where the
    #: followers' obstacle repulsion falls below their formation attraction (k3·α4 Khatib
    #: term with d_o = 2 m: ≈ 60 m/s² at 1.5 m, ≈ 6 m/s² at 1.9 m).
    fit_clearance_m: float = 1.5
    #: Look-ahead beyond the formation's radius, d_o and the braking distance (m).
    lookahead_m: float = 3.0
    sample_m: float = 0.5
    check_every_s: float = 0.2
    hysteresis_m: float = 0.3
    #: A template nearer the nominal shape is preferred only within this of the clearest (m).
    prefer_within_m: float = 0.2
    #: Time the vehicles get to reach their new slots before the reference moves on (s).
    settle_s: float = 2.0
    scales: tuple[float, ...] = (0.75, 0.5)

    @property
    def probe_m(self) -> float:
        """Half the fit clearance: the reference's own path must keep this much (it cannot
        push through less: its repulsion would exceed its attraction), and the free width is
        measured with a ball of this radius."""
        return 0.5 * self.fit_clearance_m

    @property
    def margin_m(self) -> float:
        return (self.collision_distance_m if self.obstacle_margin_m is None
                else float(self.obstacle_margin_m))


@dataclass(frozen=True)
class PassageEvent:
    """``t_s`` (the tick's time), ``kind`` (``reshape``, ``restore``, ``no-fit``), ``detail``."""

    t_s: float
    kind: str
    detail: str


def slot_clearance(points_m: np.ndarray, obstacles: Obstacles) -> np.ndarray:
    """(k,) distance of each point (k, 3) to the nearest obstacle surface (inf: none)."""
    p = np.asarray(points_m, dtype=float).reshape(-1, 3)
    if len(obstacles) == 0:
        return np.full(len(p), np.inf)
    d = np.linalg.norm(p[:, None, :] - obstacles.centers_m[None], axis=2) - obstacles.radii_m
    return d.min(axis=1)


def free_width(points_m: np.ndarray, e: np.ndarray, obstacles: Obstacles, cap_m: float,
               probe_m: float = 0.0) -> np.ndarray:
    """(k,) free width across unit direction ``e`` at each point (k, 3): how far a ball of
    radius ``probe_m`` moves along +e and along −e before it touches a surface, each capped
    at ``cap_m``, plus its diameter (0 where it touches one already). The probe makes point
    obstacles and the holes between spheres count: a row of points 0.8 m apart is a wall to a
    probe of radius 0.75 m, not the open space a thin ray would see between them."""
    p = np.asarray(points_m, dtype=float).reshape(-1, 3)
    if len(obstacles) == 0:
        return np.full(len(p), 2.0 * (cap_m + probe_m))
    rel = p[:, None, :] - obstacles.centers_m[None]            # (k, m, 3)
    cc = np.einsum("kmi,kmi->km", rel, rel) - (obstacles.radii_m + probe_m) ** 2
    inside = (cc <= 0).any(axis=1)
    total = np.full(len(p), 2.0 * probe_m)
    for sign in (1.0, -1.0):
        b = sign * np.einsum("kmi,i->km", rel, e)
        disc = b * b - cc
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        hit = (disc >= 0) & (t >= 0)
        total += np.minimum(np.where(hit, t, np.inf).min(axis=1), cap_m)
    return np.where(inside, 0.0, total)


def _frame(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit directions across the unit direction of travel ``d``: horizontal, vertical."""
    h = np.cross(_UP, d)
    if np.linalg.norm(h) < 1e-6:
        h = np.array([0.0, 1.0, 0.0])
    h /= np.linalg.norm(h)
    return h, np.cross(d, h)


def candidates(offsets_m: np.ndarray, d: np.ndarray, *, spacing_m: float,
               scales: tuple[float, ...] = (0.75, 0.5)) -> list[tuple[str, np.ndarray]]:
    """Templates (name, (n, 3) offsets) for a passage along unit ``d``, in order of
    preference; slots not yet assigned to vehicles (row k is not vehicle k)."""
    off = np.asarray(offsets_m, dtype=float)
    h, w = _frame(d)
    along = off @ d
    # Centred on the reference's path: the lateral centroid removed.
    lat = off - np.outer(along, d)
    lat -= lat.mean(axis=0)
    out = [("centred", np.outer(along, d) + lat)]
    a_h, a_w = lat @ h, lat @ w
    out.append(("turned", np.outer(along, d) + np.outer(-a_w, h) + np.outer(a_h, w)))
    out += [(f"scaled {s:g}", np.outer(along, d) + s * lat) for s in scales]
    # The column leads the reference: once the reference is through, so is every vehicle,
    # and the shape comes back beside the passage (inside the obstacles' influence range,
    # not after it, where the return would count as formation error).
    n = len(off)
    out.append(("column", np.outer(spacing_m * np.arange(n - 1, -1, -1.0), d)))
    return out


@dataclass
class Passage:
    """The passage logic of one flight (see the module docstring): ``step`` once per tick."""

    obstacles: Obstacles
    settings: PassageSettings
    d_o_m: float
    events: list[PassageEvent] = field(default_factory=list)
    mode: str = "nominal"          # nominal, to-passage, passing, restoring

    def __post_init__(self) -> None:
        s = self.settings
        self.need_m = required_separation_m(s.collision_distance_m)
        self.spacing_m = max(1.0, 2.0 * self.need_m)
        self._next = -math.inf
        self._nominal: np.ndarray | None = None
        self._done_at: float | None = None
        self._no_fit_logged = False

    # -- geometry -------------------------------------------------------------------------

    def _samples(self, x_d: np.ndarray, d: np.ndarray, length: float) -> np.ndarray:
        """Points ahead on the line, stopped before the first one the reference cannot reach
        (closer than ``probe_m`` to a surface: the reference turns there, it does not go
        through)."""
        s = np.arange(0.0, length + 1e-9, self.settings.sample_m)
        pts = x_d + np.outer(s, d)
        bad = slot_clearance(pts, self.obstacles) < self.settings.probe_m
        if bad.any():
            pts = pts[:max(1, int(np.argmax(bad)))]
        return pts

    def _score(self, pts: np.ndarray, offsets: np.ndarray) -> float:
        slots = (pts[:, None, :] + offsets[None]).reshape(-1, 3)
        return float(slot_clearance(slots, self.obstacles).min())

    def _narrow(self, pts: np.ndarray, d: np.ndarray, offsets: np.ndarray) -> bool:
        fit = self.settings.fit_clearance_m
        for e in _frame(d):
            proj = offsets @ e
            extent = float(proj.max() - proj.min())
            cap = extent + 2.0 * fit + 1.0
            width = free_width(pts, e, self.obstacles, cap, self.settings.probe_m)
            if (width < extent + 2.0 * fit).any():
                return True
        return False

    def _lookahead(self, ctl: Any, v_d: np.ndarray, offsets: np.ndarray) -> float:
        radius = float(np.linalg.norm(offsets, axis=1).max())
        speed = float(np.linalg.norm(v_d))
        brake = speed * speed / (2.0 * ctl.settings.hold_decel_mps2)
        return radius + self.d_o_m + brake + self.settings.lookahead_m

    def _assigned(self, current: np.ndarray, template: np.ndarray) -> np.ndarray | None:
        """The template's slots in vehicle order, or None if a pair would come closer than the
        reshape check allows on the way, or closer than twice that in the new shape."""
        new = template[assign_slots(current, template)]
        if min_separation_along(new, new) < 2.0 * self.need_m - 1e-9:
            return None
        if min_separation_along(current, new) < self.need_m:
            return None
        return new

    # -- the tick -------------------------------------------------------------------------

    def _direction(self, ctl: Any, x_d: np.ndarray) -> np.ndarray | None:
        esc = ctl.escape
        goal = getattr(esc, "waypoint", None) if esc is not None else None
        goal = ctl.law.target_m if goal is None else goal
        r = np.asarray(goal, dtype=float) - x_d
        dist = float(np.linalg.norm(r))
        return None if dist < 1e-6 else r / dist

    def _event(self, t: float, kind: str, detail: str) -> None:
        self.events.append(PassageEvent(t, kind, detail))

    def step(self, ctl: Any, t_s: float, x_d: np.ndarray, v_d: np.ndarray) -> None:
        """Look ahead and, when needed, hold the reference and reshape (see the docstring)."""
        if self.mode in ("to-passage", "restoring"):
            self._finish(ctl, t_s)
            return
        # The operator's hold or reshape comes first: nothing is started over it.
        if t_s < self._next or ctl.reshaping or ctl.held:
            return
        self._next = t_s + self.settings.check_every_s
        d = self._direction(ctl, x_d)
        if self.mode == "nominal":
            if d is not None:
                self._maybe_reshape(ctl, t_s, x_d, v_d, d)
        elif self.mode == "passing":
            self._maybe_restore(ctl, t_s, x_d, v_d, d)

    def _maybe_reshape(self, ctl: Any, t: float, x_d: np.ndarray, v_d: np.ndarray,
                       d: np.ndarray) -> None:
        current = ctl.offsets_m
        pts = self._samples(x_d, d, self._lookahead(ctl, v_d, current))
        if not self._narrow(pts, d, current):
            self._no_fit_logged = False
            return
        s = self.settings
        # The reference stops about a braking distance on: the new shape must fit from there.
        now_score = self._score(pts, current)
        if now_score >= s.fit_clearance_m:
            return
        # The score does not depend on who flies which slot: score every template first and
        # assign (O(n³)) only those tried, best first.
        temps = candidates(current, d, spacing_m=self.spacing_m, scales=s.scales)
        scores = [self._score(pts, template) for _, template in temps]
        # A shape is kept closer to the nominal only if it is nearly as clear as the clearest:
        # a follower's repulsion grows steeply inside d_o (≈ 30 m/s² at 1.66 m, ≈ 6 m/s² at
        # 1.9 m), and a chevron scaled to fit at 1.66 m collided with ArduPilot's 2.25 m/s² cap
        # where the column, at 1.9 m, did not.
        good = max(s.fit_clearance_m, max(scores) - s.prefer_within_m)
        scored = []
        for k, ((name, template), score) in enumerate(zip(temps, scores, strict=True)):
            # Fitting ones in order of preference, then the rest by score.
            key = (0, k) if score >= good else (1, -score)
            scored.append((key, score, name, template))
        best: tuple[float, str, np.ndarray] | None = None
        for _, score, name, template in sorted(scored, key=lambda c: c[0]):
            new = self._assigned(current, template)
            if new is not None:
                best = (score, name, new)
                break
        if best is None or (best[0] < s.fit_clearance_m
                            and best[0] < max(now_score + s.hysteresis_m, s.probe_m)):
            if not self._no_fit_logged:
                self._event(t, "no-fit", f"narrow ahead of {np.round(x_d, 2).tolist()}; no "
                            f"template fits better than the current shape "
                            f"({now_score:.2f} m clearance)")
                self._no_fit_logged = True
            return
        score, name, new = best
        self._nominal = current
        self._start(ctl, t, new, "to-passage")
        self._event(t, "reshape", f"narrow ahead of {np.round(x_d, 2).tolist()}: {name} "
                    f"(clearance {score:.2f} m, was {now_score:.2f} m)")

    def _maybe_restore(self, ctl: Any, t: float, x_d: np.ndarray, v_d: np.ndarray,
                       d: np.ndarray | None) -> None:
        assert self._nominal is not None
        nominal, current, s = self._nominal, ctl.offsets_m, self.settings
        # Judged where the reference will stop (a braking distance on): the shape comes back
        # as soon as it fits, beside the passage.
        speed = float(np.linalg.norm(v_d))
        stop = x_d.copy()
        if speed > 1e-6:
            stop = x_d + (v_d / speed) * speed ** 2 / (2.0 * ctl.settings.hold_decel_mps2)
        if d is not None:
            pts = self._samples(stop, d, self._lookahead(ctl, np.zeros(3), nominal))
            if self._score(pts, nominal) < s.fit_clearance_m:
                return
        # Every shape on the way back keeps its slots clear of the surfaces.
        need = max(s.margin_m, 0.5 * s.fit_clearance_m)
        for k in np.linspace(0.0, 1.0, 6):
            if self._score(stop[None], current + (nominal - current) * k) < need:
                return
        self._start(ctl, t, nominal, "restoring")
        self._event(t, "restore", f"clear at {np.round(x_d, 2).tolist()}: back to shape")

    def _start(self, ctl: Any, t: float, new: np.ndarray, mode: str) -> None:
        move = float(np.linalg.norm(new - ctl.offsets_m, axis=1).max())
        ctl.hold()
        ctl.reshape(new, blend_duration_s(move))
        self.mode = mode
        self._done_at = None

    def _finish(self, ctl: Any, t: float) -> None:
        """After the blend and ``settle_s``, let the reference fly on."""
        if ctl.reshaping:
            return
        if self._done_at is None:
            self._done_at = t
        if t - self._done_at < self.settings.settle_s:
            return
        # Before resume: resuming asks the escape for its goal, and the time held would
        # count as a stall.
        if ctl.escape is not None:
            ctl.escape.reset_progress()
        ctl.resume()
        self.mode = "passing" if self.mode == "to-passage" else "nominal"
        self._next = t + self.settings.check_every_s


def make_passage(law: Any, settings: PassageSettings | None) -> Passage | None:
    """The passage logic for ``law`` (a ``FormationLaw``), or None when ``settings`` is None,
    the law's ``passage`` switch is off or there are no obstacles."""
    if settings is None or not getattr(law.switches, "passage", False) or not len(law.obstacles):
        return None
    return Passage(obstacles=law.obstacles, settings=settings, d_o_m=float(law.gains.d_o))

"""Escape of local minima for the leader reference: stall detection and a navigation function.

The paper's loop-closure force (leader.py) pushes the reference off a saddle of the potential,
but not out of a real local minimum: a cup open towards the start, a wall whose gap is far
from the straight line, a U-shaped corridor. There F_t + F_o has a true minimum and a random
push of α6 = 1 m/s² cannot climb out of it. The improved variant therefore adds (switch
``escape``):

1. **Stall detection.** Every fine step the reference's distance to its goal is compared with
   the best so far; no improvement of ``stall_progress_m`` within ``stall_window_s`` (and not
   within r_goal of the target) is a stall.
2. **A navigation function** over the known obstacles: a cost-to-go field on a grid
   (``NavigationField``), computed once per target by fast sweeping (a Dijkstra-like distance
   with per-cell weights; it has no local minimum other than the target in its connected
   region, which is what makes a descent on it provably reach the target). Cells the reference
   cannot cross are blocked: inside an obstacle, or where the obstacle repulsion on the
   reference exceeds half the target attraction it can muster, α1·d_tmin (there it cannot win,
   whatever the path says). Cells where some slot x_d + δ_i would feel an obstacle (closer
   than the formation's radius + d_o to a surface) cost ``soft_weight`` times more, so the
   path keeps the whole formation clear when there is room and squeezes it only when there is
   not.
3. **Sub-goals.** On a stall the path down the field from the reference (smoothed by line of
   sight, never through a costlier tier than the raw path) is handed to the leader reference
   as a sequence of sub-goals; the reference's own law (F_t towards the sub-goal, F_o, F_k; no
   loop closure) flies it. The last sub-goal is the target, after which the law is the
   improved law again.
4. **Unreachable targets** (inside an obstacle, or in no region connected to the reference)
   are reported with the reason and the reference holds where it is: it never wanders.

Pure numpy: no I/O, no clock (times are the caller's). ``Escape.goal`` is called once per fine
step of the reference; it is cheap except on a stall (one path extraction) and at
construction (one field: tens of milliseconds for the paper's scenario).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .forces import Obstacles, obstacle_repulsion
from .gains import Gains

__all__ = ["Escape", "EscapeEvent", "EscapeSettings", "NavigationField", "make_escape"]


@dataclass(frozen=True, kw_only=True)
class EscapeSettings:
    """Tuning of the escape (docs/control.md "Escape of local minima")."""

    #: A stall: the distance to the goal has not improved by ``stall_progress_m`` for this long.
    stall_window_s: float = 10.0
    stall_progress_m: float = 0.25
    #: Grid cell (m); None: chosen from the scene (at most ``max_cells`` cells, at least
    #: four cells across the thinnest gap a formation of this size can use).
    cell_m: float | None = None
    max_cells: int = 200_000
    #: Cost factor of cells where a slot would be inside some obstacle's influence range.
    soft_weight: float = 20.0
    #: The repulsion on the reference may be at most this share of the attraction it can
    #: muster towards a sub-goal (α1·d_tmin); beyond, cells are blocked.
    force_share: float = 0.5
    #: How many re-plans after stalls on the path before the target is declared unreachable.
    max_replans: int = 3


@dataclass(frozen=True)
class EscapeEvent:
    """A change of the escape's state: ``t_s`` (the caller's time), ``kind`` (``stall``,
    ``path``, ``arrived``, ``unreachable``), ``detail`` one line for the operator."""

    t_s: float
    kind: str
    detail: str


def _segment_cells(a: np.ndarray, b: np.ndarray, step: float) -> np.ndarray:
    n = max(2, math.ceil(float(np.linalg.norm(b - a)) / step) + 1)
    s = np.linspace(0.0, 1.0, n)[:, None]
    return a + (b - a) * s


class NavigationField:
    """Cost-to-go to ``target_m`` over a grid around the scene (see the module docstring).

    ``footprint_m``: the formation's radius (max |δ_i|); ``reach_m``: the attraction's
    look-ahead for the force criterion. ``bounds_m`` ((3,), (3,)) optional box (a geofence)
    the path must stay in.
    """

    def __init__(self, obstacles: Obstacles, target_m: np.ndarray, *, gains: Gains,
                 gradient: bool, footprint_m: float, points_m: np.ndarray,
                 settings: EscapeSettings | None = None,
                 bounds_m: tuple[np.ndarray, np.ndarray] | None = None):
        self.settings = s = settings or EscapeSettings()
        self.obstacles = obstacles
        self.target = np.array(target_m, dtype=np.float64).reshape(3)
        self.gains = gains
        self.gradient = gradient
        self.footprint = float(footprint_m)
        centers, radii = obstacles.centers_m, obstacles.radii_m
        pad = self.footprint + gains.d_o + 1.0
        pts = np.vstack([np.asarray(points_m, dtype=float).reshape(-1, 3), self.target[None]])
        lo = pts.min(axis=0) - pad
        hi = pts.max(axis=0) + pad
        if len(obstacles):
            lo = np.minimum(lo, (centers - radii[:, None]).min(axis=0) - pad)
            hi = np.maximum(hi, (centers + radii[:, None]).max(axis=0) + pad)
        if bounds_m is not None:
            lo = np.maximum(lo, np.asarray(bounds_m[0], dtype=float))
            hi = np.minimum(hi, np.asarray(bounds_m[1], dtype=float))
        extent = np.maximum(hi - lo, 1e-3)
        cell = s.cell_m
        if cell is None:
            cell = max(float(np.prod(extent) / s.max_cells) ** (1.0 / 3.0), 0.05)
        self.cell = float(cell)
        self.lo = lo
        self.shape = tuple(int(k) for k in np.maximum(np.ceil(extent / self.cell), 1) + 1)
        axes = [lo[i] + self.cell * np.arange(self.shape[i]) for i in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        flat = grid.reshape(-1, 3)
        clearance = np.full(flat.shape[0], np.inf)
        for c, r in zip(centers, radii, strict=True):
            clearance = np.minimum(clearance, np.linalg.norm(flat - c, axis=1) - r)
        self.clearance = clearance.reshape(self.shape)
        # What the reference can push through: its attraction towards a sub-goal farther than
        # r_goal is at least α1·d_tmin (the near-target branch is constant in magnitude, the
        # far branch grows with the distance).
        self.push = gains.alpha1 * gains.d_tmin
        force = np.zeros(flat.shape[0])
        near = clearance < gains.d_o
        if near.any():
            f = obstacle_repulsion(flat[near], obstacles, alpha4=gains.alpha4, d_o=gains.d_o,
                                   gradient=gradient)
            force[near] = np.linalg.norm(f, axis=1)
        self.force = force.reshape(self.shape)
        self.snap_limit = 10.0 * s.force_share * self.push
        blocked = (self.clearance <= 0) | (self.force > s.force_share * self.push)
        # The target itself may sit in a repulsion it can still be reached through (the law
        # settles where it can); only "inside an obstacle" blocks it.
        tgt_zone = np.linalg.norm(grid - self.target, axis=-1) <= gains.d_o
        blocked &= ~(tgt_zone & (self.clearance > 0))
        weight = np.where(self.clearance < self.footprint + gains.d_o, s.soft_weight, 1.0)
        self.weight = np.where(blocked, np.inf, weight)
        self.cost = self._sweep()

    # -- grid helpers -----------------------------------------------------------------------

    def index(self, p: np.ndarray) -> tuple[int, int, int]:
        """The grid cell nearest ``p`` (clamped into the grid)."""
        k = np.rint((np.asarray(p, dtype=float) - self.lo) / self.cell).astype(int)
        k = np.clip(k, 0, np.array(self.shape) - 1)
        return int(k[0]), int(k[1]), int(k[2])

    def point(self, idx: tuple[int, int, int]) -> np.ndarray:
        return self.lo + self.cell * np.array(idx, dtype=float)

    def _sweep(self) -> np.ndarray:
        cost = np.full(self.shape, np.inf)
        t_idx = self.index(self.target)
        if self.clearance[t_idx] <= 0:
            return cost
        cost[t_idx] = 0.0
        w = self.weight * self.cell
        for _ in range(64):
            before = cost.copy()
            for axis in range(3):
                c = np.moveaxis(cost, axis, 0)
                ww = np.moveaxis(w, axis, 0)
                n = c.shape[0]
                for i in range(1, n):       # forward sweep along the axis
                    step = 0.5 * (ww[i] + ww[i - 1])
                    np.minimum(c[i], c[i - 1] + step, out=c[i])
                for i in range(n - 2, -1, -1):
                    step = 0.5 * (ww[i] + ww[i + 1])
                    np.minimum(c[i], c[i + 1] + step, out=c[i])
            if np.array_equal(before, cost):
                break
        return cost

    # -- queries ----------------------------------------------------------------------------

    def target_inside(self) -> int | None:
        """Index of the obstacle the target is inside, or None."""
        if not len(self.obstacles):
            return None
        d = np.linalg.norm(self.obstacles.centers_m - self.target, axis=1) - self.obstacles.radii_m
        k = int(np.argmin(d))
        return k if d[k] <= 0 else None

    def _snap(self, p: np.ndarray) -> tuple[int, int, int] | None:
        """The nearest cell with a finite cost reachable from ``p`` without crossing an
        obstacle or a repulsion far beyond what the reference can push through (BFS)."""
        start = self.index(p)
        if np.isfinite(self.cost[start]):
            return start
        limit = math.ceil((self.footprint + self.gains.d_o + 2 * self.cell) / self.cell)
        seen = {start}
        queue = deque([start])
        best: tuple[float, tuple[int, int, int]] | None = None
        while queue:
            cur = queue.popleft()
            for d in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
                nxt = (cur[0] + d[0], cur[1] + d[1], cur[2] + d[2])
                if nxt in seen or not all(0 <= nxt[i] < self.shape[i] for i in range(3)):
                    continue
                if max(abs(nxt[i] - start[i]) for i in range(3)) > limit:
                    continue
                seen.add(nxt)
                if self.clearance[nxt] <= 0 or self.force[nxt] > self.snap_limit:
                    continue
                if np.isfinite(self.cost[nxt]):
                    dist = float(np.linalg.norm(self.point(nxt) - p))
                    if best is None or dist < best[0]:
                        best = (dist, nxt)
                    continue
                queue.append(nxt)
        return None if best is None else best[1]

    def reachable_from(self, p: np.ndarray) -> bool:
        """True if a path to the target exists from ``p``."""
        return self._snap(np.asarray(p, dtype=float)) is not None

    def path(self, p: np.ndarray) -> list[np.ndarray] | None:
        """Waypoints from ``p`` to the target (the target last), or None if unreachable."""
        p = np.asarray(p, dtype=float)
        cur = self._snap(p)
        if cur is None:
            return None
        cells = [cur]
        offs = [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                if (i, j, k) != (0, 0, 0)]
        for _ in range(int(np.prod(self.shape))):
            if self.cost[cur] == 0.0:
                break
            best, best_c = None, self.cost[cur]
            for o in offs:
                nxt = (cur[0] + o[0], cur[1] + o[1], cur[2] + o[2])
                if not all(0 <= nxt[i] < self.shape[i] for i in range(3)):
                    continue
                if self.cost[nxt] < best_c:
                    best, best_c = nxt, self.cost[nxt]
            if best is None:
                break
            cur = best
            cells.append(cur)
        raw = [p] + [self.point(c) for c in cells] + [self.target]
        tiers = [float(self.weight[self.index(q)]) for q in raw]
        return self._smooth(raw, tiers)

    def _segment_ok(self, a: np.ndarray, b: np.ndarray, tier: float) -> bool:
        for q in _segment_cells(a, b, 0.5 * self.cell):
            w = self.weight[self.index(q)]
            if not w <= tier:
                return False
        return True

    def _smooth(self, raw: list[np.ndarray], tiers: list[float]) -> list[np.ndarray]:
        out: list[np.ndarray] = []
        i = 0
        while i < len(raw) - 1:
            j = len(raw) - 1
            while j > i + 1:
                tier = max(tiers[i:j + 1])
                if np.isfinite(tier) and self._segment_ok(raw[i], raw[j], tier):
                    break
                j -= 1
            out.append(raw[j])
            i = j
        return out


@dataclass
class Escape:
    """The stateful escape of one flight: ``goal(t_s, x_d)`` once per fine step.

    Returns None while the reference flies the improved law towards its target, or the
    sub-goal (3,) it must fly to instead (a path waypoint, or its hold point when the target is
    unreachable). ``events`` records every change for the operator and the report.
    """

    field: NavigationField
    mode: str = "free"
    events: list[EscapeEvent] = field(default_factory=list)
    reason: str = ""

    def __post_init__(self) -> None:
        self.settings = self.field.settings
        self._best = math.inf
        self._best_t: float | None = None
        self._path: list[np.ndarray] = []
        self._hold: np.ndarray | None = None
        self._replans = 0
        self._r_goal = self.field.gains.r_goal
        self._switch_r = max(2.0 * self.field.cell, self._r_goal)

    @property
    def target(self) -> np.ndarray:
        return self.field.target

    def _event(self, t: float, kind: str, detail: str) -> None:
        self.events.append(EscapeEvent(t, kind, detail))

    def declare_unreachable(self, t_s: float, x_d: np.ndarray, reason: str) -> None:
        """Hold the reference at ``x_d`` and report ``reason``."""
        self.mode = "unreachable"
        self.reason = reason
        self._hold = np.array(x_d, dtype=float)
        self._event(t_s, "unreachable", reason)

    def check_start(self, t_s: float, x_d: np.ndarray) -> None:
        """Refuse a target that cannot be reached from the start (inside an obstacle,
        enclosed): the reference holds at the start."""
        k = self.field.target_inside()
        if k is not None:
            c = self.field.obstacles.centers_m[k]
            self.declare_unreachable(
                t_s, x_d, f"target {np.round(self.target, 3).tolist()} is inside obstacle {k} "
                f"(centre {np.round(c, 3).tolist()}, radius "
                f"{float(self.field.obstacles.radii_m[k]):g} m): holding")
        elif not self.field.reachable_from(x_d):
            self.declare_unreachable(
                t_s, x_d, f"no path from {np.round(x_d, 3).tolist()} to the target "
                f"{np.round(self.target, 3).tolist()} around the obstacles (enclosed): holding")

    def _progress(self, t: float, d: float) -> bool:
        """Track progress; True when stalled."""
        if self._best_t is None or d < self._best - self.settings.stall_progress_m:
            self._best, self._best_t = d, t
            return False
        return t - self._best_t >= self.settings.stall_window_s

    def _reset_progress(self) -> None:
        self._best, self._best_t = math.inf, None

    def reset_progress(self) -> None:
        """Restart the stall clock: the reference was held on purpose (a passage reshape),
        and the time it stood still is not a stall."""
        self._reset_progress()

    @property
    def waypoint(self) -> np.ndarray | None:
        """The sub-goal the reference flies to now while escaping, else None."""
        return self._path[0] if self.mode == "escaping" and self._path else None

    def _plan(self, t: float, x_d: np.ndarray) -> None:
        path = self.field.path(x_d)
        if path is None:
            self.declare_unreachable(
                t, x_d, f"stalled at {np.round(x_d, 3).tolist()} and no path to the target "
                f"{np.round(self.target, 3).tolist()}: holding")
            return
        self._path = path
        self.mode = "escaping"
        self._reset_progress()
        self._event(t, "path", f"stalled at {np.round(x_d, 2).tolist()}: flying a "
                    f"{len(path)}-waypoint path round the obstacles")

    def goal(self, t_s: float, x_d: np.ndarray) -> np.ndarray | None:
        """The sub-goal for the reference now, or None for the target under the plain law."""
        if self.mode == "unreachable":
            return self._hold
        d_target = float(np.linalg.norm(x_d - self.target))
        if self.mode == "free":
            if d_target <= self._r_goal:
                self._reset_progress()
                return None
            if self._progress(t_s, d_target):
                self._event(t_s, "stall", f"no progress of {self.settings.stall_progress_m:g} m "
                            f"in {self.settings.stall_window_s:g} s at "
                            f"{np.round(x_d, 2).tolist()}, {d_target:.2f} m from the target")
                self._plan(t_s, x_d)
                if self.mode == "unreachable":
                    return self._hold
            if self.mode == "free":
                return None
        # Escaping: fly the waypoints; the last one is the target.
        while len(self._path) > 1 and float(np.linalg.norm(x_d - self._path[0])) <= self._switch_r:
            self._path.pop(0)
            self._reset_progress()
        wp = self._path[0]
        if len(self._path) == 1 and d_target <= self._switch_r:
            self.mode = "free"
            self._path = []
            self._reset_progress()
            self._event(t_s, "arrived", "escape path flown: the improved law takes over "
                        f"{d_target:.2f} m from the target")
            return None
        if self._progress(t_s, float(np.linalg.norm(x_d - wp))):
            self._replans += 1
            if self._replans > self.settings.max_replans:
                self.declare_unreachable(
                    t_s, x_d, f"stalled {self._replans} times on the escape path at "
                    f"{np.round(x_d, 2).tolist()}: holding")
                return self._hold
            self._plan(t_s, x_d)
            if self.mode == "unreachable":
                return self._hold
            wp = self._path[0]
        return wp


def make_escape(*, obstacles: Obstacles, target_m: np.ndarray, gains: Gains, gradient: bool,
                offsets_m: np.ndarray, start_m: np.ndarray, t_s: float = 0.0,
                settings: EscapeSettings | None = None,
                bounds_m: tuple[np.ndarray, np.ndarray] | None = None) -> Escape | None:
    """The escape for one target (None when there are no obstacles: nothing can trap)."""
    if len(obstacles) == 0:
        return None
    offsets = np.asarray(offsets_m, dtype=float).reshape(-1, 3)
    # Slots are x_d + δ_i: the formation's radius about the reference is max |δ_i|.
    footprint = float(np.linalg.norm(offsets, axis=1).max()) if len(offsets) else 0.0
    start = np.asarray(start_m, dtype=float).reshape(3)
    nav = NavigationField(obstacles, target_m, gains=gains, gradient=gradient,
                          footprint_m=footprint, points_m=start[None], settings=settings,
                          bounds_m=bounds_m)
    esc = Escape(nav)
    esc.check_start(t_s, start)
    return esc

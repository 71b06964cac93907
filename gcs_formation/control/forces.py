"""The artificial-potential-field forces (ERRATA.md §4), vectorised over vehicles.

All forces are accelerations in m/s^2, ENU, evaluated at positions in metres. Every function
takes arrays whose last axis is 3 and broadcasts over the leading axes, so the same code serves
the leader reference (shape (3,)) and the followers (shape (n, 3)). Where a force has a
potential, the matching ``*_potential`` function returns U (m^2/s^2) so tests can check
F = −∇U by finite differences.

Degenerate geometry is made finite on purpose (documented in docs/control.md):
- a vehicle exactly at the target / its slot gets zero attraction;
- inside an obstacle, or closer than ``OBSTACLE_MIN_DISTANCE_M`` to its surface, the repulsion
  has the magnitude it has at that distance and points from the obstacle's centre outwards
  (straight up if the vehicle is exactly at the centre);
- two vehicles closer than ``VEHICLE_MIN_DISTANCE_M`` get the repulsion of that distance, and
  two exactly coincident vehicles get none (there is no direction to push them apart).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .gains import ControlInputError, check_rows

__all__ = [
    "OBSTACLE_MIN_DISTANCE_M",
    "VEHICLE_MIN_DISTANCE_M",
    "Obstacles",
    "damping",
    "formation_attraction",
    "formation_potential",
    "obstacle_potential",
    "obstacle_repulsion",
    "target_attraction",
    "target_potential",
    "vehicle_repulsion",
    "vehicle_repulsion_magnitude",
    "vehicle_repulsion_potential",
]

#: Up to this many (vehicle, obstacle) pairs the obstacle force is computed densely.
_OBSTACLE_DENSE_MAX = 2048
#: Below this surface distance (m), and inside an obstacle, the repulsion stops growing.
OBSTACLE_MIN_DISTANCE_M = 0.01
#: Below this centre distance (m) the inter-vehicle repulsion stops growing.
VEHICLE_MIN_DISTANCE_M = 1e-3
#: A pair or obstacle closer than this (m, centre to centre) has no defined direction.
_COINCIDENT_M = 1e-12
_UP = np.array([0.0, 0.0, 1.0])
_UP.flags.writeable = False


@dataclass(frozen=True, kw_only=True, eq=False)
class Obstacles:
    """Static spherical obstacles: ``centers_m`` (m, 3) ENU, ``radii_m`` (m,) >= 0.

    Distances are measured to the surface (|x − c| − r); the paper's point obstacles have
    radius 0.
    """

    centers_m: np.ndarray
    radii_m: np.ndarray
    centers_list: tuple[tuple[float, float, float], ...] = field(init=False, repr=False)
    radii_list: tuple[float, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        centers = check_rows("obstacles.centers_m", self.centers_m)
        radii = check_rows("obstacles.radii_m", self.radii_m, n=centers.shape[0], width=None)
        if (radii < 0).any():
            raise ControlInputError(
                f"obstacles.radii_m: expected >= 0, got {radii[radii < 0][0]} "
                f"in row {int(np.argmax(radii < 0))}")
        centers = centers.copy()
        radii = radii.copy()
        centers.flags.writeable = False
        radii.flags.writeable = False
        object.__setattr__(self, "centers_m", centers)
        object.__setattr__(self, "radii_m", radii)
        # Plain-float copies for the per-step single-point path (the leader reference).
        object.__setattr__(self, "centers_list", tuple(map(tuple, centers.tolist())))
        object.__setattr__(self, "radii_list", tuple(radii.tolist()))

    @classmethod
    def none(cls) -> Obstacles:
        """No obstacles."""
        return cls(centers_m=np.zeros((0, 3)), radii_m=np.zeros(0))

    def __len__(self) -> int:
        return int(self.centers_m.shape[0])


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("...i,...i->...", v, v))


# --- target attraction (leader reference) -------------------------------------------------

def target_attraction(x: np.ndarray, target: np.ndarray, *, alpha1: float, d_tmin: float,
                      r_goal: float | None = None) -> np.ndarray:
    """F_t on the leader reference at ``x`` (…, 3) toward ``target`` (3,), m/s^2.

    Far branch (d >= d_tmin): alpha1·d·n = alpha1 (target − x). Near branch: alpha1·d_tmin·n
    (the paper's constant-magnitude branch, with the gain the print omits); with ``r_goal``
    (improved) it is multiplied by min(1, d/r_goal) so the force vanishes at the target.
    """
    diff = np.asarray(target, dtype=np.float64) - np.asarray(x, dtype=np.float64)
    if diff.ndim == 1:
        # The leader reference: one point, evaluated every step; scalar maths is 10× cheaper.
        d = math.sqrt(float(diff @ diff))
        if d >= d_tmin:
            return alpha1 * diff
        if d == 0.0:
            return np.zeros(3)
        k = alpha1 * d_tmin / d
        return diff * (k * min(1.0, d / r_goal) if r_goal is not None else k)
    d = _norm(diff)
    safe_d = np.where(d > 0, d, 1.0)
    near = alpha1 * d_tmin / safe_d
    if r_goal is not None:
        near = near * np.minimum(1.0, d / r_goal)
    scale = np.where(d >= d_tmin, alpha1, np.where(d > 0, near, 0.0))
    return diff * scale[..., None]


def target_potential(x: np.ndarray, target: np.ndarray, *, alpha1: float, d_tmin: float,
                     r_goal: float | None = None) -> np.ndarray:
    """U_t whose −∇ is ``target_attraction`` (constants chosen so U is continuous)."""
    d = _norm(np.asarray(target, dtype=np.float64) - np.asarray(x, dtype=np.float64))

    def near_u(dist: np.ndarray | float) -> np.ndarray:
        dist = np.asarray(dist, dtype=np.float64)
        if r_goal is None:
            return alpha1 * d_tmin * dist
        inner = alpha1 * d_tmin * dist * dist / (2.0 * r_goal)
        return np.where(dist < r_goal, inner, alpha1 * d_tmin * (dist - r_goal / 2.0))

    near = near_u(d)
    at_switch = near_u(d_tmin)
    far = 0.5 * alpha1 * d * d - 0.5 * alpha1 * d_tmin * d_tmin + at_switch
    return np.where(d >= d_tmin, far, near)


# --- formation-point attraction (followers) -----------------------------------------------

def formation_attraction(x: np.ndarray, slots: np.ndarray, *, alpha2: float,
                         d_bmin: float) -> np.ndarray:
    """F_b = alpha2·d·n toward each vehicle's slot x_b = x_d + δ_i if d >= d_bmin, else 0.

    ``x``, ``slots``: (n, 3) m. Returns (n, 3) m/s^2.
    """
    diff = np.asarray(slots, dtype=np.float64) - np.asarray(x, dtype=np.float64)
    d = _norm(diff)
    return diff * np.where(d >= d_bmin, alpha2, 0.0)[..., None]


def formation_potential(x: np.ndarray, slots: np.ndarray, *, alpha2: float,
                        d_bmin: float) -> np.ndarray:
    """U_b = ½·alpha2·d² outside the dead zone d < d_bmin, 0 inside (as printed)."""
    d = _norm(np.asarray(slots, dtype=np.float64) - np.asarray(x, dtype=np.float64))
    return np.where(d >= d_bmin, 0.5 * alpha2 * d * d, 0.0)


# --- obstacle repulsion -------------------------------------------------------------------

def _obstacle_geometry(x: np.ndarray, obstacles: Obstacles) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors away from each obstacle (…, m, 3) and surface distances (…, m)."""
    diff = np.asarray(x, dtype=np.float64)[..., None, :] - obstacles.centers_m
    dc = _norm(diff)
    coincident = dc <= _COINCIDENT_M
    n = np.where(coincident[..., None], _UP, diff / np.where(coincident, 1.0, dc)[..., None])
    return n, dc - obstacles.radii_m


def _obstacle_magnitude(d: np.ndarray, alpha4: float, d_o: float, gradient: bool) -> np.ndarray:
    """|F_o| at surface distances d (< d_o), floored at OBSTACLE_MIN_DISTANCE_M."""
    dd = np.maximum(d, OBSTACLE_MIN_DISTANCE_M)
    if gradient:
        return alpha4 * (1.0 / dd - 1.0 / d_o) / (dd * dd)
    return alpha4 * (d_o - dd) / (dd * dd)


def obstacle_repulsion(x: np.ndarray, obstacles: Obstacles, *, alpha4: float, d_o: float,
                       gradient: bool = True) -> np.ndarray:
    """F_o on each position ``x`` (…, 3) summed over obstacles, m/s^2, pointing away.

    With ``gradient`` (improved, Khatib): alpha4 (1/d − 1/d_o) n / d² for d < d_o. Without
    (paper): the printed alpha4 (d − d_o) n_io / d², read with n_io from the vehicle to the
    obstacle as its subscript says, i.e. alpha4 (d_o − d) n / d² away from the obstacle (the
    printed text's "from the obstacle to the vehicle" would make it attract). d is the distance
    to the surface, floored at OBSTACLE_MIN_DISTANCE_M (inside the obstacle too).
    """
    x = np.asarray(x, dtype=np.float64)
    out = np.zeros(x.shape, dtype=np.float64)
    if len(obstacles) == 0:
        return out
    if x.ndim == 1:
        return _obstacle_repulsion_point(x, obstacles, alpha4, d_o, gradient)
    flat = x.reshape(-1, 3)
    diff = flat[:, None, :] - obstacles.centers_m
    dc = np.sqrt(np.einsum("nmi,nmi->nm", diff, diff))
    d = dc - obstacles.radii_m
    inside = d < d_o
    if not inside.any():
        return out
    if d.size <= _OBSTACLE_DENSE_MAX:
        # Few (vehicle, obstacle) pairs: masked arithmetic on all of them is cheapest.
        mag = np.where(inside, _obstacle_magnitude(d, alpha4, d_o, gradient), 0.0)
        coincident = dc <= _COINCIDENT_M
        acc = np.einsum("nm,nmi->ni", mag / np.where(coincident, 1.0, dc), diff)
        if coincident.any():
            acc[:, 2] += np.where(coincident, mag, 0.0).sum(axis=1)
        return acc.reshape(x.shape)
    # Many: work only on the pairs inside the influence range (usually few).
    iv, io = np.nonzero(inside)
    mag = _obstacle_magnitude(d[iv, io], alpha4, d_o, gradient)
    dcs = dc[iv, io]
    coincident = dcs <= _COINCIDENT_M
    unit = np.where(coincident[:, None], _UP,
                    diff[iv, io] / np.where(coincident, 1.0, dcs)[:, None])
    contrib = unit * mag[:, None]
    rows = flat.shape[0]
    acc = np.stack([np.bincount(iv, weights=contrib[:, k], minlength=rows) for k in range(3)],
                   axis=1)
    return acc.reshape(x.shape)


def _obstacle_repulsion_point(x: np.ndarray, obstacles: Obstacles, alpha4: float, d_o: float,
                              gradient: bool) -> np.ndarray:
    """obstacle_repulsion for one point (the leader reference): same formula, fewer calls.

    A loop over obstacles (never over vehicles) in plain floats: for the handful of obstacles
    of a mission it is several times cheaper than numpy's per-call overhead.
    """
    if len(obstacles) <= 16:
        fx = fy = fz = 0.0
        px, py, pz = float(x[0]), float(x[1]), float(x[2])
        for (cx, cy, cz), r in zip(obstacles.centers_list, obstacles.radii_list, strict=True):
            dx, dy, dz = px - cx, py - cy, pz - cz
            dc = math.sqrt(dx * dx + dy * dy + dz * dz)
            d = dc - r
            if d >= d_o:
                continue
            dd = max(d, OBSTACLE_MIN_DISTANCE_M)    # same formula as _obstacle_magnitude
            mag = (alpha4 * (1.0 / dd - 1.0 / d_o) if gradient else alpha4 * (d_o - dd)) / (dd * dd)
            if dc <= _COINCIDENT_M:
                fz += mag
            else:
                k = mag / dc
                fx += k * dx
                fy += k * dy
                fz += k * dz
        return np.array([fx, fy, fz])
    diff = x - obstacles.centers_m
    dc = np.sqrt((diff * diff).sum(axis=1))
    near = np.flatnonzero(dc - obstacles.radii_m < d_o)
    if near.size == 0:
        return np.zeros(3)
    dc = dc[near]
    mag = _obstacle_magnitude(dc - obstacles.radii_m[near], alpha4, d_o, gradient)
    coincident = dc <= _COINCIDENT_M
    if coincident.any():
        unit = np.where(coincident[:, None], _UP,
                        diff[near] / np.where(coincident, 1.0, dc)[:, None])
    else:
        unit = diff[near] / dc[:, None]
    return mag @ unit


def obstacle_potential(x: np.ndarray, obstacles: Obstacles, *, alpha4: float,
                       d_o: float) -> np.ndarray:
    """Khatib's U_o = ½·alpha4 (1/d − 1/d_o)² for d <= d_o, summed over obstacles.

    Valid (−∇U_o = obstacle_repulsion(gradient=True)) outside the OBSTACLE_MIN_DISTANCE_M floor.
    """
    if len(obstacles) == 0:
        return np.zeros(np.shape(x)[:-1], dtype=np.float64)
    _, d = _obstacle_geometry(x, obstacles)
    dd = np.maximum(d, OBSTACLE_MIN_DISTANCE_M)
    u = np.where(d <= d_o, 0.5 * alpha4 * (1.0 / dd - 1.0 / d_o) ** 2, 0.0)
    return u.sum(axis=-1)


# --- inter-vehicle repulsion --------------------------------------------------------------

def vehicle_repulsion_magnitude(d: np.ndarray, *, alpha3: float, d_safe: float,
                                corrected: bool = True) -> np.ndarray:
    """Signed magnitude of the pair force along n_ij (from j to i) at centre distance ``d``.

    Corrected: alpha3 (e^ds − e^d)/(e^d − 1) >= 0 for d < d_safe (zero at d_safe, ~alpha3·
    (e^ds − 1)/d near contact). Printed: alpha3 e^d/(e^d − e^ds), negative (attractive) inside
    d_safe and singular at d_safe; kept only to reproduce the paper, with the denominator held
    at least 1e-9 away from zero so it stays finite. Zero for d >= d_safe.
    """
    d = np.asarray(d, dtype=np.float64)
    # Clipped at d_safe too: beyond it the value is discarded, and exp must not overflow.
    dd = np.clip(d, VEHICLE_MIN_DISTANCE_M, max(d_safe, VEHICLE_MIN_DISTANCE_M))
    if corrected:
        mag = alpha3 * (np.exp(d_safe) - np.exp(dd)) / np.expm1(dd)
    else:
        den = np.exp(dd) - np.exp(d_safe)
        den = np.where(np.abs(den) < 1e-9, -1e-9, den)
        mag = alpha3 * np.exp(dd) / den
    return np.where(d < d_safe, mag, 0.0)


def _pair_potential(d: np.ndarray, alpha3: float, d_safe: float) -> np.ndarray:
    # Antiderivative of the corrected force: G(s) = (e^ds − 1) ln(1 − e^−s) − s, U = G(ds) − G(d).
    def g(s: np.ndarray | float) -> np.ndarray:
        return np.expm1(d_safe) * np.log(-np.expm1(-np.asarray(s, dtype=np.float64))) - s

    dd = np.maximum(d, VEHICLE_MIN_DISTANCE_M)
    return np.where(d < d_safe, alpha3 * (g(d_safe) - g(dd)), 0.0)


def vehicle_repulsion_potential(x: np.ndarray, *, alpha3: float, d_safe: float) -> float:
    """Total pair potential Σ_{i<j} U(d_ij) of the corrected repulsion for positions (n, 3)."""
    x = np.asarray(x, dtype=np.float64)
    diff = x[:, None, :] - x[None, :, :]
    d = _norm(diff)
    iu = np.triu_indices(x.shape[0], k=1)
    return float(_pair_potential(d[iu], alpha3, d_safe).sum())


def _pairs_dense(x: np.ndarray, d_safe: float) -> tuple[np.ndarray, np.ndarray]:
    """Every unordered pair (i < j) closer than d_safe: O(n²), for small fleets."""
    diff = x[:, None, :] - x[None, :, :]
    d2 = np.einsum("ijk,ijk->ij", diff, diff)
    i, j = np.nonzero(d2 < d_safe * d_safe)
    upper = i < j
    return i[upper], j[upper]


#: The direct cell table is used up to this many cells (or this many per vehicle); beyond,
#: cells are grown (see _pairs_grid).
_DENSE_CELLS_MIN = 1 << 12
_DENSE_CELLS_PER_VEHICLE = 16
#: More vehicles than this in one cell: the table would be mostly padding; use the runs.
_TABLE_MAX_PER_CELL = 8
_OFFSETS = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)],
                    dtype=np.int64)
#: The own cell first, then the 13 neighbours lexicographically after it: each unordered pair
#: of different cells is met exactly once.
_HALF_OFFSETS = np.vstack([np.zeros((1, 3), np.int64),
                           _OFFSETS[[tuple(o) > (0, 0, 0) for o in _OFFSETS]]])


def _pairs_grid(x: np.ndarray, d_safe: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Unordered pairs (each once) closer than d_safe, found through a grid of cells >= d_safe.

    A vehicle can only be within d_safe of vehicles in its own or the 26 neighbouring cells, so
    the cost is O(n·k) for k vehicles per neighbourhood instead of O(n²). Returns None if the
    cell keys would overflow int64 (a fleet spread over > ~2e6 cells per axis); the caller then
    goes dense.
    """
    n = x.shape[0]
    # Cells may be larger than d_safe (still correct: a pair within d_safe is at most one cell
    # apart); grow them until the bounding box fits the direct table. The bounding box's
    # arithmetic is on three Python floats (the same IEEE operations, in the same order, as
    # on the (3,) arrays: the same cells, a fraction of the cost at a few hundred vehicles).
    x_lo, x_hi = x.min(axis=0), x.max(axis=0)
    ex, ey, ez = (x_hi - x_lo).tolist()
    budget = max(_DENSE_CELLS_MIN, _DENSE_CELLS_PER_VEHICLE * n)
    cell = d_safe
    for _ in range(64):
        if (ex / cell + 4.0) * (ey / cell + 4.0) * (ez / cell + 4.0) <= budget:
            break
        cell *= 1.5
    inv = 1.0 / cell
    cells = np.floor(x * inv)
    # floor(x·inv) is monotonic in x: the cells' extremes are the extremes' cells.
    lo = np.floor(x_lo * inv) - 1.0
    s0, s1, s2 = (np.floor(x_hi * inv) - lo + 2.0).tolist()
    n_cells = s0 * s1 * s2
    if n_cells >= 2.0**52:          # keys are built in float64: exact below 2^53
        return None
    mult = np.array([s1 * s2, s2, 1.0])
    keys = ((cells - lo) @ mult).astype(np.int64)
    imult = mult.astype(np.int64)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    if n_cells <= budget:
        # Rank of each vehicle inside its cell, from the runs of equal sorted keys: O(n).
        new_run = np.empty(n, dtype=bool)
        new_run[0] = True
        np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=new_run[1:])
        run_start = np.flatnonzero(new_run)
        rank = np.arange(n) - run_start[np.cumsum(new_run) - 1]
        cmax = int(rank.max()) + 1
        if cmax <= _TABLE_MAX_PER_CELL:
            # table[cell, r] = the r-th vehicle of that cell (−1 = none): O(1) lookups, no runs.
            table = np.full((int(n_cells), cmax), -1, dtype=np.int64)
            table[sorted_keys, rank] = order
            cand = table[keys[None, :] + (_HALF_OFFSETS @ imult)[:, None]]   # (14, n, cmax)
            # own cell: each pair once (j > i), never a vehicle with itself
            cand[0] = np.where(cand[0] > np.arange(n)[:, None], cand[0], -1)
            flat = np.flatnonzero(cand >= 0)
            j = cand.ravel()[flat]
            i = (flat // cmax) % n
            return _within(x, i, j, d_safe)
    # Runs of equal keys found by binary search, all 27 cells, then i < j.
    probe = (keys[None, :] + (_OFFSETS @ imult)[:, None]).ravel()       # (27·n,)
    start = np.searchsorted(sorted_keys, probe, side="left")
    count = np.searchsorted(sorted_keys, probe, side="right") - start
    total = int(count.sum())
    owner = np.repeat(np.tile(np.arange(n), _OFFSETS.shape[0]), count)
    # Position of each candidate inside its run: a global arange minus the run's first index.
    run_first = np.repeat(np.cumsum(count) - count, count)
    j = order[np.repeat(start, count) + (np.arange(total) - run_first)]
    upper = owner < j
    return _within(x, owner[upper], j[upper], d_safe)


def _within(x: np.ndarray, i: np.ndarray, j: np.ndarray,
            d_safe: float) -> tuple[np.ndarray, np.ndarray]:
    """The candidate pairs (i, j) that are really closer than d_safe (1-D takes: fastest)."""
    d2 = np.zeros(i.shape[0])
    for k in range(3):
        col = np.ascontiguousarray(x[:, k])
        dk = col[i] - col[j]
        d2 += dk * dk
    keep = d2 < d_safe * d_safe
    return i[keep], j[keep]


#: Up to this many vehicles the O(n²) pair search is cheaper than the grid.
DENSE_PAIRS_MAX = 48


def pairs_within(x: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
    """Every unordered pair (i, j), i < j, of rows of ``x`` (m, (n, 3), finite) closer than
    ``d`` m: all pairs for a few vehicles, a grid of cells for many (O(n·k))."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape[0] < 2 or d <= 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    found = None if x.shape[0] <= DENSE_PAIRS_MAX else _pairs_grid(x, d)
    i, j = found if found is not None else _pairs_dense(x, d)
    return np.minimum(i, j), np.maximum(i, j)


def vehicle_repulsion(x: np.ndarray, *, alpha3: float, d_safe: float, corrected: bool = True,
                      active: np.ndarray | None = None) -> np.ndarray:
    """Σ_j F_rep(x_i, x_j) for each vehicle, (n, 3) m/s^2, pushing i away from j (corrected).

    ``x``: (n, 3) m. Only pairs closer than ``d_safe`` are ever formed (grid search for large
    fleets), so memory stays O(n + pairs). ``active`` (n,) bool drops vehicles from both ends.
    """
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    out = np.zeros((n, 3))
    if n < 2 or d_safe <= 0 or alpha3 == 0:
        return out
    idx = None
    if active is not None:
        idx = np.flatnonzero(active)
        xs = x[idx]
    else:
        xs = x
    m = xs.shape[0]
    if m < 2:
        return out
    found = None if m <= DENSE_PAIRS_MAX else _pairs_grid(xs, d_safe)
    i, j = found if found is not None else _pairs_dense(xs, d_safe)
    if i.size == 0:
        return out
    diff = xs[i] - xs[j]
    d = _norm(diff)
    mag = vehicle_repulsion_magnitude(d, alpha3=alpha3, d_safe=d_safe, corrected=corrected)
    scale = np.where(d > _COINCIDENT_M, mag / np.where(d > _COINCIDENT_M, d, 1.0), 0.0)
    contrib = diff * scale[:, None]
    # The pair force is equal and opposite: +contrib on i, −contrib on j.
    both = np.concatenate([i, j])
    acc = np.stack([np.bincount(both, weights=np.concatenate([contrib[:, k], -contrib[:, k]]),
                                minlength=m) for k in range(3)], axis=1)
    if idx is None:
        return acc
    out[idx] = acc
    return out


# --- damping ------------------------------------------------------------------------------

def damping(v: np.ndarray, *, alpha5: float, v_ref: np.ndarray | None = None) -> np.ndarray:
    """F_k = −alpha5 (v − v_ref), m/s^2; ``v_ref`` None means −alpha5·v (the paper's form)."""
    v = np.asarray(v, dtype=np.float64)
    if v_ref is None:
        return -alpha5 * v
    return -alpha5 * (v - np.asarray(v_ref, dtype=np.float64))

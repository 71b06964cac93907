"""Which vehicle takes which slot: the assignment that minimises the sum of squared distances.

With that assignment, and every vehicle moving on the straight segment from its start to its
slot, all starting and arriving together, the paths of two vehicles never come closer than
the closer of their start and goal distances divided by √2 (Turpin, Michael and Kumar,
"CAPT: Concurrent assignment and planning of trajectories for multiple robots", IJRR 2014):
no two segments cross, so an assembly from anywhere is collision-free when the starts and the
slots are far enough apart. A passage reshape asks ``assign_slots`` for the assignment and
checks the segments with ``min_separation_along``; the formation's assembly (the station at
``start``, the offline simulator at t = 0: the same call) asks ``plan_assembly``, which keeps
the vehicles the file pins to their own slot and the file's assignment on a tie.

The assignment is the Hungarian algorithm (shortest augmenting paths with potentials,
O(n³)), numpy over the columns, no solver. Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The operator's reshape check, imported rather than copied so both say the same (station's
# reshape module is pure numpy and imports nothing of the station's loop: no import cycle).
from gcs_formation.control.shapes import pair_min_along

__all__ = ["Assembly", "assign_offsets", "assign_slots", "linear_assignment",
           "min_separation_along", "plan_assembly"]

#: Two assignments whose sums of squared distances differ by less than this (relative) are a
#: tie, and a tie keeps the file's assignment.
TIE_RTOL = 1e-9


def linear_assignment(cost: np.ndarray) -> np.ndarray:
    """The column of each row minimising the sum of ``cost`` (n, n) finite: (n,) ints, a
    permutation."""
    c = np.asarray(cost, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] != c.shape[1]:
        raise ValueError(f"linear_assignment: expected a square matrix, got shape {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError("linear_assignment: expected finite costs")
    n = c.shape[0]
    # Potentials u (rows), v (columns); p[j]: the row matched to column j (1-based, 0 = none).
    u = np.zeros(n + 1)
    v = np.zeros(n + 1)
    p = np.zeros(n + 1, dtype=int)
    way = np.zeros(n + 1, dtype=int)
    for i in range(1, n + 1):
        p[0] = i
        j0 = 0
        minv = np.full(n + 1, np.inf)
        used = np.zeros(n + 1, dtype=bool)
        while True:
            used[j0] = True
            i0 = p[j0]
            free = ~used[1:]
            cur = c[i0 - 1] - u[i0] - v[1:]
            better = free & (cur < minv[1:])
            minv[1:][better] = cur[better]
            way[1:][better] = j0
            masked = np.where(free, minv[1:], np.inf)
            j1 = int(np.argmin(masked)) + 1
            delta = masked[j1 - 1]
            u[p[used]] += delta
            v[used] -= delta
            minv[1:][free] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while j0:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
    out = np.empty(n, dtype=int)
    out[p[1:] - 1] = np.arange(n)
    return out


def assign_slots(starts_m: np.ndarray, slots_m: np.ndarray) -> np.ndarray:
    """``perm`` (n,) with vehicle i going to slot ``perm[i]``: the minimum sum of squared
    distances between ``starts_m`` (n, 3) and ``slots_m`` (n, 3) (CAPT's assignment)."""
    a = np.asarray(starts_m, dtype=np.float64)
    b = np.asarray(slots_m, dtype=np.float64)
    if a.ndim != 2 or a.shape != b.shape or a.shape[1] != 3:
        raise ValueError(f"assign_slots: expected two (n, 3) arrays, got {a.shape} and "
                         f"{b.shape}")
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)
    return linear_assignment(d2)


def min_separation_along(starts_m: np.ndarray, goals_m: np.ndarray) -> float:
    """The closest two vehicles come when each moves on the straight segment from its start
    to its goal (n, 3), all with the same progress s ∈ [0, 1] (a synchronised blend, as the
    controller's reshape flies it); inf for fewer than two."""
    a = np.asarray(starts_m, dtype=np.float64)
    b = np.asarray(goals_m, dtype=np.float64)
    n = len(a)
    if n < 2:
        return float("inf")
    i, j = np.triu_indices(n, 1)
    return float(pair_min_along(a[i] - a[j], b[i] - b[j]).min())


def assign_offsets(positions_m: np.ndarray, reference_m: np.ndarray, offsets_m: np.ndarray
                   ) -> tuple[np.ndarray, float]:
    """Assembly from wherever the vehicles are: (offsets (n, 3) in vehicle order, the closest
    two vehicles come on straight synchronised paths). Vehicle i gets the slot
    ``reference_m + offsets_m[perm[i]]`` of ``assign_slots``; the formation's set of offsets
    is unchanged, only who flies which. The caller checks the separation (CAPT guarantees at
    least min(start spacing, slot spacing) / √2)."""
    x = np.asarray(positions_m, dtype=np.float64)
    off = np.asarray(offsets_m, dtype=np.float64)
    slots = np.asarray(reference_m, dtype=np.float64).reshape(3) + off
    perm = assign_slots(x, slots)
    return off[perm], min_separation_along(x, slots[perm])


@dataclass(frozen=True, eq=False)
class Assembly:
    """Who flies which slot from here (``plan_assembly``).

    ``slot_of`` (n,) ints: vehicle i flies the slot the file gives vehicle ``slot_of[i]``
    (identity: the file's assignment). ``offsets_m`` (n, 3): the offsets in vehicle order
    (``offsets[slot_of]``). ``min_separation_m`` / ``file_min_separation_m``: the closest two
    vehicles come on straight synchronised paths to their slots with this assignment / with
    the file's (inf for fewer than two)."""

    slot_of: np.ndarray
    offsets_m: np.ndarray
    min_separation_m: float
    file_min_separation_m: float

    @property
    def changed(self) -> bool:
        """True when some vehicle flies another vehicle's slot."""
        return bool(np.any(self.slot_of != np.arange(len(self.slot_of))))


def plan_assembly(positions_m: np.ndarray, reference_m: np.ndarray, offsets_m: np.ndarray, *,
                  keep: np.ndarray | None = None) -> Assembly:
    """The assignment for an assembly from ``positions_m`` (n, 3) onto the slots
    ``reference_m`` (3,) + ``offsets_m`` (n, 3): the minimum sum of squared distances
    (CAPT) over the vehicles not in ``keep`` (n,) bool (those, and any vehicle whose position
    is not finite, fly their own offset). The file's assignment is kept unless the minimum is
    smaller by more than ``TIE_RTOL``."""
    x = np.asarray(positions_m, dtype=np.float64)
    off = np.asarray(offsets_m, dtype=np.float64)
    n = len(off)
    if x.shape != (n, 3) or off.shape != (n, 3):
        raise ValueError(f"plan_assembly: expected two (n, 3) arrays, got {x.shape} and "
                         f"{off.shape}")
    slots = np.asarray(reference_m, dtype=np.float64).reshape(3) + off
    fixed = np.zeros(n, dtype=bool) if keep is None else np.asarray(keep, dtype=bool).copy()
    fixed |= ~np.isfinite(x).all(axis=1)
    slot_of = np.arange(n)
    free = np.flatnonzero(~fixed)
    if len(free) > 1:
        d2 = ((x[free, None, :] - slots[None, free, :]) ** 2).sum(axis=2)
        perm = linear_assignment(d2)
        best = float(d2[np.arange(len(free)), perm].sum())
        own = float(np.trace(d2))
        if best < own - TIE_RTOL * max(own, 1.0):
            slot_of[free] = free[perm]
    known = np.isfinite(x).all(axis=1)
    return Assembly(slot_of=slot_of, offsets_m=off[slot_of].copy(),
                    min_separation_m=min_separation_along(x[known], slots[slot_of][known]),
                    file_min_separation_m=min_separation_along(x[known], slots[known]))

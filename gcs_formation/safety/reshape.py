"""Checks for the operator's runtime changes: a new target (retarget) and new offsets (reshape).

Pure (numpy only): the station calls these before it hands a change to the controller, so a
change that fails a check is refused with its reason and never applied. Frames: the flight
frame (ENU m, the scenario moved up by the start altitude), where the controller works.

Reshape: the controller blends the offsets linearly in δ with a smoothstep in time
(``FormationController.reshape``), so the relative position of two slots moves along the
straight segment from its old value to its new one; the separation check is the minimum of
that segment's length, in closed form, for every pair — not only the end shape.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gcs_formation.control.shapes import (  # noqa: F401  (part of this module's API)
    RESHAPE_ACCEL_MPS2,
    RESHAPE_MIN_S,
    RESHAPE_SPEED_MPS,
    SEPARATION_FACTOR,
    blend_duration_s,
    pair_min_along,
    required_separation_m,
)
from gcs_formation.errors import GcsError

#: No slot lower than this above the formation origin's ground (flight frame z), m.
MIN_SLOT_ALT_M = 0.5


@dataclass(frozen=True)
class ReshapePlan:
    offsets_m: np.ndarray        # (n, 3) the new offsets
    duration_s: float            # how long the blend takes
    min_separation_m: float      # the closest two slots come, during or after
    max_move_m: float            # the largest slot displacement


def parse_offsets(raw: object, names: list[str], current_m: np.ndarray) -> np.ndarray:
    """``{name: [e, n, u], ...}`` (any subset of the vehicles) → (n, 3); unnamed vehicles keep
    their current offset. Raises ``GcsError`` naming the bad entry."""
    if not isinstance(raw, dict) or not raw:
        raise GcsError("reshape: offsets_m: expected a mapping of vehicle name to [e, n, u] "
                       f"metres (got {type(raw).__name__})")
    out = np.array(current_m, dtype=float).copy()
    for name, value in raw.items():
        if name not in names:
            raise GcsError(f"reshape: offsets_m.{name}: no vehicle named {name!r} "
                           f"(vehicles: {', '.join(names)})")
        if (not isinstance(value, list | tuple) or len(value) != 3
                or not all(isinstance(x, int | float) and not isinstance(x, bool)
                           for x in value)):
            raise GcsError(f"reshape: offsets_m.{name}: expected [e, n, u] metres "
                           f"(got {value!r})")
        vec = np.array(value, dtype=float)
        if not np.isfinite(vec).all():
            raise GcsError(f"reshape: offsets_m.{name}: expected finite numbers (got {value!r})")
        out[names.index(name)] = vec
    return out


def plan_reshape(names: list[str], old_m: np.ndarray, new_m: np.ndarray, *,
                 collision_distance_m: float, leader_pos_m: np.ndarray,
                 target_m: np.ndarray, obstacle_centers_m: np.ndarray,
                 obstacle_radii_m: np.ndarray, fence: object = None) -> ReshapePlan:
    """Check a reshape from ``old_m`` to ``new_m`` (n, 3); raise ``GcsError`` with the first
    reason it is refused, else return the plan.

    Refused when two slots would come closer than ``required_separation_m`` at any moment of
    the blend, when a new slot lies inside an obstacle or below ``MIN_SLOT_ALT_M`` where the
    reference is now or at its target, or outside the geofence there.
    """
    old = np.asarray(old_m, dtype=float)
    new = np.asarray(new_m, dtype=float)
    n = len(names)
    need = required_separation_m(collision_distance_m)
    min_sep = math.inf
    if n > 1:
        i, j = np.triu_indices(n, 1)
        dmin = pair_min_along(old[i] - old[j], new[i] - new[j])
        k = int(np.argmin(dmin))
        min_sep = float(dmin[k])
        if min_sep < need:
            end = float(np.linalg.norm(new[i[k]] - new[j[k]]))
            when = "in the new shape" if abs(end - min_sep) < 1e-9 else "on the way there"
            raise GcsError(f"reshape refused: {names[i[k]]} and {names[j[k]]} would come "
                           f"{min_sep:.3f} m apart {when} (< {need:.3g} m = "
                           f"{SEPARATION_FACTOR:g} × limits.collision_distance_m)")
    check_slots(names, new, [("now", leader_pos_m), ("at the target", target_m)],
                obstacle_centers_m, obstacle_radii_m, fence, what="reshape")
    move = float(np.linalg.norm(new - old, axis=1).max()) if n else 0.0
    return ReshapePlan(new, blend_duration_s(move), min_sep, move)


def check_slots(names: list[str], offsets_m: np.ndarray, where: list[tuple[str, np.ndarray]],
                obstacle_centers_m: np.ndarray, obstacle_radii_m: np.ndarray,
                fence: object = None, *, what: str) -> None:
    """Every slot (reference + offset) at each of ``where``'s reference positions: above
    ``MIN_SLOT_ALT_M``, outside every obstacle, inside the fence. Raises ``GcsError``."""
    from gcs_formation.control import limits as safety

    centers = np.asarray(obstacle_centers_m, dtype=float).reshape(-1, 3)
    radii = np.asarray(obstacle_radii_m, dtype=float).reshape(-1)
    for label, ref in where:
        slots = np.asarray(ref, dtype=float).reshape(3) + offsets_m
        for k, name in enumerate(names):
            if slots[k, 2] < MIN_SLOT_ALT_M:
                raise GcsError(f"{what} refused: {name}'s slot {label} would be "
                               f"{slots[k, 2]:.2f} m up (< {MIN_SLOT_ALT_M:g} m)")
            if len(radii):
                d = np.linalg.norm(centers - slots[k], axis=1) - radii
                o = int(np.argmin(d))
                if d[o] < 0:
                    raise GcsError(f"{what} refused: {name}'s slot {label} would be "
                                   f"{-d[o]:.2f} m inside obstacle {o}")
        if fence is not None:
            clipped = safety.clip_to_fence(slots, fence)
            out = np.linalg.norm(clipped - slots, axis=1) > 1e-9
            if out.any():
                k = int(np.argmax(out))
                raise GcsError(f"{what} refused: {names[k]}'s slot {label} would be outside "
                               "the geofence")


def check_target(names: list[str], offsets_m: np.ndarray, target_m: np.ndarray, *,
                 obstacle_centers_m: np.ndarray, obstacle_radii_m: np.ndarray,
                 fence: object = None) -> np.ndarray:
    """A retarget's new target (3,) in the flight frame: finite, every slot there above the
    ground, outside the obstacles and inside the fence. Returns it; raises ``GcsError``."""
    t = np.asarray(target_m, dtype=float).reshape(-1)
    if t.shape != (3,) or not np.isfinite(t).all():
        raise GcsError(f"retarget refused: the target must be three finite numbers (got "
                       f"{np.asarray(target_m).tolist()!r})")
    check_slots(names, np.asarray(offsets_m, dtype=float), [("at the new target", t)],
                obstacle_centers_m, obstacle_radii_m, fence, what="retarget")
    return t


#: Default horizontal spacing of the landing footprint, as a multiple of
#: ``limits.collision_distance_m``: room for each of two neighbours to drift one collision
#: distance toward the other while it descends (wind, its estimate) and still touch down apart.
LANDING_SPACING_FACTOR = 3.0


def landing_spacing_m(collision_distance_m: float, configured_m: float | None) -> float:
    """``safety.landing_spacing_m`` if set (0: no spread), else the factor's default."""
    if configured_m is not None:
        return float(configured_m)
    return LANDING_SPACING_FACTOR * float(collision_distance_m)


def landing_spreads(offsets_m: np.ndarray, spacing_m: float,
                    members: np.ndarray | None = None) -> list[np.ndarray]:
    """Candidate offsets whose horizontal footprint keeps every pair of ``members`` at least
    ``spacing_m`` apart, the one with the smallest largest move first; none when the
    current footprint already does. The caller flies the first its checks accept.

    Every vehicle lands straight down from its slot, so two slots stacked or close in plan
    view touch down close whatever their altitudes. The footprint is scaled about its
    centroid (the shape is kept, every pair moves apart, none comes closer on the way), or
    the members go on a ring around the centroid in the order of their bearings (the only
    way when two slots are stacked, and often a smaller move). Altitude offsets are kept.
    Members default to all; the others keep their offsets.
    """
    off = np.asarray(offsets_m, dtype=float)
    idx = np.arange(len(off)) if members is None else np.flatnonzero(members)
    if spacing_m <= 0 or len(idx) < 2:
        return []
    h = off[idx, :2]
    i, j = np.triu_indices(len(idx), 1)
    dmin = float(np.linalg.norm(h[i] - h[j], axis=1).min())
    if dmin >= spacing_m:
        return []
    c = h.mean(axis=0)
    rel = h - c
    candidates = []
    if dmin > 1e-6 * spacing_m:
        candidates.append(c + rel * (spacing_m / dmin))
    k = len(idx)
    radius = spacing_m / (2.0 * math.sin(math.pi / k)) if k > 2 else spacing_m / 2.0
    order = np.lexsort((idx, np.arctan2(rel[:, 1], rel[:, 0])))
    angles = np.empty(k)
    angles[order] = np.arange(k) * (2.0 * math.pi / k)
    # Start the ring at the first member's own bearing so that it moves least.
    first = order[0]
    angles = angles + math.atan2(rel[first, 1], rel[first, 0])
    candidates.append(c + radius * np.column_stack([np.cos(angles), np.sin(angles)]))
    candidates.sort(key=lambda new: float(np.linalg.norm(new - h, axis=1).max()))
    out = []
    for plan_view in candidates:
        full = off.copy()
        full[idx, :2] = plan_view
        out.append(full)
    return out

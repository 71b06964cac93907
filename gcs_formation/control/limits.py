"""Pure safety clamps applied to every setpoint before it leaves the ground station.

Nothing here has state, a clock or I/O: the station and the offline simulator call the same
functions in the same order (see ``FormationController.tick``), so both paths clamp the same way.
Arrays are ENU, metres / m/s / m/s², shape ``(n, 3)`` (one row per vehicle) unless stated.

Order used by the controller, and why:

1. ``fence_push``: near a geofence face, forbid outward acceleration and add an inward push
   that grows through the margin band and is strong enough to stop the outward velocity before
   the face. It comes first so that the speed limit and the acceleration cap below still hold.
2. ``limit_speed``: cut the part of the acceleration that would carry the velocity predicted
   one period ahead past the speed limit (and brake if already over it).
3. ``clamp_accel_norm``: scale each row down to the acceleration cap. Scaling toward zero never
   re-opens the speed limit (the speed after one period is convex in the scale factor).
4. ``refuse_non_finite``: any NaN/inf raises ``SafetyError`` naming the vehicle row; a setpoint
   with a NaN is never emitted (ArduPilot stops the vehicle on NaN, PX4 drops it).

Geofences: a ``box`` (``min_m``/``max_m`` corners, ENU) or a ``cylinder`` (vertical axis through
``center_m`` (x, y), default the formation origin, ``radius_m``, ``min_alt_m``..``max_alt_m`` on
z). Any object with those attributes works (e.g. ``gcs_formation.config.Geofence``);
``Fence`` below is the local spelling for code that has no config.

``limit_setpoint`` / ``limit_setpoints``: the station's second line of defence after the
controller's tick (NaN refusal, the acceleration and speed caps, the fence on every position
setpoint), one vehicle or (k, 3) rows at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from gcs_formation.errors import SafetyError

__all__ = [
    "Fence",
    "FenceLike",
    "LimitsLike",
    "bound_reference_accel",
    "clamp_accel_norm",
    "clip_reference",
    "clip_to_fence",
    "fence_distance",
    "fence_push",
    "limit_setpoint",
    "limit_setpoints",
    "limit_speed",
    "pace_factor",
    "refuse_non_finite",
    "stopping_speed",
]

_EPS = 1e-9
#: The stopping deceleration is overestimated by this factor: the command is held for a
#: whole period, so a braking profile computed exactly for continuous time overshoots.
_BRAKE_MARGIN = 1.25


class FenceLike(Protocol):
    """What the geofence functions read (``gcs_formation.config.Geofence`` fits)."""

    kind: str


@dataclass(frozen=True, kw_only=True)
class Fence:
    """A geofence in the formation's ENU frame (metres).

    ``box``: ``min_m``, ``max_m`` (3,) corners. ``cylinder``: ``radius_m`` around the vertical
    axis through ``center_m`` (x, y; default (0, 0)), ``min_alt_m``..``max_alt_m`` on z.
    """

    kind: Literal["box", "cylinder"]
    min_m: tuple[float, float, float] | None = None
    max_m: tuple[float, float, float] | None = None
    radius_m: float | None = None
    min_alt_m: float | None = None
    max_alt_m: float | None = None
    center_m: tuple[float, float] | None = None


def _rows(name: str, value: np.ndarray) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise SafetyError(f"{name}: expected shape (n, 3), got {np.shape(value)}")
    return arr


def refuse_non_finite(name: str, value: np.ndarray | None) -> None:
    """Raise ``SafetyError`` if ``value`` holds a NaN or inf, naming ``name`` and the vehicle row.

    ``value`` may be (n, 3), (3,) or None (nothing to check).
    """
    if value is None:
        return
    arr = np.asarray(value, dtype=np.float64)
    finite = np.isfinite(arr)
    if finite.all():
        return
    if arr.ndim >= 2:
        row = int(np.argwhere(~finite)[0][0])
        raise SafetyError(f"{name}: non-finite value for vehicle {row} ({arr[row].tolist()}); "
                          "setpoint refused")
    raise SafetyError(f"{name}: non-finite value ({arr.tolist()}); setpoint refused")


def clamp_accel_norm(accel_mps2: np.ndarray, limit_mps2: float | None) -> np.ndarray:
    """Scale each row of ``accel_mps2`` (n, 3) so its Euclidean norm is at most ``limit_mps2``.

    The direction is kept (a norm cap, not a per-axis cap, so the formation's push keeps its
    heading). ``None`` means no limit. Returns a new array.
    """
    a = _rows("accel_mps2", accel_mps2).copy()
    if limit_mps2 is None:
        return a
    if not limit_mps2 > 0:
        raise SafetyError(f"accel limit: expected > 0 m/s^2, got {limit_mps2}")
    norm = np.linalg.norm(a, axis=1)
    over = norm > limit_mps2
    a[over] *= (limit_mps2 / norm[over])[:, None]
    return a


def bound_reference_accel(v_mps: np.ndarray, a_mps2: np.ndarray, step_s: float, *,
                          speed_mps: float | None, accel_mps2: float | None) -> np.ndarray:
    """The leader reference's acceleration (3,) held to what the vehicles can follow.

    ``v_mps`` (3,): the reference velocity now; ``a_mps2`` (3,): F_l; ``step_s``: the fine
    step it is held for. Speed: if ``|v + a·h|`` would exceed ``speed_mps`` the next velocity
    is put back on that sphere and the acceleration recomputed from it (the part along the
    motion that would overspeed is cut, a turn or a braking force passes). Then the norm is
    capped at ``accel_mps2``. The result is what the reference really does, so it is also
    what the followers are fed forward (a_d stays the derivative of v_d). None: no bound.
    """
    a = a_mps2
    if speed_mps is not None:
        nxt = v_mps + a * step_s
        sp = math.sqrt(float(nxt @ nxt))
        if sp > speed_mps:
            a = (nxt * (speed_mps / sp) - v_mps) / step_s
    if accel_mps2 is not None:
        mag = math.sqrt(float(a @ a))
        if mag > accel_mps2:
            a = a * (accel_mps2 / mag)
    return a


def stopping_speed(distance_m: float, accel_mps2: float, *, share: float = 0.8) -> float:
    """The fastest the leader reference may move ``distance_m`` from its target and still stop
    on it braking at ``share`` of ``accel_mps2``: sqrt(2·share·a·d). A bounded reference
    that is not told where to stop brakes too late and swings about its target (ArduCopter
    SITL, the long leg: 1.3 m past it, back, and past again, the formation 0.3 m behind the
    swings); the share leaves room for the fine steps' discretisation."""
    return math.sqrt(2.0 * share * accel_mps2 * max(distance_m, 0.0))


def pace_factor(error_m: float, *, free_m: float, span_m: float, floor: float) -> float:
    """Share of the reference's speed bound kept when the worst vehicle is ``error_m`` from
    its slot: 1 up to ``free_m`` (the deformation the law makes round an obstacle), then
    down linearly to ``floor`` at ``free_m + span_m`` and beyond (a floor > 0: a vehicle
    that cannot follow at all is the follower escape's, not a reason to stop for good)."""
    if error_m <= free_m:
        return 1.0
    return max(floor, 1.0 - (1.0 - floor) * (error_m - free_m) / span_m)


def limit_speed(accel_mps2: np.ndarray, vel_mps: np.ndarray, period_s: float,
                limit_mps: float | None) -> np.ndarray:
    """Cut the acceleration so the velocity one period ahead, ``v + a·T``, is within the limit.

    ``vel_mps`` (n, 3) is the (predicted) velocity now. If ``|v + a·T|`` would exceed
    ``limit_mps``, the next velocity is projected back onto the sphere of that radius and the
    acceleration recomputed from it: components along the motion that would overspeed are cut,
    sideways components (turns) are mostly kept, and a vehicle already over the limit is braked
    back to it. ``None`` means no limit. Returns a new (n, 3) array.
    """
    a = _rows("accel_mps2", accel_mps2).copy()
    if limit_mps is None:
        return a
    if not limit_mps > 0:
        raise SafetyError(f"speed limit: expected > 0 m/s, got {limit_mps}")
    if not period_s > 0:
        raise SafetyError(f"speed limit: period must be > 0 s, got {period_s}")
    v = _rows("vel_mps", vel_mps)
    v_next = v + a * period_s
    speed = np.linalg.norm(v_next, axis=1)
    over = speed > limit_mps
    if over.any():
        v_capped = v_next[over] * (limit_mps / speed[over])[:, None]
        a[over] = (v_capped - v[over]) / period_s
    return a


def _cyl_center(fence: FenceLike) -> np.ndarray:
    c = getattr(fence, "center_m", None)
    return np.zeros(2) if c is None else np.asarray(c, dtype=np.float64)[:2]


def _box(fence: FenceLike) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(fence.min_m, dtype=np.float64)  # type: ignore[attr-defined]
    hi = np.asarray(fence.max_m, dtype=np.float64)  # type: ignore[attr-defined]
    return lo, hi


def _alt(fence: FenceLike) -> tuple[float, float]:
    lo = getattr(fence, "min_alt_m", None)
    hi = getattr(fence, "max_alt_m", None)
    return (-np.inf if lo is None else float(lo)), (np.inf if hi is None else float(hi))


def clip_to_fence(pos_m: np.ndarray, fence: FenceLike | None, *, margin_m: float = 0.0
                  ) -> np.ndarray:
    """Return positions (n, 3) moved to the nearest point inside ``fence`` shrunk by ``margin_m``.

    Used on every position setpoint (and, through ``clip_reference``, on the leader
    reference). ``None`` fence: returned unchanged (a copy).
    """
    p = _rows("pos_m", pos_m).copy()
    if fence is None:
        return p
    if fence.kind == "box":
        lo, hi = _box(fence)
        lo_m, hi_m = lo + margin_m, hi - margin_m
        # A margin wider than the box collapses it onto its centre rather than inverting it.
        mid = (lo + hi) / 2
        lo_m, hi_m = np.minimum(lo_m, mid), np.maximum(hi_m, mid)
        return np.clip(p, lo_m, hi_m)
    if fence.kind == "cylinder":
        c = _cyl_center(fence)
        r = max(float(fence.radius_m) - margin_m, 0.0)  # type: ignore[attr-defined]
        h = p[:, :2] - c
        dist = np.linalg.norm(h, axis=1)
        out = dist > r
        h[out] *= (r / np.maximum(dist[out], _EPS))[:, None]
        p[:, :2] = c + h
        zlo, zhi = _alt(fence)
        zlo_m, zhi_m = zlo + margin_m, zhi - margin_m
        if zlo_m > zhi_m:
            zlo_m = zhi_m = (zlo + zhi) / 2
        p[:, 2] = np.clip(p[:, 2], zlo_m, zhi_m)
        return p
    raise SafetyError(f"geofence.kind: expected 'box' or 'cylinder', got {fence.kind!r}")


def fence_distance(pos_m: np.ndarray, fence: FenceLike) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance to each fence face and its outward normal.

    Returns ``(dist (n, k), normal (k, 3) or (n, k, 3))``: ``dist`` > 0 inside. Box: k = 6 faces
    (−x, +x, −y, +y, −z, +z). Cylinder: k = 3 (wall, floor, ceiling); the wall's normal
    depends on the vehicle, so normals are (n, 3, 3).
    """
    p = _rows("pos_m", pos_m)
    n = p.shape[0]
    if fence.kind == "box":
        lo, hi = _box(fence)
        dist = np.empty((n, 6))
        dist[:, 0::2] = p - lo
        dist[:, 1::2] = hi - p
        normals = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]],
                           dtype=np.float64)
        return dist, np.broadcast_to(normals, (n, 6, 3))
    if fence.kind == "cylinder":
        c = _cyl_center(fence)
        h = p[:, :2] - c
        rho = np.linalg.norm(h, axis=1)
        radial = np.zeros((n, 3))
        nz = rho > _EPS
        radial[nz, :2] = h[nz] / rho[nz, None]
        zlo, zhi = _alt(fence)
        dist = np.stack([float(fence.radius_m) - rho,  # type: ignore[attr-defined]
                         p[:, 2] - zlo, zhi - p[:, 2]], axis=1)
        normals = np.empty((n, 3, 3))
        normals[:, 0] = radial
        normals[:, 1] = (0.0, 0.0, -1.0)
        normals[:, 2] = (0.0, 0.0, 1.0)
        return dist, normals
    raise SafetyError(f"geofence.kind: expected 'box' or 'cylinder', got {fence.kind!r}")


def fence_push(accel_mps2: np.ndarray, pos_m: np.ndarray, vel_mps: np.ndarray,
               fence: FenceLike | None, *, margin_m: float = 1.0, push_mps2: float = 2.0
               ) -> np.ndarray:
    """Push accelerations inward near the fence; returns a new (n, 3) array.

    For every face closer than ``margin_m`` (distance s, outward normal n̂): the outward
    component a·n̂ is limited to ``−(push_mps2·(1 − s/margin) + 1.25·v_out²/(2·max(s, 0.05)))``
    where v_out = max(v·n̂, 0): the first term is an inward spring across the band, the second
    the deceleration that stops the outward velocity before the face. Outside the fence
    (s ≤ 0) the full inward push applies. Faces farther than the margin are untouched, so a
    formation well inside the fence flies the law's commands unchanged.
    """
    a = _rows("accel_mps2", accel_mps2).copy()
    if fence is None:
        return a
    if not margin_m > 0:
        raise SafetyError(f"geofence margin: expected > 0 m, got {margin_m}")
    p = _rows("pos_m", pos_m)
    v = _rows("vel_mps", vel_mps)
    dist, normals = fence_distance(p, fence)
    for k in range(dist.shape[1]):
        s = dist[:, k]
        near = s < margin_m
        if not near.any():
            continue
        nk = normals[:, k]
        v_out = np.maximum(np.einsum("ij,ij->i", v, nk), 0.0)
        band = np.clip(1.0 - s / margin_m, 0.0, 1.0)
        required = push_mps2 * band + _BRAKE_MARGIN * v_out**2 / (2.0 * np.maximum(s, 0.05))
        a_out = np.einsum("ij,ij->i", a, nk)
        excess = np.where(near, np.maximum(a_out + required, 0.0), 0.0)
        a -= excess[:, None] * nk
    return a


def clip_reference(x_d: np.ndarray, v_d: np.ndarray, offsets_m: np.ndarray,
                   fence: FenceLike | None, *, margin_m: float = 0.0
                   ) -> tuple[np.ndarray, np.ndarray, bool]:
    """Keep the leader reference where every slot ``x_d + δ_i`` is inside the fence.

    ``x_d``, ``v_d`` (3,), ``offsets_m`` (n, 3). Returns ``(x_d, v_d, clipped)``: if the
    reference had to be moved, the velocity components that point out through the fence are
    zeroed so the reference slides along the fence instead of pushing through it.
    """
    x = np.asarray(x_d, dtype=np.float64).copy()
    v = np.asarray(v_d, dtype=np.float64).copy()
    if fence is None:
        return x, v, False
    off = _rows("offsets_m", offsets_m)
    if fence.kind == "box":
        lo, hi = _box(fence)
        lo_r = lo + margin_m - off.min(axis=0)
        hi_r = hi - margin_m - off.max(axis=0)
        mid = (lo_r + hi_r) / 2
        lo_r, hi_r = np.minimum(lo_r, mid), np.maximum(hi_r, mid)
        xc = np.clip(x, lo_r, hi_r)
        v[(xc > x) & (v < 0)] = 0.0
        v[(xc < x) & (v > 0)] = 0.0
    elif fence.kind == "cylinder":
        reach = float(np.linalg.norm(off[:, :2], axis=1).max()) if len(off) else 0.0
        shrunk = Fence(kind="cylinder", radius_m=max(float(fence.radius_m)  # type: ignore[attr-defined]
                                                     - reach, 0.0),
                       center_m=tuple(_cyl_center(fence)),
                       min_alt_m=_alt(fence)[0] - float(off[:, 2].min()),
                       max_alt_m=_alt(fence)[1] - float(off[:, 2].max()))
        xc = clip_to_fence(x, shrunk, margin_m=margin_m)[0]
        d = xc - x
        if np.linalg.norm(d[:2]) > 0:
            radial = np.zeros(3)
            radial[:2] = -d[:2] / np.linalg.norm(d[:2])
            out = float(v @ radial)
            if out > 0:
                v -= out * radial
        if (d[2] > 0 and v[2] < 0) or (d[2] < 0 and v[2] > 0):
            v[2] = 0.0
    else:
        raise SafetyError(f"geofence.kind: expected 'box' or 'cylinder', got {fence.kind!r}")
    clipped = bool(np.any(np.abs(xc - x) > 0))
    return xc, v, clipped


class LimitsLike(Protocol):
    """What :func:`limit_setpoint` reads of ``config.limits`` (m/s^2, m/s; None: no cap)."""

    accel_mps2: float | None
    speed_mps: float | None


def limit_setpoint(name: str, p: np.ndarray | None, v: np.ndarray | None, a: np.ndarray, *,
                   limits: LimitsLike, fence: FenceLike | None
                   ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray]:
    """The station's last line on one vehicle's setpoint, (3,) arrays: refuse a non-finite
    value (``SafetyError`` naming ``name``), cap the acceleration's norm and the speed, clip
    the position into the fence. Returns ``(p, v, a)``."""
    refuse_non_finite(f"{name} acceleration", a)
    refuse_non_finite(f"{name} velocity", v)
    refuse_non_finite(f"{name} position", p)
    a = clamp_accel_norm(np.asarray(a)[None, :], limits.accel_mps2)[0]
    if v is not None and limits.speed_mps is not None:
        sp = float(np.linalg.norm(v))
        if sp > limits.speed_mps:
            v = np.asarray(v) * (limits.speed_mps / sp)
    if p is not None and fence is not None:
        p = clip_to_fence(np.asarray(p)[None, :], fence)[0]
    return p, v, a


def limit_setpoints(p: np.ndarray | None, v: np.ndarray | None, a: np.ndarray, *,
                    limits: LimitsLike, fence: FenceLike | None
                    ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray, np.ndarray]:
    """:func:`limit_setpoint` on (k, 3) arrays: clamped copies and the rows refused (non-finite;
    those rows are left as they came and must not be sent)."""
    refused = ~np.isfinite(a).all(axis=1)
    for arr in (v, p):
        if arr is not None:
            refused |= ~np.isfinite(arr).all(axis=1)
    ok = ~refused
    a = np.array(a, dtype=float)
    a[ok] = clamp_accel_norm(a[ok], limits.accel_mps2)
    if v is not None and limits.speed_mps is not None:
        v = np.array(v, dtype=float)
        sp = np.linalg.norm(v, axis=1)
        over = ok & (sp > limits.speed_mps)
        v[over] *= (limits.speed_mps / sp[over])[:, None]
    if p is not None and fence is not None:
        p = np.array(p, dtype=float)
        p[ok] = clip_to_fence(p[ok], fence)
    return p, v, a, refused

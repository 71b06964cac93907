"""A follower's way round an obstacle its slot lies behind (switch ``obstacle_slide``).

The law pulls vehicle i towards its slot and the obstacle repulsion pushes it out along the
surface normal n. When the slot lies behind the obstacle the two are nearly opposed: the
vehicle stops on the near side (a saddle of the potential, the follower's own local minimum)
and only the slot's small sideways offset from the obstacle's centre line lets it creep
round. Measured on ``vehicles/chevron-long.yaml`` (offline, ArduPilot model): a follower held
5–10 m behind its slot for 8 s, the formation waiting for it. Here the part of the pull
blocked by the surface, −(p·n) > 0, is turned along the surface towards the slot's side:

    u_i += w_ij · max(0, −p_i·n_ij) · t̂_ij,   w_ij = clip(1 − d_ij / d_o, 0, 1)

with t̂ the unit projection of (slot − x_i) onto the tangent plane (the horizontal
perpendicular to n when the slot is dead behind the centre), d_ij the distance to the surface.
The turned pull is never larger than the blocked pull, and it fades to zero at the edge of
the repulsion's range, so the command stays continuous there; the repulsion keeps the
clearance (and the safety filter, after the law, the margin).

Under the acceleration cap the repulsion is served first (``saturation_priority``) and the
law's damping shares what is left: a vehicle pressed against an obstacle by a saturated pull
then has no damping along the normal, and its (ideal-model) state bang-bangs in and out of
the repulsion's range at the cap (measured, ArduPilot's 2.25 m/s² model cap on the long leg:
±2.2 m/s² every second for 10 s beside the first obstacle, the vehicle 0.6 m from its surface).
``obstacle_normal_damping`` is the law's own velocity term (k_v with the flight gains) on the
velocity *into* the obstacle, faded in like the slide, to be served with the repulsion.
The law applies both under an acceleration cap only (``FormationLaw.vehicles``): uncapped,
the pull the surface blocks is whatever the repulsion balances (the paper's k1 = 500), and
turned along the surface it is unbounded. Pure numpy, no state.
"""

from __future__ import annotations

import numpy as np

from .forces import Obstacles
from .sal import sal

__all__ = ["obstacle_normal_damping", "obstacle_slide"]

_UP = np.array([0.0, 0.0, 1.0])
_EPS = 1e-9


def _within_range(x: np.ndarray, obstacles: Obstacles, d_o: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (vehicle, obstacle) pair within range, at once (a wall is a hundred spheres):
    (the pairs' vehicle indices, their weights w = 1 − d/d_o, their outward unit normals),
    the two terms' common geometry."""
    centers = np.asarray(obstacles.centers_m, dtype=float).reshape(-1, 3)
    radii = np.asarray(obstacles.radii_m, dtype=float).reshape(-1)
    rel = x[:, None, :] - centers[None, :, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", rel, rel))
    w = np.clip(1.0 - (dist - radii[None, :]) / d_o, 0.0, 1.0)
    iv, io = np.nonzero((w > 0) & (dist > _EPS))
    return iv, w[iv, io], rel[iv, io] / dist[iv, io, None]


def obstacle_slide(x: np.ndarray, pull: np.ndarray, slots: np.ndarray, obstacles: Obstacles,
                   *, d_o: float) -> np.ndarray:
    """The slide acceleration (n, 3) m/s² for vehicles at ``x`` (n, 3) whose law (without
    the obstacle repulsion) asks ``pull`` (n, 3), towards ``slots`` (n, 3); see the module
    docstring. Zero outside every obstacle's range ``d_o`` (m)."""
    out = np.zeros_like(pull)
    if len(obstacles) == 0 or d_o <= 0:
        return out
    iv, w, n = _within_range(x, obstacles, d_o)
    if len(iv) == 0:
        return out
    blocked = np.maximum(0.0, -np.einsum("ij,ij->i", pull[iv], n))
    to_slot = slots[iv] - x[iv]
    q = to_slot - np.einsum("ij,ij->i", to_slot, n)[:, None] * n
    qn = np.sqrt(np.einsum("ij,ij->i", q, q))
    side = np.cross(n, _UP)
    q = np.where((qn > 1e-3)[:, None], q, side)
    qn = np.sqrt(np.einsum("ij,ij->i", q, q))
    ok = qn > _EPS
    t = np.where(ok[:, None], q / np.where(ok, qn, 1.0)[:, None], 0.0)
    np.add.at(out, iv, (w * blocked)[:, None] * t)
    return out


def obstacle_normal_damping(x: np.ndarray, v: np.ndarray, obstacles: Obstacles, *, d_o: float,
                            sal_p: float, sal_a: float, sal_delta: float, linear_per_s: float,
                            limit_mps2: float | np.ndarray | None = None) -> np.ndarray:
    """Damping (n, 3) m/s² of the velocity into each obstacle within its range ``d_o``: the
    law's own velocity term on that component, sal(s, p, a, δ) + linear·s with s the speed
    into the obstacle (flight gains: k_v·s; the paper's gains: as bounded as its sal), times
    the slide's weight w, along the outward normal; each row's norm held to ``limit_mps2``
    (the command's cap; None: unbounded)."""
    out = np.zeros_like(v)
    if len(obstacles) == 0 or d_o <= 0:
        return out
    iv, w, n = _within_range(x, obstacles, d_o)
    speed_in = np.maximum(0.0, -np.einsum("ij,ij->i", v[iv], n))
    push = sal(speed_in, sal_p, sal_a, sal_delta) + linear_per_s * speed_in
    np.add.at(out, iv, (w * push)[:, None] * n)
    if limit_mps2 is not None:
        cap = np.broadcast_to(np.asarray(limit_mps2, dtype=float), (len(out),))
        norm = np.sqrt(np.einsum("ij,ij->i", out, out))
        over = norm > cap
        out[over] *= (cap[over] / norm[over])[:, None]
    return out

"""How the formation's shape may change: the separation kept while slots move and the
smoothstep blend's length. Pure (numpy only).

The controller blends offsets linearly in δ with a smoothstep in time
(``FormationController.reshape``), so the relative position of two slots moves along the
straight segment from its old value to its new one; its closest approach is the minimum over
that segment, in closed form. Shared by the operator's reshape checks
(``gcs_formation.safety.reshape``) and the formation's own reshapes (``passage``,
``followers``, ``assign``), so both keep the same separation and the same speed.
"""

from __future__ import annotations

import math

import numpy as np

#: Separation every pair of slots keeps during and after a reshape, as a multiple of
#: ``limits.collision_distance_m`` (0.2 m → 0.25 m, the demo's separation bar).
SEPARATION_FACTOR = 1.25
#: The slots' speed and acceleration during a reshape (ENU, m/s and m/s^2): slow, because a
#: slot moving at v leaves a following vehicle ≈ (k_v / k_p)·v behind it (0.75 s × v with the
#: demo's flight profile, k_p = 16 s^-2, k_v = 12 s^-1), and that lag must not eat the
#: separation margin.
RESHAPE_SPEED_MPS = 0.25
RESHAPE_ACCEL_MPS2 = 0.25
RESHAPE_MIN_S = 1.0

def required_separation_m(collision_distance_m: float) -> float:
    return SEPARATION_FACTOR * float(collision_distance_m)


def pair_min_along(d0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """Minimum of |d0 + s (d1 − d0)| over s in [0, 1], row by row ((k, 3) → (k,))."""
    dd = d1 - d0
    den = np.einsum("ij,ij->i", dd, dd)
    s = np.where(den > 0, -np.einsum("ij,ij->i", d0, dd) / np.where(den > 0, den, 1.0), 0.0)
    s = np.clip(s, 0.0, 1.0)
    return np.linalg.norm(d0 + s[:, None] * dd, axis=1)


def blend_duration_s(max_move_m: float) -> float:
    """The smoothstep's length for the largest move: peak speed 1.5·D/T ≤ RESHAPE_SPEED_MPS,
    peak acceleration 6·D/T² ≤ RESHAPE_ACCEL_MPS2, and at least RESHAPE_MIN_S."""
    d = float(max_move_m)
    return max(RESHAPE_MIN_S, 1.5 * d / RESHAPE_SPEED_MPS, math.sqrt(6.0 * d / RESHAPE_ACCEL_MPS2))

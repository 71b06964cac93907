"""The variable-gain function ``sal`` (ERRATA.md §1): Han's ADRC ``fal`` scaled by ``p``.

The printed formula is meaningless as typeset; the reading that reproduces the paper is, per
axis::

    sal(x, p, a, δ) = p·|x|^a·sign(x)     if |x| > δ
                      p·x / δ^(1−a)        if |x| ≤ δ

It is odd, continuous at |x| = δ (both branches give p·δ^a·sign(x)) and linear with slope
p/δ^(1−a) near zero, so small errors see a high gain (little steady-state error) and large errors
a sub-linear one (little overshoot). The slope is what makes the paper's gains stiff.
"""

from __future__ import annotations

import numpy as np

__all__ = ["sal", "sal_slope"]


def sal(x: np.ndarray, p: float, a: float, delta: float) -> np.ndarray:
    """Apply sal elementwise (per axis) to ``x`` of any shape; returns the same shape.

    ``x`` in metres (or m/s), ``p`` the gain, ``0 < a <= 1`` the exponent, ``delta > 0`` (same
    unit as ``x``) the half-width of the linear zone. The result has the units of p·x^a.
    """
    x = np.asarray(x, dtype=np.float64)
    # Both branches in one expression: p·|x|^a·sign(x) = p·x·|x|^(a−1) outside δ, and
    # p·x·δ^(a−1) inside; so sal = p·x·max(|x|, δ)^(a−1), continuous by construction.
    return p * x * np.power(np.maximum(np.abs(x), delta), a - 1.0)


def sal_slope(p: float, a: float, delta: float) -> float:
    """sal's slope in the linear zone, p/δ^(1−a): the effective linear gain near zero error."""
    return float(p * delta ** (a - 1.0))

"""What each vehicle is doing now that its telemetry does not say directly: its acceleration.

The safety filter predicts where a vehicle will be when the acceleration it has now runs out
(``barrier.response_offsets``); an autopilot does not drop an acceleration at once. Telemetry
reports position and velocity only, so the acceleration is estimated here from successive
measured velocities. Pure numpy, no state: the controller keeps the previous sample.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ACCEL_FILTER_S", "measured_accel"]

#: Time constant of the measured-acceleration low-pass (s).
ACCEL_FILTER_S = 0.05


def measured_accel(prev_vel: np.ndarray | None, prev_t: np.ndarray, prev_accel: np.ndarray,
                   vel: np.ndarray, t: np.ndarray, active: np.ndarray,
                   cap_mps2: np.ndarray | None, *, filter_s: float = ACCEL_FILTER_S
                   ) -> np.ndarray:
    """Each vehicle's acceleration (n, 3) from its velocity ``vel`` measured at ``t`` (n,) and
    the previous measurement (``prev_vel``, ``prev_t``, estimate ``prev_accel``).

    Differences are taken between measurements, not between ticks: a telemetry stream slower
    than the loop repeats a sample (same ``t``, no new information) and then jumps, and a
    per-tick difference would read that jump as a spike. Low-passed over ``filter_s``, no
    larger than each vehicle's cap ``cap_mps2`` (n,) when given; zero for a vehicle just
    (re)joined or inactive. ``prev_vel`` None (the first tick): zeros.
    """
    n = vel.shape[0]
    if prev_vel is None:
        return np.zeros((n, 3))
    v = np.asarray(vel, dtype=np.float64)
    span = t - prev_t
    fresh = active & np.isfinite(prev_vel).all(axis=1) & np.isfinite(span)
    new = fresh & (span > 1e-6)
    step = np.where(new, span, 1.0)[:, None]
    raw = np.where(new[:, None], (v - np.where(new[:, None], prev_vel, v)) / step, 0.0)
    gain = np.minimum(1.0, np.where(new, span, 0.0) / filter_s)[:, None]
    a = np.where(fresh[:, None], prev_accel + gain * (raw - prev_accel), 0.0)
    if cap_mps2 is not None:
        norm = np.sqrt(np.einsum("ij,ij->i", a, a))
        a = a * np.minimum(1.0, cap_mps2 / np.where(norm > 0, norm, 1.0))[:, None]
    return a

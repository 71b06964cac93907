"""The measured-acceleration estimate the safety filter's response prediction runs on."""

from __future__ import annotations

import numpy as np

from gcs_formation.control.response import ACCEL_FILTER_S, measured_accel


def _run(samples: list[tuple[float, float, float]], cap: float | None = None) -> list[float]:
    """Feed (tick time, telemetry time, vx) ticks for one vehicle; the estimate's x after each."""
    prev_v, prev_t, prev_a = None, np.full(1, np.nan), np.zeros((1, 3))
    out = []
    act = np.ones(1, dtype=bool)
    caps = None if cap is None else np.full(1, cap)
    for _tick, t_meas, vx in samples:
        v = np.array([[vx, 0.0, 0.0]])
        t = np.array([t_meas])
        prev_a = measured_accel(prev_v, prev_t, prev_a, v, t, act, caps)
        prev_v, prev_t = v, t
        out.append(float(prev_a[0, 0]))
    return out


def test_a_repeated_telemetry_sample_is_not_read_as_a_spike() -> None:
    # A vehicle at a steady 2 m/s² whose telemetry (25 Hz) is slower than the loop (50 Hz):
    # every other tick repeats the last sample. Per-tick differences would read 0, 4, 0, 4...
    ticks = [(0.02 * k, 0.04 * (k // 2), 2.0 * 0.04 * (k // 2)) for k in range(60)]
    est = _run(ticks)
    assert abs(est[-1] - 2.0) < 0.05
    assert max(est[10:]) < 2.2, "a repeated sample made the estimate spike"


def test_the_estimate_is_held_to_the_cap_and_starts_at_zero() -> None:
    ticks = [(0.02 * k, 0.02 * k, 10.0 * 0.02 * k) for k in range(40)]
    est = _run(ticks, cap=3.0)
    assert est[0] == 0.0
    assert max(est) <= 3.0 + 1e-12 and est[-1] > 2.9


def test_an_inactive_or_rejoining_vehicle_has_no_acceleration() -> None:
    prev_v = np.array([[np.nan, np.nan, np.nan], [1.0, 0.0, 0.0]])
    a = measured_accel(prev_v, np.array([0.0, 0.0]), np.ones((2, 3)),
                       np.array([[5.0, 0.0, 0.0], [5.0, 0.0, 0.0]]), np.array([0.1, 0.1]),
                       np.array([True, False]), None)
    assert np.all(a == 0.0)


def test_the_low_pass_follows_a_step_with_its_time_constant() -> None:
    dt = 0.004
    ticks = [(dt * k, dt * k, 1.0 * dt * k) for k in range(200)]
    est = _run(ticks)
    k = round(ACCEL_FILTER_S / dt)
    # A discrete first-order low-pass of a unit step after one time constant: ~0.63-0.67.
    assert 0.55 < est[k] < 0.75 and est[-1] > 0.99

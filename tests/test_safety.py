"""gcs_formation.safety: clamps, NaN refusal and geofences (pure functions, no mocks needed)."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_formation import safety
from gcs_formation.errors import SafetyError
from gcs_formation.safety import Fence

BOX = Fence(kind="box", min_m=(-10.0, -10.0, 0.0), max_m=(10.0, 10.0, 20.0))
CYL = Fence(kind="cylinder", radius_m=10.0, min_alt_m=0.0, max_alt_m=20.0, center_m=(1.0, 2.0))


def test_accel_norm_clamp_keeps_direction_and_leaves_small_rows_alone():
    a = np.array([[3.0, 4.0, 0.0], [30.0, 40.0, 0.0], [0.0, 0.0, -12.0]])
    out = safety.clamp_accel_norm(a, 5.0)
    np.testing.assert_allclose(out[0], a[0])
    np.testing.assert_allclose(out[1], [3.0, 4.0, 0.0])
    np.testing.assert_allclose(out[2], [0.0, 0.0, -5.0])
    assert np.all(np.linalg.norm(out, axis=1) <= 5.0 + 1e-12)
    np.testing.assert_allclose(safety.clamp_accel_norm(a, None), a)
    with pytest.raises(SafetyError, match="accel limit"):
        safety.clamp_accel_norm(a, 0.0)


def test_speed_limit_cuts_only_what_would_overspeed():
    T = 0.02
    v = np.array([[1.9, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
    a = np.array([[5.0, 0.0, 0.0], [0.0, 5.0, 0.0], [0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    out = safety.limit_speed(a, v, T, 2.0)
    speed_next = np.linalg.norm(v + out * T, axis=1)
    assert np.all(speed_next <= 2.0 + 1e-9)
    # Row 0 accelerates only up to the limit; row 3 is far from it and untouched.
    np.testing.assert_allclose(out[0], [5.0, 0.0, 0.0])  # 1.9 + 0.1 = 2.0 exactly
    np.testing.assert_allclose(out[3], a[3])
    # Row 1 at the limit may still turn: a sideways component survives.
    assert out[1, 1] > 0 and out[1, 0] < 0
    # Row 2 is over the limit: braked back to it in one period.
    np.testing.assert_allclose(out[2], [-50.0, 0.0, 0.0])


def test_clamps_in_controller_order_respect_both_limits():
    rng = np.random.default_rng(3)
    v = rng.normal(0, 2.0, (200, 3))
    a = rng.normal(0, 20.0, (200, 3))
    out = safety.clamp_accel_norm(safety.limit_speed(a, v, 0.02, 3.0), 5.0)
    assert np.all(np.linalg.norm(out, axis=1) <= 5.0 + 1e-9)
    slow = np.linalg.norm(v, axis=1) <= 3.0
    assert np.all(np.linalg.norm(v[slow] + out[slow] * 0.02, axis=1) <= 3.0 + 1e-9)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_is_refused_naming_the_vehicle(bad):
    a = np.zeros((4, 3))
    a[2, 1] = bad
    with pytest.raises(SafetyError, match="vehicle 2"):
        safety.refuse_non_finite("accel setpoint", a)
    safety.refuse_non_finite("accel setpoint", np.zeros((4, 3)))
    safety.refuse_non_finite("nothing", None)


def test_clip_to_box_and_cylinder():
    p = np.array([[0.0, 0.0, 5.0], [15.0, -20.0, 25.0], [0.0, 0.0, -3.0]])
    out = safety.clip_to_fence(p, BOX)
    np.testing.assert_allclose(out, [[0, 0, 5], [10, -10, 20], [0, 0, 0]])
    out = safety.clip_to_fence(p, BOX, margin_m=1.0)
    np.testing.assert_allclose(out[1], [9, -9, 19])
    c = safety.clip_to_fence(np.array([[21.0, 2.0, 30.0], [1.0, 2.0, 5.0]]), CYL)
    np.testing.assert_allclose(c, [[11.0, 2.0, 20.0], [1.0, 2.0, 5.0]])
    np.testing.assert_allclose(safety.clip_to_fence(p, None), p)
    with pytest.raises(SafetyError, match=r"geofence\.kind"):
        safety.clip_to_fence(p, Fence(kind="sphere"))  # type: ignore[arg-type]


def test_fence_push_leaves_the_interior_alone_and_turns_outward_commands_inward():
    a = np.array([[3.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    p = np.array([[0.0, 0.0, 10.0], [9.5, 0.0, 10.0]])   # centre; 0.5 m from the +x face
    v = np.zeros((2, 3))
    out = safety.fence_push(a, p, v, BOX, margin_m=1.0, push_mps2=2.0)
    np.testing.assert_allclose(out[0], a[0])
    assert out[1, 0] == pytest.approx(-1.0)  # -push·(1 - s/margin) = -2·0.5
    out = safety.fence_push(a, p, v, CYL, margin_m=1.0)
    np.testing.assert_allclose(out[0], a[0])


@pytest.mark.parametrize("fence", [BOX, CYL], ids=["box", "cylinder"])
def test_a_vehicle_driven_at_the_fence_stops_before_it(fence):
    """Double integrator commanded 5 m/s² outward; with fence_push + cap it never leaves."""
    dt = 0.02
    x = np.array([[1.0, 2.0, 10.0]])
    v = np.array([[4.0, 0.0, 0.0]])
    for _ in range(1500):
        a = safety.fence_push(np.array([[5.0, 0.0, 0.0]]), x, v, fence, margin_m=3.0)
        a = safety.clamp_accel_norm(a, 20.0)
        v = v + a * dt
        x = x + v * dt
        inside = safety.clip_to_fence(x, fence)
        assert np.linalg.norm(inside - x) < 1e-9, f"left the fence at {x}"


def test_reference_is_clipped_so_every_slot_stays_inside():
    offsets = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, -2.0, 1.0]])
    x, v, clipped = safety.clip_reference(np.array([9.5, -9.5, 19.5]), np.array([1.0, -1.0, 1.0]),
                                          offsets, BOX)
    assert clipped
    slots = x + offsets
    np.testing.assert_allclose(safety.clip_to_fence(slots, BOX), slots)
    np.testing.assert_allclose(v, 0.0)  # every outward component removed
    _x2, v2, clipped2 = safety.clip_reference(np.array([0.0, 0.0, 5.0]), np.ones(3), offsets, BOX)
    assert not clipped2 and np.allclose(v2, 1.0)
    x3, _, clipped3 = safety.clip_reference(np.array([30.0, 2.0, 5.0]), np.zeros(3), offsets, CYL)
    assert clipped3
    slots = x3 + offsets
    np.testing.assert_allclose(safety.clip_to_fence(slots, CYL), slots, atol=1e-9)

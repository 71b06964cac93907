"""frames.py: geodetic ↔ ENU and the common frame, to the millimetre (pure unit tests)."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest

from gcs_formation.frames import (
    CommonFrame,
    as_lla,
    enu_to_geodetic,
    enu_to_ned,
    geodetic_to_enu,
    ned_to_enu,
)

ZURICH = (47.397742, 8.545594, 488.0)
RNG = np.random.default_rng(20261213)


def _north_of(origin, metres):
    lat, lon, alt = pymap3d.ned2geodetic(metres, 0.0, 0.0, *origin)
    return float(lat), float(lon), float(alt)


def test_swap_is_its_own_inverse_and_keeps_shape() -> None:
    v = RNG.normal(size=(5, 3))
    assert np.array_equal(enu_to_ned(ned_to_enu(v)), v)
    assert ned_to_enu([1.0, 2.0, 3.0]).tolist() == [2.0, 1.0, -3.0]
    assert ned_to_enu(v).shape == (5, 3)


def test_geodetic_round_trip_to_a_millimetre() -> None:
    for _ in range(20):
        enu = RNG.uniform(-500, 500, size=3)
        back = geodetic_to_enu(enu_to_geodetic(enu, ZURICH), ZURICH)
        assert np.allclose(back, enu, atol=1e-6)


def test_known_offset_ten_metres_north() -> None:
    home = _north_of(ZURICH, 10.0)
    assert np.allclose(geodetic_to_enu(home, ZURICH), [0.0, 10.0, 0.0], atol=1e-6)


def test_two_origins_ten_metres_apart_north_line_up() -> None:
    frame = CommonFrame(ZURICH)
    b_origin = _north_of(ZURICH, 10.0)
    # Vehicle a hovers 3 m above its own origin, vehicle b 3 m above its own.
    a = frame.to_common([0.0, 0.0, -3.0], ZURICH)
    b = frame.to_common([0.0, 0.0, -3.0], b_origin)
    assert np.allclose(a, [0.0, 0.0, 3.0], atol=1e-6)
    assert np.allclose(b, [0.0, 10.0, 3.0], atol=1e-3)
    # b reporting 10 m south in its frame is right above a.
    assert np.allclose(frame.to_common([-10.0, 0.0, -3.0], b_origin), a, atol=1e-3)


def test_common_frame_agrees_with_the_exact_geodetic_chain() -> None:
    frame = CommonFrame(ZURICH)
    for _ in range(10):
        origin = enu_to_geodetic(RNG.uniform(-300, 300, size=3), ZURICH)
        ned = RNG.uniform(-200, 200, size=3)
        exact = geodetic_to_enu(pymap3d.ned2geodetic(*ned, *origin), ZURICH)
        assert np.allclose(frame.to_common(ned, origin), exact, atol=1e-4)


def test_positions_round_trip_vectorised() -> None:
    frame = CommonFrame(ZURICH)
    origin = enu_to_geodetic([120.0, -45.0, 2.0], ZURICH)
    ned = RNG.uniform(-100, 100, size=(7, 3))
    enu = frame.to_common(ned, origin)
    assert enu.shape == (7, 3)
    assert np.allclose(frame.from_common(enu, origin), ned, atol=1e-9)
    p = frame.place(origin)
    v = RNG.normal(size=(7, 3))
    assert np.allclose(p.vec_from_common(p.vec_to_common(v)), v, atol=1e-12)
    # With origins 130 m apart the rotation is within 3e-5 of a plain swap.
    assert np.allclose(p.vec_to_common(v), ned_to_enu(v), atol=3e-5 * 4)


def test_accepts_objects_with_lat_lon_alt_attributes() -> None:
    class Geo:
        lat_deg, lon_deg, alt_m = ZURICH

    assert as_lla(Geo()) == ZURICH
    assert CommonFrame(Geo()).origin_lla == ZURICH


@pytest.mark.parametrize("bad", [(91.0, 0.0, 0.0), (float("nan"), 0.0, 0.0), (1.0, 2.0)])
def test_bad_geodetic_points_are_refused(bad) -> None:
    with pytest.raises(ValueError, match="geodetic point"):
        as_lla(bad)

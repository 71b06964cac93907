"""The emulator's own WGS-84 conversion agrees with pymap3d (LOCAL vs GLOBAL consistency)."""

from __future__ import annotations

import numpy as np
import pymap3d

from sim_bridge.geo import Geodetic, ned_to_geodetic


def test_ned_to_geodetic_matches_pymap3d_to_a_tenth_of_a_millimetre():
    rng = np.random.default_rng(0)
    for lat, lon, alt in [(47.397742, 8.545594, 488.0), (-35.363261, 149.16523, 584.0),
                          (0.0, 0.0, 0.0), (89.9, -120.0, 10.0), (-70.0, 179.999, 2500.0)]:
        origin = Geodetic(lat, lon, alt)
        for n, e, d in rng.uniform(-2000, 2000, (50, 3)):
            got = ned_to_geodetic(n, e, d, origin)
            ref = pymap3d.ned2geodetic(n, e, d, lat, lon, alt)
            back = pymap3d.geodetic2ned(got.lat_deg, got.lon_deg, got.alt_m, lat, lon, alt)
            assert np.allclose(back, (n, e, d), atol=1e-4), (back, (n, e, d))
            assert abs(got.alt_m - ref[2]) < 1e-4


def test_fleet_homes_sit_on_the_mavlink_grid():
    from sim_bridge.fleet import build_fleet
    fleet = build_fleet({"count": 4, "offset_step_m": 2.345,
                         "home": [47.3977421234, 8.5, 488.0004]})
    for spec in fleet.vehicles:
        h = spec.home
        assert abs(round(h.lat_deg * 1e7) - h.lat_deg * 1e7) < 1e-6
        assert abs(round(h.lon_deg * 1e7) - h.lon_deg * 1e7) < 1e-6
        assert abs(round(h.alt_m * 1000) - h.alt_m * 1000) < 1e-6
    lons = [s.home.lon_deg for s in fleet.vehicles]
    assert lons == sorted(lons) and len(set(lons)) == 4

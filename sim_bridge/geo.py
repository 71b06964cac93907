"""Geodetic helpers: each vehicle's local NED frame around its own EKF origin (WGS-84).

A flat-earth conversion is off by centimetres over tens of metres at high latitude; pymap3d's
exact ellipsoidal conversion is cheap enough at telemetry rates, so it is used throughout.
"""

from __future__ import annotations

from dataclasses import dataclass

import pymap3d


@dataclass(frozen=True)
class Geodetic:
    """A WGS-84 point: degrees, metres above mean sea level (treated as ellipsoid height)."""

    lat_deg: float
    lon_deg: float
    alt_m: float


def ned_to_geodetic(n_m: float, e_m: float, d_m: float, origin: Geodetic) -> Geodetic:
    """Local NED (metres) around ``origin`` to geodetic."""
    lat, lon, alt = pymap3d.ned2geodetic(n_m, e_m, d_m, origin.lat_deg, origin.lon_deg,
                                         origin.alt_m)
    return Geodetic(float(lat), float(lon), float(alt))


def geodetic_to_ned(point: Geodetic, origin: Geodetic) -> tuple[float, float, float]:
    """Geodetic to local NED (metres) around ``origin``."""
    n, e, d = pymap3d.geodetic2ned(point.lat_deg, point.lon_deg, point.alt_m,
                                   origin.lat_deg, origin.lon_deg, origin.alt_m)
    return float(n), float(e), float(d)


def offset(origin: Geodetic, north_m: float, east_m: float, up_m: float = 0.0) -> Geodetic:
    """The point ``north_m``/``east_m``/``up_m`` from ``origin`` (used to place vehicles' homes)."""
    return ned_to_geodetic(north_m, east_m, -up_m, origin)

"""Geodetic helpers: each vehicle's local NED frame around its own EKF origin (WGS-84).

A flat-earth conversion is off by centimetres over tens of metres at high latitude, so the
conversion is exact on the ellipsoid: NED -> ECEF by the tangent-plane rotation, ECEF ->
geodetic by Heikkinen's closed form (Zhu 1993). pymap3d does the same but costs ~0.7 ms per
call (numpy on scalars), which dominated the emulator's CPU at 50 Hz GLOBAL_POSITION_INT;
this is pure-float math, checked against pymap3d to well under a millimetre
(tests/test_emulator_geo.py). ``geodetic_to_ned`` (not on the hot path) still uses pymap3d.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pymap3d

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_B = WGS84_A * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
WGS84_EP2 = (WGS84_A ** 2 - WGS84_B ** 2) / WGS84_B ** 2


@dataclass(frozen=True)
class Geodetic:
    """A WGS-84 point: degrees, metres above mean sea level (treated as ellipsoid height)."""

    lat_deg: float
    lon_deg: float
    alt_m: float


def geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    """WGS-84 geodetic to ECEF metres."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl = math.sin(lat), math.cos(lat)
    n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * sl * sl)
    return ((n + alt_m) * cl * math.cos(lon), (n + alt_m) * cl * math.sin(lon),
            (n * (1.0 - WGS84_E2) + alt_m) * sl)


def ecef_to_geodetic(x: float, y: float, z: float) -> Geodetic:
    """ECEF metres to WGS-84 geodetic, Heikkinen's exact closed form."""
    a2, b2, e2 = WGS84_A ** 2, WGS84_B ** 2, WGS84_E2
    p = math.hypot(x, y)
    f = 54.0 * b2 * z * z
    g = p * p + (1.0 - e2) * z * z - e2 * (a2 - b2)
    c = e2 * e2 * f * p * p / (g ** 3)
    s = (1.0 + c + math.sqrt(c * c + 2.0 * c)) ** (1.0 / 3.0)
    k = s + 1.0 + 1.0 / s
    pp = f / (3.0 * k * k * g * g)
    q = math.sqrt(1.0 + 2.0 * e2 * e2 * pp)
    r0 = (-(pp * e2 * p) / (1.0 + q)
          + math.sqrt(max(0.0, 0.5 * a2 * (1.0 + 1.0 / q) - pp * (1.0 - e2) * z * z
                          / (q * (1.0 + q)) - 0.5 * pp * p * p)))
    t = p - e2 * r0
    u = math.sqrt(t * t + z * z)
    v = math.sqrt(t * t + (1.0 - e2) * z * z)
    z0 = b2 * z / (WGS84_A * v)
    h = u * (1.0 - b2 / (WGS84_A * v))
    lat = math.atan2(z + WGS84_EP2 * z0, p)
    return Geodetic(math.degrees(lat), math.degrees(math.atan2(y, x)), h)


class LocalFrame:
    """A NED tangent frame at ``origin``, with its ECEF point and rotation cached."""

    def __init__(self, origin: Geodetic) -> None:
        self.origin = origin
        self.x0, self.y0, self.z0 = geodetic_to_ecef(origin.lat_deg, origin.lon_deg,
                                                     origin.alt_m)
        lat, lon = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
        self.sl, self.cl = math.sin(lat), math.cos(lat)
        self.so, self.co = math.sin(lon), math.cos(lon)

    def to_geodetic(self, n_m: float, e_m: float, d_m: float) -> Geodetic:
        sl, cl, so, co = self.sl, self.cl, self.so, self.co
        x = self.x0 - sl * co * n_m - so * e_m - cl * co * d_m
        y = self.y0 - sl * so * n_m + co * e_m - cl * so * d_m
        z = self.z0 + cl * n_m - sl * d_m
        return ecef_to_geodetic(x, y, z)


_FRAMES: dict[Geodetic, LocalFrame] = {}


def ned_to_geodetic(n_m: float, e_m: float, d_m: float, origin: Geodetic) -> Geodetic:
    """Local NED (metres) around ``origin`` to geodetic (exact WGS-84)."""
    frame = _FRAMES.get(origin)
    if frame is None:
        frame = _FRAMES[origin] = LocalFrame(origin)
    return frame.to_geodetic(float(n_m), float(e_m), float(d_m))


def geodetic_to_ned(point: Geodetic, origin: Geodetic) -> tuple[float, float, float]:
    """Geodetic to local NED (metres) around ``origin``."""
    n, e, d = pymap3d.geodetic2ned(point.lat_deg, point.lon_deg, point.alt_m,
                                   origin.lat_deg, origin.lon_deg, origin.alt_m)
    return float(n), float(e), float(d)


def offset(origin: Geodetic, north_m: float, east_m: float, up_m: float = 0.0) -> Geodetic:
    """The point ``north_m``/``east_m``/``up_m`` from ``origin`` (used to place vehicles' homes)."""
    return ned_to_geodetic(north_m, east_m, -up_m, origin)

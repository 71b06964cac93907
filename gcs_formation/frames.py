"""Frames: WGS-84 geodetic ↔ local ENU, and the formation's common ENU frame.

Pure (no I/O, no clock). The control law works in ENU metres around a formation origin; every
vehicle reports LOCAL_POSITION_NED around its *own* EKF origin (GPS_GLOBAL_ORIGIN), and five
SITL vehicles have five origins. :class:`CommonFrame` places each vehicle through its origin:

    p_common = R · ned_to_enu(p_local) + offset

``offset`` (3,) is the vehicle's origin in the common ENU frame and ``R`` (3, 3) turns the
vehicle's tangent plane into the common one (both from WGS-84 ECEF, so the map is exact for
local tangent-plane frames; R differs from the identity by about distance / 6371 km, i.e. it
moves a 100 m vector by 1.6 mm for origins 100 m apart, which is why it is kept).
Velocities and accelerations rotate with R only (translation invariance); with nearby origins a
plain NED↔ENU swap is within micrometres of that.

Geodetic points are ``(lat_deg, lon_deg, alt_m)`` tuples or any object with ``lat_deg``,
``lon_deg`` and ``alt_m`` attributes (the config's ``Geodetic``, telemetry's ``Origin``).
Arrays are ``(3,)`` or ``(n, 3)`` float64; outputs have the input's shape.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pymap3d

LatLonAlt = tuple[float, float, float]


def as_lla(point: Any) -> LatLonAlt:
    """``(lat_deg, lon_deg, alt_m)`` of a tuple or of an object with those attributes.

    Raises ``ValueError`` for a non-finite value or a latitude outside ±90°.
    """
    if hasattr(point, "lat_deg"):
        lla = (float(point.lat_deg), float(point.lon_deg), float(point.alt_m))
    else:
        seq = tuple(float(x) for x in point)
        if len(seq) != 3:
            raise ValueError(f"a geodetic point is (lat_deg, lon_deg, alt_m), got {point!r}")
        lla = (seq[0], seq[1], seq[2])
    if not all(np.isfinite(lla)) or abs(lla[0]) > 90.0:
        raise ValueError(f"invalid geodetic point {lla}")
    return lla


def ned_to_enu(v: Any) -> np.ndarray:
    """(…, 3) NED → ENU: (east, north, up) = (y, x, −z). Its own inverse."""
    a = np.asarray(v, dtype=float)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


enu_to_ned = ned_to_enu  # the swap is an involution


def geodetic_to_enu(point: Any, origin: Any) -> np.ndarray:
    """(3,) ENU metres of geodetic ``point`` around ``origin`` (WGS-84)."""
    p, o = as_lla(point), as_lla(origin)
    e, n, u = pymap3d.geodetic2enu(p[0], p[1], p[2], o[0], o[1], o[2])
    return np.array([e, n, u], dtype=float)


def enu_to_geodetic(enu_m: Any, origin: Any) -> LatLonAlt:
    """Geodetic ``(lat_deg, lon_deg, alt_m)`` of the (3,) ENU point ``enu_m`` around ``origin``."""
    o = as_lla(origin)
    e, n, u = (float(x) for x in np.asarray(enu_m, dtype=float).reshape(3))
    lat, lon, alt = pymap3d.enu2geodetic(e, n, u, o[0], o[1], o[2])
    return float(lat), float(lon), float(alt)


def _ecef_to_enu_matrix(lat_deg: float, lon_deg: float) -> np.ndarray:
    """(3, 3) rotation taking ECEF vectors into the ENU tangent plane at (lat, lon)."""
    la, lo = np.radians(lat_deg), np.radians(lon_deg)
    sl, cl, so, co = np.sin(la), np.cos(la), np.sin(lo), np.cos(lo)
    return np.array([[-so, co, 0.0],
                     [-sl * co, -sl * so, cl],
                     [cl * co, cl * so, sl]])


@dataclass(frozen=True)
class Placement:
    """How one vehicle's local NED frame sits in the common ENU frame.

    ``offset_m`` (3,): the vehicle's origin in the common frame; ``rotation`` (3, 3): vehicle
    ENU axes → common ENU axes.
    """

    vehicle_origin: LatLonAlt
    offset_m: np.ndarray
    rotation: np.ndarray

    def to_common(self, pos_ned_m: Any) -> np.ndarray:
        """Local NED position(s) (3,)/(n, 3) → common ENU."""
        return ned_to_enu(pos_ned_m) @ self.rotation.T + self.offset_m

    def from_common(self, pos_enu_m: Any) -> np.ndarray:
        """Common ENU position(s) → the vehicle's local NED (for position setpoints)."""
        local_enu = (np.asarray(pos_enu_m, dtype=float) - self.offset_m) @ self.rotation
        return enu_to_ned(local_enu)

    def vec_to_common(self, v_ned: Any) -> np.ndarray:
        """Local NED velocity/acceleration → common ENU (rotation only)."""
        return ned_to_enu(v_ned) @ self.rotation.T

    def vec_from_common(self, v_enu: Any) -> np.ndarray:
        """Common ENU velocity/acceleration → local NED (rotation only)."""
        return enu_to_ned(np.asarray(v_enu, dtype=float) @ self.rotation)


@dataclass
class CommonFrame:
    """The formation's ENU frame around the geodetic ``origin``; places vehicles by their own
    EKF origins (placements are cached per origin)."""

    origin: Any
    _lla: LatLonAlt = field(init=False)
    _ecef0: np.ndarray = field(init=False)
    _m0: np.ndarray = field(init=False)
    _cache: dict[LatLonAlt, Placement] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        self._lla = as_lla(self.origin)
        self._ecef0 = np.array(pymap3d.geodetic2ecef(*self._lla), dtype=float)
        self._m0 = _ecef_to_enu_matrix(self._lla[0], self._lla[1])

    @property
    def origin_lla(self) -> LatLonAlt:
        """The formation origin as ``(lat_deg, lon_deg, alt_m)``."""
        return self._lla

    def place(self, vehicle_origin: Any) -> Placement:
        """The :class:`Placement` of a vehicle whose EKF origin is ``vehicle_origin``."""
        lla = as_lla(vehicle_origin)
        hit = self._cache.get(lla)
        if hit is not None:
            return hit
        ecef = np.array(pymap3d.geodetic2ecef(*lla), dtype=float)
        offset = self._m0 @ (ecef - self._ecef0)
        rotation = self._m0 @ _ecef_to_enu_matrix(lla[0], lla[1]).T
        placement = Placement(vehicle_origin=lla, offset_m=offset, rotation=rotation)
        self._cache[lla] = placement
        return placement

    def to_common(self, pos_ned_m: Any, vehicle_origin: Any) -> np.ndarray:
        """A vehicle's LOCAL_POSITION_NED (3,)/(n, 3) → common ENU metres."""
        return self.place(vehicle_origin).to_common(pos_ned_m)

    def from_common(self, pos_enu_m: Any, vehicle_origin: Any) -> np.ndarray:
        """Common ENU metres → that vehicle's local NED (its position setpoint)."""
        return self.place(vehicle_origin).from_common(pos_enu_m)

    def geodetic_to_enu(self, point: Any) -> np.ndarray:
        """(3,) common-frame ENU of a geodetic point."""
        return geodetic_to_enu(point, self._lla)

    def enu_to_geodetic(self, enu_m: Sequence[float] | np.ndarray) -> LatLonAlt:
        """Geodetic point of a (3,) common-frame ENU position."""
        return enu_to_geodetic(enu_m, self._lla)

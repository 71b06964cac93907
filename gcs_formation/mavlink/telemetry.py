"""Telemetry as our own frozen dataclasses (no pymavlink object leaves this package).

Every part carries ``received_s`` (``time.monotonic()`` when its packet arrived at the station)
and, where the message has one, the vehicle's ``time_boot_ms``. Vectors are NED tuples in SI
units. :class:`Telemetry` is the whole latest snapshot: it is replaced, never mutated, so a
reader holding one sees a consistent picture.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from gcs_formation.mavlink.dialect import mav

Vec3 = tuple[float, float, float]

#: SYS_STATUS bits the station reads (MAV_SYS_STATUS_SENSOR).
SENSOR_GYRO = mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
SENSOR_ACCEL = mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
SENSOR_MAG = mav.MAV_SYS_STATUS_SENSOR_3D_MAG
SENSOR_GPS = mav.MAV_SYS_STATUS_SENSOR_GPS
SENSOR_PREARM = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK

LANDED_STATES = {0: "undefined", 1: "on_ground", 2: "in_air", 3: "takeoff", 4: "landing"}


@dataclass(frozen=True, slots=True)
class Status:
    """From HEARTBEAT: what the vehicle is and which mode it is in.

    ``mode`` is the autopilot's own name (PX4 ``"OFFBOARD"``, ``"AUTO.LOITER"``; ArduPilot
    ``"GUIDED"``, ``"LOITER"``), decoded by the vehicle's adapter.
    """

    mav_type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    mode: str
    armed: bool
    system_status: int
    received_s: float
    time_boot_ms: int | None = None


@dataclass(frozen=True, slots=True)
class LocalPosition:
    """LOCAL_POSITION_NED: position (m) and velocity (m/s) in the vehicle's own NED frame,
    whose origin is the vehicle's EKF origin (:class:`Origin`)."""

    pos_ned_m: Vec3
    vel_ned_mps: Vec3
    time_boot_ms: int
    received_s: float


@dataclass(frozen=True, slots=True)
class GlobalPosition:
    """GLOBAL_POSITION_INT: WGS-84 position, altitude AMSL and above home, NED velocity."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    relative_alt_m: float
    vel_ned_mps: Vec3
    heading_deg: float | None
    time_boot_ms: int
    received_s: float


@dataclass(frozen=True, slots=True)
class Attitude:
    """ATTITUDE: Euler angles (rad) and body rates (rad/s)."""

    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rates_radps: Vec3
    time_boot_ms: int
    received_s: float


@dataclass(frozen=True, slots=True)
class Landed:
    """EXTENDED_SYS_STATE: ``state`` is one of undefined, on_ground, in_air, takeoff, landing."""

    state: str
    received_s: float
    time_boot_ms: int | None = None


@dataclass(frozen=True, slots=True)
class Battery:
    """From SYS_STATUS; ``None`` where the vehicle reports "unknown"."""

    voltage_v: float | None
    current_a: float | None
    remaining_pct: float | None
    received_s: float
    time_boot_ms: int | None = None


@dataclass(frozen=True, slots=True)
class Health:
    """SYS_STATUS sensor bits. An ``*_ok`` is ``None`` when the sensor is not reported present.

    ``prearm_ok`` is the PREARM_CHECK bit (0x10000000): ready to arm.
    """

    present: int
    enabled: int
    healthy: int
    gyro_ok: bool | None
    accel_ok: bool | None
    mag_ok: bool | None
    gps_ok: bool | None
    prearm_ok: bool | None
    load_pct: float
    drop_rate_comm_pct: float
    received_s: float
    time_boot_ms: int | None = None


@dataclass(frozen=True, slots=True)
class Origin:
    """The geodetic point the vehicle's LOCAL_POSITION_NED is relative to (its EKF origin).

    ``source`` is ``"gps_global_origin"`` (exact) or ``"home_position"`` (derived from
    HOME_POSITION's geodetic point minus its local x, y, z).
    """

    lat_deg: float
    lon_deg: float
    alt_m: float
    source: str
    received_s: float
    time_usec: int | None = None
    time_boot_ms: int | None = None


@dataclass(frozen=True, slots=True)
class Home:
    """HOME_POSITION: geodetic point (alt AMSL) and its position in the local NED frame."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    pos_ned_m: Vec3
    received_s: float
    time_usec: int | None = None
    time_boot_ms: int | None = None


@dataclass(frozen=True, slots=True)
class StatusText:
    """The last STATUSTEXT: severity (MAV_SEVERITY, 0 = emergency .. 7 = debug) and text."""

    severity: int
    text: str
    received_s: float
    time_boot_ms: int | None = None


@dataclass(frozen=True, slots=True)
class Telemetry:
    """Latest snapshot of one vehicle; a part is ``None`` until its first message arrives."""

    sysid: int
    compid: int = 1
    status: Status | None = None
    local_position: LocalPosition | None = None
    global_position: GlobalPosition | None = None
    attitude: Attitude | None = None
    landed: Landed | None = None
    battery: Battery | None = None
    health: Health | None = None
    origin: Origin | None = None
    home: Home | None = None
    status_text: StatusText | None = None

    @property
    def armed(self) -> bool | None:
        """Armed flag from the last HEARTBEAT (None before the first)."""
        return None if self.status is None else self.status.armed

    @property
    def mode(self) -> str | None:
        """Mode name from the last HEARTBEAT (None before the first)."""
        return None if self.status is None else self.status.mode


#: Names of the parts a caller can stream (:meth:`Vehicle.stream`).
PARTS = ("status", "local_position", "global_position", "attitude", "landed", "battery",
         "health", "origin", "home", "status_text")


def _bit(present: int, healthy: int, bit: int) -> bool | None:
    return bool(healthy & bit) if present & bit else None


def _origin_from_home(home: Home) -> Origin:
    """Home's geodetic point moved back by its local offset gives the local frame's origin."""
    import pymap3d

    n, e, d = home.pos_ned_m
    lat, lon, alt = pymap3d.ned2geodetic(-n, -e, -d, home.lat_deg, home.lon_deg, home.alt_m)
    return Origin(lat_deg=float(lat), lon_deg=float(lon), alt_m=float(alt),
                  source="home_position", received_s=home.received_s, time_usec=home.time_usec)


#: A handler stores the parts one message updates into the vehicle's part dict (mutated in
#: place: the vehicle then builds one new frozen :class:`Telemetry` lazily, when read).
Update = Callable[[dict[str, Any], Any, float], None]


def _local(p: dict[str, Any], m: Any, now: float) -> None:
    p["local_position"] = LocalPosition((m.x, m.y, m.z), (m.vx, m.vy, m.vz), m.time_boot_ms, now)


def _global(p: dict[str, Any], m: Any, now: float) -> None:
    p["global_position"] = GlobalPosition(
        lat_deg=m.lat * 1e-7, lon_deg=m.lon * 1e-7, alt_amsl_m=m.alt * 1e-3,
        relative_alt_m=m.relative_alt * 1e-3,
        vel_ned_mps=(m.vx * 0.01, m.vy * 0.01, m.vz * 0.01),
        heading_deg=None if m.hdg == 65535 else m.hdg * 0.01,
        time_boot_ms=m.time_boot_ms, received_s=now)


def _attitude(p: dict[str, Any], m: Any, now: float) -> None:
    p["attitude"] = Attitude(m.roll, m.pitch, m.yaw, (m.rollspeed, m.pitchspeed, m.yawspeed),
                             m.time_boot_ms, now)


def _ext_state(p: dict[str, Any], m: Any, now: float) -> None:
    p["landed"] = Landed(state=LANDED_STATES.get(m.landed_state, "undefined"), received_s=now)


def _sys_status(p: dict[str, Any], m: Any, now: float) -> None:
    pr, e, h = (m.onboard_control_sensors_present, m.onboard_control_sensors_enabled,
                m.onboard_control_sensors_health)
    p["health"] = Health(
        present=pr, enabled=e, healthy=h,
        gyro_ok=_bit(pr, h, SENSOR_GYRO), accel_ok=_bit(pr, h, SENSOR_ACCEL),
        mag_ok=_bit(pr, h, SENSOR_MAG), gps_ok=_bit(pr, h, SENSOR_GPS),
        prearm_ok=_bit(pr, h, SENSOR_PREARM), load_pct=m.load * 0.1,
        drop_rate_comm_pct=m.drop_rate_comm * 0.01, received_s=now)
    p["battery"] = Battery(
        voltage_v=None if m.voltage_battery == 0xFFFF else m.voltage_battery * 1e-3,
        current_a=None if m.current_battery == -1 else m.current_battery * 0.01,
        remaining_pct=None if m.battery_remaining == -1 else float(m.battery_remaining),
        received_s=now)


def _gps_origin(p: dict[str, Any], m: Any, now: float) -> None:
    p["origin"] = Origin(
        lat_deg=m.latitude * 1e-7, lon_deg=m.longitude * 1e-7, alt_m=m.altitude * 1e-3,
        source="gps_global_origin", received_s=now, time_usec=getattr(m, "time_usec", None))


def _home(p: dict[str, Any], m: Any, now: float) -> None:
    local = (m.x, m.y, m.z)
    if not all(math.isfinite(v) for v in local):
        local = (0.0, 0.0, 0.0)
    home = Home(lat_deg=m.latitude * 1e-7, lon_deg=m.longitude * 1e-7, alt_m=m.altitude * 1e-3,
                pos_ned_m=local, received_s=now, time_usec=getattr(m, "time_usec", None))
    p["home"] = home
    origin = p.get("origin")
    if origin is None or origin.source == "home_position":
        p["origin"] = _origin_from_home(home)  # GPS_GLOBAL_ORIGIN, once heard, wins


def _text(p: dict[str, Any], m: Any, now: float) -> None:
    text = m.text if isinstance(m.text, str) else bytes(m.text).decode("utf-8", "replace")
    p["status_text"] = StatusText(severity=m.severity, text=text.rstrip("\x00"),
                                  received_s=now)


#: Message id -> (part names it updates, update function). HEARTBEAT is handled by the
#: vehicle because its mode decoding belongs to the autopilot adapter.
HANDLERS: dict[int, tuple[tuple[str, ...], Update]] = {
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: (("local_position",), _local),
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: (("global_position",), _global),
    mav.MAVLINK_MSG_ID_ATTITUDE: (("attitude",), _attitude),
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: (("landed",), _ext_state),
    mav.MAVLINK_MSG_ID_SYS_STATUS: (("health", "battery"), _sys_status),
    mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: (("origin",), _gps_origin),
    mav.MAVLINK_MSG_ID_HOME_POSITION: (("home", "origin"), _home),
    mav.MAVLINK_MSG_ID_STATUSTEXT: (("status_text",), _text),
}

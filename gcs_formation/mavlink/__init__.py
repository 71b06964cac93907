"""The ground station's MAVLink layer: links by URL, vehicles, telemetry, commands.

Knows MAVLink and nothing of formations. pymavlink stays inside this package; callers see
:class:`LinkSpec`, :class:`Link`, :class:`Vehicle`, the frozen telemetry dataclasses and the
errors of :mod:`gcs_formation.errors`. See docs/mavlink.md.
"""

from gcs_formation.mavlink.autopilots import (
    PX4,
    TYPE_MASK_ACCEL,
    TYPE_MASK_POS_VEL_ACCEL,
    TYPE_MASK_VEL_ACCEL,
    ArduPilot,
    Autopilot,
    type_mask,
)
from gcs_formation.mavlink.commands import CommandAck
from gcs_formation.mavlink.link import Link, LinkStats, SystemInfo
from gcs_formation.mavlink.telemetry import (
    PARTS,
    Attitude,
    Battery,
    GlobalPosition,
    Health,
    Home,
    Landed,
    LocalPosition,
    Origin,
    Status,
    StatusText,
    Telemetry,
)
from gcs_formation.mavlink.url import LinkSpec, parse_url
from gcs_formation.mavlink.vehicle import Vehicle, VehicleStats

__all__ = [
    "PARTS", "PX4", "TYPE_MASK_ACCEL", "TYPE_MASK_POS_VEL_ACCEL", "TYPE_MASK_VEL_ACCEL",
    "ArduPilot", "Attitude", "Autopilot", "Battery", "CommandAck", "GlobalPosition", "Health",
    "Home", "Landed", "Link", "LinkSpec", "LinkStats", "LocalPosition", "Origin", "Status",
    "StatusText", "SystemInfo", "Telemetry", "Vehicle", "VehicleStats", "parse_url",
    "type_mask",
]

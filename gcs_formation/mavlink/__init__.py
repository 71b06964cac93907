"""The ground station's MAVLink layer: links by URL, vehicles, telemetry, commands.

Owns everything MAVLink and nothing of formations: links (one per URL), their peers and
systems, one ``Vehicle`` per sysid with its telemetry and commands, the PX4/ArduPilot
adapters, signing, the .tlog flight log and the many-vehicle fast path. It may import only
``gcs_formation.errors``, numpy and pymavlink (which stays inside: callers see
:class:`LinkSpec`, :class:`Link`, :class:`Vehicle`, the frozen telemetry dataclasses and the
errors). Its modules, from the top down: ``vehicle`` (telemetry half of ``Vehicle``) built on
``vehicle_commands`` (commands, parameters, setpoints) and ``streams`` (queues, liveness);
``autopilots`` (the adapters; a ``FlownVehicle`` protocol, not the vehicle); ``batch`` (a
fleet's positions, status and setpoints as arrays) over ``sinks``; ``link`` built on
``receive`` (decode, dispatch, routes) and ``transports`` (UDP, TCP, serial), sharing the
records of ``peers``; ``codec`` (one peer's pymavlink codec and the C walk, ``_fastwalk.c``)
over ``fastframes`` (the fast path's message objects) and ``dialect`` (pymavlink's dialect,
enum names); ``commands`` (COMMAND_LONG / COMMAND_ACK), ``telemetry``, ``signing``, ``tlog``,
``url``, ``tasks``; and ``bench`` (its micro-benchmarks). See docs/mavlink.md.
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

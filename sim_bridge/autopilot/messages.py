"""The MAVLink vocabulary the personalities share: result codes, type_mask bits, landed
states, an accepted external setpoint, and the small parsers of command fields.

Imports pymavlink (through ``sim_bridge.codec``), numpy and the physics ``Command``; nothing
of the vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim_bridge.codec import mavlink
from sim_bridge.plant import Command

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
TEMP_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
FAILED = mavlink.MAV_RESULT_FAILED

# type_mask bits of SET_POSITION_TARGET_LOCAL_NED
POS_BITS = 0x007
VEL_BITS = 0x038
ACC_BITS = 0x1C0
FORCE_BIT = 0x200
YAW_BIT = 0x400

LANDED_ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
LANDED_IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR
LANDED_TAKEOFF = mavlink.MAV_LANDED_STATE_TAKEOFF
LANDED_LANDING = mavlink.MAV_LANDED_STATE_LANDING


@dataclass
class Setpoint:
    """An accepted external setpoint, NED; None for a group that was not given."""

    pos: np.ndarray | None
    vel: np.ndarray | None
    acc: np.ndarray | None
    type_mask: int
    received_s: float
    yaw_rad: float | None = None      # heading target when the yaw-ignore bit is clear
    _cmd: Any = None

    def command(self) -> Any:
        """The physics Command, built once per setpoint (construction validates it)."""
        if self._cmd is None:
            self._cmd = self._build()
        return self._cmd

    def _build(self) -> Any:
        p, v, a = self.pos, self.vel, self.acc
        kw = {"yaw_rad": self.yaw_rad} if self.yaw_rad is not None else {}
        if p is not None and (v is not None or a is not None):
            return Command(kind="pos_vel_accel", pos_ned_m=p,
                           vel_ned_mps=v if v is not None else np.zeros(3),
                           acc_ned_mps2=a if a is not None else np.zeros(3), **kw)
        if p is not None:
            return Command(kind="pos", pos_ned_m=p, **kw)
        if v is not None and a is not None:
            return Command(kind="vel_accel", vel_ned_mps=v, acc_ned_mps2=a, **kw)
        if v is not None:
            return Command(kind="vel", vel_ned_mps=v, **kw)
        if a is not None:
            return Command(kind="accel", acc_ned_mps2=a, **kw)
        return None


def firmware_version(major: int, minor: int, patch: int) -> int:
    """AUTOPILOT_VERSION.flight_sw_version: major.minor.patch and an official release type."""
    return (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL


def setpoint_yaw(msg: Any) -> float | None:
    """The yaw target of a SET_POSITION_TARGET_LOCAL_NED, or None (ignored or not finite)."""
    if msg.type_mask & YAW_BIT or not math.isfinite(msg.yaw):
        return None
    return float(msg.yaw)



def pint(x: float) -> int:
    """A command parameter as an int; NaN/inf (MAVSDK's "unused") become 0."""
    return int(x) if isinstance(x, (int, float)) and math.isfinite(x) else 0


def param_name(raw: Any) -> str:
    """A PARAM_* message's param_id (bytes or str, NUL-padded) as a plain name."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).rstrip("\x00")

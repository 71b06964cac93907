"""The periodic telemetry frames, packed with ``struct`` instead of a pymavlink message object.

At the rates a station asks for (LOCAL_POSITION_NED at 50 Hz, HEARTBEAT at 10 Hz for each of
hundreds of vehicles) building a pymavlink message per frame (constructor, attribute bag,
``pack``) was the emulator's largest cost. Each function here returns the payload in wire order
from the same values the vehicle's pymavlink builder uses (``Vehicle._local_position_ned`` etc.
stay the reference); :func:`sim_bridge.codec.encode_payload` frames it. The bytes are
pymavlink's (tests/test_emulator_telemetry.py compares them, signed and unsigned).

Wire layouts and CRC extras come from pymavlink's generated classes, so a dialect update that
changed a message would change them here too.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from sim_bridge.clock import SimClock
from sim_bridge.codec import mavlink as M


class Modes(Protocol):
    """The personality's side of these frames (``sim_bridge.autopilot.base.Autopilot``)."""

    mav_autopilot: int

    def custom_mode(self) -> int: ...

    def base_mode(self) -> int: ...

    def system_status(self) -> int: ...

    def landed_state(self) -> int: ...


class Source(Protocol):
    """What the frames are built from: ``sim_bridge.vehicle.Vehicle`` satisfies it (this module
    names only these values, so the vehicle imports it without a loop)."""

    clock: SimClock
    battery_pct: float

    @property
    def autopilot(self) -> Modes: ...

    @property
    def est_pos(self) -> list[float]: ...

    @property
    def est_vel(self) -> list[float]: ...

    def sensor_bits(self) -> tuple[int, int]: ...

    def battery_mv(self) -> int: ...


_LPN = M.MAVLink_local_position_ned_message
_HB = M.MAVLink_heartbeat_message
_SYS = M.MAVLink_sys_status_message
_EXT = M.MAVLink_extended_sys_state_message
_lpn_pack = _LPN.unpacker.pack
_hb_pack = _HB.unpacker.pack
_sys_pack = _SYS.unpacker.pack
_ext_pack = _EXT.unpacker.pack
assert _LPN.ordered_fieldnames == ["time_boot_ms", "x", "y", "z", "vx", "vy", "vz"]
assert _HB.ordered_fieldnames == ["custom_mode", "type", "autopilot", "base_mode",
                                  "system_status", "mavlink_version"]
assert _SYS.ordered_fieldnames[:13] == [
    "onboard_control_sensors_present", "onboard_control_sensors_enabled",
    "onboard_control_sensors_health", "load", "voltage_battery", "current_battery",
    "drop_rate_comm", "errors_comm", "errors_count1", "errors_count2", "errors_count3",
    "errors_count4", "battery_remaining"]
_SYS_TAIL = (0,) * (len(_SYS.ordered_fieldnames) - 13)   # the MAVLink 2 extension fields
assert _EXT.ordered_fieldnames == ["vtol_state", "landed_state"]


def local_position_ned(v: Source) -> bytes:
    p, vel = v.est_pos, v.est_vel
    return _lpn_pack(int(v.clock.now() * 1000) & 0xFFFFFFFF, p[0], p[1], p[2],
                     vel[0], vel[1], vel[2])


def heartbeat(v: Source) -> bytes:
    ap = v.autopilot
    return _hb_pack(ap.custom_mode(), M.MAV_TYPE_QUADROTOR, ap.mav_autopilot, ap.base_mode(),
                    ap.system_status(), 3)


def sys_status(v: Source) -> bytes:
    present, health = v.sensor_bits()
    return _sys_pack(present, present, health, 200, v.battery_mv(), 500, 0, 0, 0, 0, 0, 0,
                     round(v.battery_pct), *_SYS_TAIL)


def extended_sys_state(v: Source) -> bytes:
    return _ext_pack(M.MAV_VTOL_STATE_UNDEFINED, v.autopilot.landed_state())


#: msgid -> (crc_extra, payload builder): the messages sent without a pymavlink object.
FAST: dict[int, tuple[int, Callable[[Source], bytes]]] = {
    _LPN.id: (_LPN.crc_extra, local_position_ned),
    _HB.id: (_HB.crc_extra, heartbeat),
    _SYS.id: (_SYS.crc_extra, sys_status),
    _EXT.id: (_EXT.crc_extra, extended_sys_state),
}

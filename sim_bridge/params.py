"""The parameter service: an ordered table of name -> value, typed as the autopilot types it.

PX4 sends integer parameters "bytewise" (the int32 bits reinterpreted as the float field);
ArduPilot casts them to float. MAVSDK and QGC decode each way by autopilot, so the emulator
does the same. Only parameters the emulator actually uses (or clients read) are listed.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass

from sim_bridge.codec import mavlink

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32
INT8 = mavlink.MAV_PARAM_TYPE_INT8
INT16 = mavlink.MAV_PARAM_TYPE_INT16


@dataclass
class Param:
    name: str
    value: float
    ptype: int


# name, default, type. Units as the autopilot documents them.
PX4_DEFAULTS: list[tuple[str, float, int]] = [
    ("MAV_SYS_ID", 1, INT32),
    ("MAV_COMP_ID", 1, INT32),
    ("MIS_TAKEOFF_ALT", 2.5, REAL32),        # m above home
    ("COM_OF_LOSS_T", 1.0, REAL32),          # s without setpoints before the offboard failsafe
    ("COM_OBL_RC_ACT", 0, INT32),            # offboard loss: 3 RTL, 4 Land, 6/7 disarm, else Hold
    ("COM_DISARM_LAND", 2.0, REAL32),        # s on the ground after landing before disarm
    ("COM_DISARM_PRFLT", 10.0, REAL32),      # s armed on the ground without takeoff
    ("COM_DL_LOSS_T", 10, INT32),            # s without GCS heartbeat before NAV_DLL_ACT
    ("NAV_DLL_ACT", 0, INT32),               # 0 off, 1 hold, 2 hold, 3 RTL, 4 land
    ("COM_ARM_WO_GPS", 1, INT32),
    ("MPC_TKO_SPEED", 1.5, REAL32),          # m/s takeoff climb
    ("MPC_LAND_SPEED", 0.7, REAL32),         # m/s final descent
    ("MPC_XY_CRUISE", 5.0, REAL32),          # m/s RTL horizontal
    ("MPC_Z_VEL_MAX_UP", 3.0, REAL32),
    ("MPC_Z_VEL_MAX_DN", 1.0, REAL32),
    # Position / velocity loop gains: the PX4 personality flies with these (its model's
    # pos_p_xy/z, vel_p/i/d_xy/z; the values here are PX4's defaults, and the calibrated
    # model's own values replace them at boot, see PX4.__init__).
    ("MPC_XY_P", 0.95, REAL32),              # 1/s
    ("MPC_XY_VEL_P_ACC", 1.8, REAL32),       # 1/s
    ("MPC_XY_VEL_I_ACC", 0.4, REAL32),       # 1/s^2
    ("MPC_XY_VEL_D_ACC", 0.2, REAL32),       # 1
    ("MPC_Z_P", 1.0, REAL32),                # 1/s
    ("MPC_Z_VEL_P_ACC", 4.0, REAL32),        # 1/s
    ("MPC_Z_VEL_I_ACC", 2.0, REAL32),        # 1/s^2
    ("MPC_Z_VEL_D_ACC", 0.0, REAL32),        # 1
    ("RTL_RETURN_ALT", 60.0, REAL32),        # m above home
    ("RTL_DESCEND_ALT", 30.0, REAL32),
    ("RTL_LAND_DELAY", 0.0, REAL32),
    ("SYS_AUTOSTART", 10040, INT32),
    ("BAT1_N_CELLS", 4, INT32),
]

APM_DEFAULTS: list[tuple[str, float, int]] = [
    ("SYSID_THISMAV", 1, INT16),
    ("SYSID_MYGCS", 255, INT16),
    ("MAV_GCS_SYSID", 255, INT16),
    ("GUID_TIMEOUT", 3.0, REAL32),           # s without a vel/accel target before braking
    ("GUID_OPTIONS", 0, INT32),
    ("FS_GCS_ENABLE", 0, INT8),              # 0 off, 1 RTL, 5 LAND
    ("FS_GCS_TIMEOUT", 5.0, REAL32),         # s
    ("DISARM_DELAY", 10, INT8),              # s landed before auto-disarm (0 = never)
    ("PILOT_SPEED_UP", 250, INT16),          # cm/s
    ("WPNAV_SPEED", 1000, REAL32),           # cm/s
    # cm/s^2, GUIDED's shaper limit; stations read it (the personality's shaper keeps its
    # fitted shape_accel_xy_mps2, 2.48 m/s^2, whatever is set here)
    ("WPNAV_ACCEL", 250, REAL32),
    ("WPNAV_SPEED_UP", 250, REAL32),         # cm/s (guided takeoff climb)
    ("WPNAV_SPEED_DN", 150, REAL32),         # cm/s
    ("LAND_SPEED", 50, INT16),               # cm/s final descent
    ("LAND_ALT_LOW", 1000, INT16),           # cm, switch to LAND_SPEED below
    ("RTL_ALT", 1500, INT16),                # cm
    ("RTL_ALT_FINAL", 0, INT16),
    ("RTL_LOIT_TIME", 5000, INT32),          # ms
    ("FRAME_CLASS", 1, INT8),
    ("FRAME_TYPE", 0, INT8),
    ("ARMING_CHECK", 1, INT32),
    ("SR0_POSITION", 0, INT16),
]


class ParamStore:
    """Parameters of one vehicle, in a stable order (the index of PARAM_VALUE)."""

    def __init__(self, defaults: list[tuple[str, float, int]], *, bytewise: bool) -> None:
        self._params: dict[str, Param] = {n: Param(n, float(v), t) for n, v, t in defaults}
        self._order = list(self._params)
        self.bytewise = bytewise

    def __len__(self) -> int:
        return len(self._order)

    def __iter__(self) -> Iterator[Param]:
        return (self._params[n] for n in self._order)

    def __contains__(self, name: str) -> bool:
        return name in self._params

    def get(self, name: str) -> float:
        return self._params[name].value

    def set(self, name: str, value: float) -> None:
        """Set from our own code (not the wire): keeps the type, integers rounded."""
        p = self._params[name]
        p.value = float(round(value)) if p.ptype != REAL32 else float(value)

    def index(self, name: str) -> int:
        return self._order.index(name)

    def by_index(self, i: int) -> Param | None:
        return self._params[self._order[i]] if 0 <= i < len(self._order) else None

    def lookup(self, name: str) -> Param | None:
        return self._params.get(name)

    def wire_value(self, p: Param) -> float:
        """The float that goes into PARAM_VALUE.param_value."""
        if p.ptype == REAL32 or not self.bytewise:
            return p.value
        return struct.unpack("<f", struct.pack("<i", int(p.value)))[0]

    def from_wire(self, p: Param, wire: float, wire_type: int) -> float | None:
        """Decode a PARAM_SET value for ``p``; None if it is not a valid value."""
        if p.ptype == REAL32:
            return wire if math.isfinite(wire) else None
        if self.bytewise and wire_type != REAL32:
            return float(struct.unpack("<i", struct.pack("<f", wire))[0])
        if not math.isfinite(wire):
            return None
        return float(round(wire))

    def value_message(self, p: Param) -> mavlink.MAVLink_param_value_message:
        return mavlink.MAVLink_param_value_message(
            p.name.encode(), self.wire_value(p), p.ptype, len(self._order), self.index(p.name))

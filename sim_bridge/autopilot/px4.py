"""The PX4 personality (PX4 v1.14+ behaviour as seen over MAVLink).

Rules (from PX4 mavlink_receiver.cpp and commander, shared/DESIGN.md):
* custom_mode = main_mode << 16 | sub_mode << 24; DO_SET_MODE takes param1 = 1, param2 = main,
  param3 = sub as small integers; an unknown main mode is a silent no-op acked ACCEPTED.
  Refusals are TEMPORARILY_REJECTED.
* Commands only for our own sysid and compid 1 (or 0): anything else is ignored without an ack.
* Every well-formed SET_POSITION_TARGET_LOCAL_NED is proof of life for OFFBOARD (in any mode);
  it reaches the controller only in OFFBOARD. The FORCE bit or a non-finite used field drops
  the message. The switch to OFFBOARD needs a setpoint in the last 0.5 s; after COM_OF_LOSS_T
  without one, PX4 leaves OFFBOARD: COM_OBL_RC_ACT 3 -> RTL, 4 -> Land, 6/7 -> disarm (only on
  the ground; else Land), anything else -> Hold (AUTO.LOITER; PX4's "position mode" needs RC).
* NAV_TAKEOFF -> AUTO.TAKEOFF to MIS_TAKEOFF_ALT above home, or to param7 (AMSL) if that is
  higher, then AUTO.LOITER. Auto-disarm COM_DISARM_LAND s after touchdown and
  COM_DISARM_PRFLT s after arming without taking off.
* Optional data-link-loss failsafe: NAV_DLL_ACT (1/2 hold, 3 RTL, 4 land) once a GCS has been
  seen and its heartbeat is older than COM_DL_LOSS_T.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from sim_bridge.autopilot.base import Autopilot
from sim_bridge.autopilot.host import Host, Sender
from sim_bridge.autopilot.messages import (
    ACCEPTED,
    FORCE_BIT,
    TEMP_REJECTED,
    UNSUPPORTED,
    Setpoint,
    firmware_version,
    pint,
    setpoint_yaw,
)
from sim_bridge.codec import mavlink
from sim_bridge.params import PX4_DEFAULTS

MANUAL, ALTCTL, POSCTL, AUTO, ACRO, OFFBOARD, STABILIZED = 1, 2, 3, 4, 5, 6, 7
READY, TAKEOFF, LOITER, MISSION, RTL, LAND = 1, 2, 3, 4, 5, 6
OFFBOARD_SIGNAL_S = 0.5
#: mc_pos_control's gains and the response model's fields that fly them (the vertical ones
#: too: a flight file's PX4 with MPC_Z_P / MPC_Z_VEL_P_ACC set climbs on them).
GAIN_PARAMS = {"MPC_XY_P": "pos_p_xy", "MPC_XY_VEL_P_ACC": "vel_p_xy",
               "MPC_XY_VEL_I_ACC": "vel_i_xy", "MPC_XY_VEL_D_ACC": "vel_d_xy",
               "MPC_Z_P": "pos_p_z", "MPC_Z_VEL_P_ACC": "vel_p_z",
               "MPC_Z_VEL_I_ACC": "vel_i_z", "MPC_Z_VEL_D_ACC": "vel_d_z"}

# PX4 "onboard" link defaults (mavlink_main.cpp, MAVLINK_MODE_ONBOARD), Hz.
PX4_ONBOARD_RATES_HZ = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 1.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 10.0,   # "unlimited" = at the GPS rate
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
}



class PX4(Autopilot):
    name = "px4"
    mav_autopilot = mavlink.MAV_AUTOPILOT_PX4
    param_defaults = PX4_DEFAULTS
    bytewise_params = True
    sysid_param = "MAV_SYS_ID"
    arm_refused_result = TEMP_REJECTED
    mode_refused_result = TEMP_REJECTED
    flight_sw_version = firmware_version(1, 14, 0)
    capabilities = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)

    def __init__(self, vehicle: Host, *, ready_after_s: float) -> None:
        super().__init__(vehicle, ready_after_s=ready_after_s)
        self.main_mode = AUTO
        self.sub_mode = LOITER
        self.gcs_seen = False
        # The table reports the gains the model flies; boot values (fleet `params`, like
        # PX4_PARAM_<NAME>) and PARAM_SET then change the model, as they change PX4's loop.
        model = vehicle.plant.model
        for name, fld in GAIN_PARAMS.items():
            if name not in self.boot_params:
                self.params.set(name, getattr(model, fld))
        self._apply_gains()

    def _apply_gains(self) -> None:
        plant = self.v.plant
        plant.model = dataclasses.replace(
            plant.model, **{fld: self.params.get(n) for n, fld in GAIN_PARAMS.items()})

    def on_param_set(self, msg: Any, src: Sender) -> None:
        super().on_param_set(msg, src)
        self._apply_gains()

    # ------------------------------------------------------------ identity
    def custom_mode(self) -> int:
        return (self.main_mode << 16) | ((self.sub_mode if self.main_mode == AUTO else 0) << 24)

    def base_mode(self) -> int:
        m = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            m |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.main_mode in (AUTO, OFFBOARD):
            m |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED \
                | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif self.main_mode in (POSCTL, ALTCTL):
            m |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | \
                mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        return m

    def system_status(self) -> int:
        if self.failsafe:
            return mavlink.MAV_STATE_CRITICAL
        return mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY

    def default_interval(self, msgid: int) -> float | None:
        hz = PX4_ONBOARD_RATES_HZ.get(msgid)
        return 1.0 / hz if hz else None

    def default_streams(self) -> dict[int, float]:
        return {k: 1.0 / hz for k, hz in PX4_ONBOARD_RATES_HZ.items()}

    def targets_me(self, target_system: int, target_component: int, *, command: int = -1) -> bool:
        if command in (mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                       mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION):
            return target_system in (0, self.v.sysid)
        return target_system == self.v.sysid and target_component in (
            0, mavlink.MAV_COMP_ID_AUTOPILOT1)

    def gcs_heartbeat(self, src: Sender) -> None:
        self.last_gcs_heartbeat_s = self.now()
        self.gcs_seen = True

    # ------------------------------------------------------------ modes
    def set_nav(self, main: int, sub: int = 0) -> None:
        """Enter a mode and start its behaviour."""
        self.main_mode, self.sub_mode = main, sub
        self.failsafe = ""
        if main == OFFBOARD:
            self.behaviour = "setpoint"
            self.hold_pos = self.v.plant.believed_pos_ned_m()
        elif main == AUTO and sub == TAKEOFF:
            self.start_takeoff(self.takeoff_height())
        elif main == AUTO and sub == LAND:
            self.start_land()
        elif main == AUTO and sub == RTL:
            self.start_rtl()
        else:
            self.start_hold()

    def in_setpoint_mode(self) -> bool:
        return self.main_mode == OFFBOARD

    def leave_setpoint_mode(self) -> None:
        self.statustext(mavlink.MAV_SEVERITY_WARNING, "Switched to Hold by the mode switch")
        self.setpoint = None
        self.set_nav(AUTO, LOITER)

    def offboard_signal(self) -> bool:
        return self.now() - self.last_setpoint_s <= OFFBOARD_SIGNAL_S

    def request_mode(self, main: int, sub: int) -> int:
        if main == OFFBOARD:
            if not self.offboard_signal():
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL,
                                "Switching to Offboard is currently not available")
                return TEMP_REJECTED
        elif main == AUTO:
            if sub not in (READY, TAKEOFF, LOITER, MISSION, RTL, LAND):
                return TEMP_REJECTED
            if sub == MISSION:
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Mission rejected: no mission")
                return TEMP_REJECTED
            if sub == READY:
                sub = LOITER
            if not self.is_ready():
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL,
                                "Switching to mode is currently not available")
                return TEMP_REJECTED
        elif main in (POSCTL, ALTCTL):
            pass
        elif main in (MANUAL, ACRO, STABILIZED):
            if self.armed and not self.on_ground():
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "No RC: manual mode refused")
                return TEMP_REJECTED
        else:
            return ACCEPTED  # unknown main mode: PX4 ignores it but acks (DESIGN.md)
        if (main, sub if main == AUTO else 0) != (self.main_mode,
                                                  self.sub_mode if self.main_mode == AUTO else 0):
            self.set_nav(main, sub)
        return ACCEPTED

    def cmd_set_mode(self, p: tuple, src: Sender) -> int:
        if not (pint(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return UNSUPPORTED
        if not (math.isfinite(p[1]) and math.isfinite(p[2])):
            return ACCEPTED
        return self.request_mode(pint(p[1]), pint(p[2]))

    def pers_set_mode_msg(self, base_mode: int, custom_mode: int, src: Sender) -> None:
        self.request_mode((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)

    # ------------------------------------------------------------ arming / commands
    def arm_refusal(self, *, forced: bool) -> str | None:
        if forced:
            return None
        if not self.is_ready():
            return "Arming denied: Preflight Fail: EKF not ready"
        if self.main_mode in (MANUAL, ACRO, STABILIZED, ALTCTL, POSCTL):
            return "Arming denied: manual control lost"
        if self.main_mode == OFFBOARD and not self.offboard_signal():
            # PX4 SIH, measured: left in OFFBOARD by a landing, with no setpoint stream, it
            # refuses TEMPORARILY_REJECTED with this text until the mode is changed.
            return "Arming denied: Resolve system health failures first"
        return None

    def armed_text(self) -> str:
        return "Armed by external command"

    def takeoff_height(self, param7: float = math.nan) -> float:
        h = self.params.get("MIS_TAKEOFF_ALT")
        if math.isfinite(param7):
            h = max(h, param7 - self.v.home.alt_m)
        return h

    def cmd_takeoff(self, p: tuple, src: Sender) -> int:
        if not self.is_ready():
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Takeoff denied: no position")
            return TEMP_REJECTED
        self.main_mode, self.sub_mode = AUTO, TAKEOFF
        self.failsafe = ""
        self.start_takeoff(self.takeoff_height(p[6]))
        return ACCEPTED

    def cmd_land(self, p: tuple, src: Sender) -> int:
        return self.request_mode(AUTO, LAND)

    def cmd_rtl(self, p: tuple, src: Sender) -> int:
        return self.request_mode(AUTO, RTL)

    def pers_command(self, cmd: int, p: tuple, src: Sender) -> int | None:
        if cmd == mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION:
            return UNSUPPORTED
        return UNSUPPORTED

    def on_takeoff_done(self) -> None:
        self.main_mode, self.sub_mode = AUTO, LOITER
        self.start_hold()

    def on_armed(self) -> None:
        if self.main_mode == AUTO and self.sub_mode == TAKEOFF:
            self.start_takeoff(self.takeoff_alt_m or self.takeoff_height())
        elif self.main_mode == OFFBOARD:
            self.behaviour = "setpoint"
        elif self.main_mode == AUTO and self.sub_mode == LAND:
            self.start_land()
        else:
            self.start_hold()

    def on_disarmed(self) -> None:
        if self.main_mode == AUTO and self.sub_mode in (TAKEOFF, LAND, RTL):
            self.main_mode, self.sub_mode = AUTO, LOITER

    def on_landed(self) -> None:
        pass  # COM_DISARM_LAND runs in auto_disarm

    def auto_disarm(self, now: float) -> None:
        if self.landed_at_s is not None and self.on_ground():
            t = self.params.get("COM_DISARM_LAND")
            if t > 0 and now - self.landed_at_s >= t:
                self.disarm("auto disarm on land")
                return
        if not self.airborne_since_arm and self.on_ground() and self.behaviour != "takeoff":
            t = self.params.get("COM_DISARM_PRFLT")
            if t > 0 and now - self.armed_at_s >= t:
                self.disarm("auto preflight disarming")

    # ------------------------------------------------------------ speeds
    def takeoff_speed(self) -> float:
        return self.params.get("MPC_TKO_SPEED")

    def land_speed(self, height_m: float) -> float:
        return self.params.get("MPC_LAND_SPEED") if height_m < 5.0 else \
            self.params.get("MPC_Z_VEL_MAX_DN")

    def cruise_speed(self) -> float:
        return self.params.get("MPC_XY_CRUISE")

    def rtl_height(self) -> float:
        return self.params.get("RTL_RETURN_ALT")

    # ------------------------------------------------------------ setpoints
    def pers_setpoint(self, msg: Any, src: Sender) -> None:
        stats = self.v.stats
        if msg.target_system != self.v.sysid and msg.target_system != 0:
            stats.reject("other_sysid")
            return
        if msg.target_component not in (0, mavlink.MAV_COMP_ID_AUTOPILOT1):
            stats.setpoints_ignored += 1   # PX4 checks the component too
            return
        if msg.type_mask & FORCE_BIT or msg.coordinate_frame not in (
                mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED,
                mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
            stats.setpoints_ignored += 1
            return
        pos, vel, acc = self.groups(msg)
        if all(g is None for g in (pos, vel, acc)):
            stats.setpoints_ignored += 1
            return
        for g in (pos, vel, acc):
            if not self.finite(g):
                stats.reject("invalid_setpoint")
                return
        now = self.now()
        self.last_setpoint_s = now
        if self.main_mode != OFFBOARD:
            stats.setpoints_ignored += 1
            return
        self.setpoint = Setpoint(pos, vel, acc, msg.type_mask, now, setpoint_yaw(msg))
        stats.setpoints_applied += 1

    def pers_update(self, now: float) -> None:
        if self.main_mode == OFFBOARD and now - self.last_setpoint_s > self.params.get(
                "COM_OF_LOSS_T"):
            self.offboard_lost()
        if self.last_gcs_heartbeat_s is None:
            return
        lost = now - self.last_gcs_heartbeat_s > self.params.get("COM_DL_LOSS_T")
        if self.armed and self.gcs_seen and lost and self.failsafe != "datalink":
            dll = int(self.params.get("NAV_DLL_ACT"))
            if dll:
                # Also escalates an offboard-loss hold (PX4 runs the datalink action on top).
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe activated: no datalink")
                self._failsafe_action({1: 5, 2: 5, 3: 3, 4: 4}.get(dll, 5), "datalink")
        elif self.failsafe == "datalink" and not lost:
            self.failsafe = ""   # link back: a later loss triggers again (mode is kept)

    def offboard_lost(self) -> None:
        self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe activated: no offboard")
        self.setpoint = None
        self._failsafe_action(int(self.params.get("COM_OBL_RC_ACT")), "offboard")

    def _failsafe_action(self, action: int, why: str) -> None:
        if action == 3:
            self.set_nav(AUTO, RTL)
        elif action == 4:
            self.set_nav(AUTO, LAND)
        elif action in (6, 7) and self.on_ground():
            self.set_nav(AUTO, LOITER)
            if self.armed:
                self.disarm("failsafe")
        elif action in (6, 7):
            self.set_nav(AUTO, LAND)
        else:
            self.set_nav(AUTO, LOITER)
        self.failsafe = why

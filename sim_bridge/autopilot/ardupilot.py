"""The ArduPilot Copter personality (Copter 4.x behaviour as seen over MAVLink).

Rules (ArduCopter GCS_MAVLink_Copter.cpp, mode_guided.cpp, shared/DESIGN.md):
* custom_mode is the mode number (STABILIZE 0, ALT_HOLD 2, AUTO 3, GUIDED 4, LOITER 5, RTL 6,
  LAND 9, POSHOLD 16, BRAKE 17). DO_SET_MODE param1 & 1, param2 = number; SET_MODE (id 11)
  carries the number in custom_mode. Refusals are FAILED. Modes that need a position (GUIDED,
  LOITER, RTL, AUTO, POSHOLD, BRAKE) are refused before the EKF is ready.
* Streams nothing but HEARTBEAT until asked (SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM).
* Arming: FAILED + "PreArm: ..." before the EKF is ready, or in a mode that cannot arm.
* SET_POSITION_TARGET_LOCAL_NED is used only in GUIDED and silently ignored otherwise (no ack).
  A group (pos, vel, acc) is ignored if any of its three bits is set. Valid: pos+vel(+acc),
  vel(+acc), acc, pos. Anything else (pos+acc without vel, nothing), the FORCE bit or a NaN
  in a used group stops the vehicle (holds where it is), staying in GUIDED.
* A velocity/acceleration target older than GUID_TIMEOUT is zeroed: the vehicle brakes to a
  hover and stays in GUIDED. Setpoints never take the vehicle off the ground: take off with
  NAV_TAKEOFF (GUIDED, armed, landed; param7 = height above home in m); any setpoint during
  the climb ends the takeoff.
* LAND disarms about 1 s after touchdown; DISARM_DELAY s landed while armed elsewhere disarms.
* Optional GCS failsafe (FS_GCS_ENABLE 1 -> RTL, 5 -> LAND; on the ground -> disarm) after
  FS_GCS_TIMEOUT s without a HEARTBEAT from sysid MAV_GCS_SYSID (255), once one was seen.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sim_bridge.autopilot.base import Autopilot
from sim_bridge.autopilot.host import Host, Sender
from sim_bridge.autopilot.messages import (
    ACCEPTED,
    FAILED,
    FORCE_BIT,
    UNSUPPORTED,
    Setpoint,
    firmware_version,
    pint,
    setpoint_yaw,
)
from sim_bridge.codec import mavlink
from sim_bridge.params import APM_DEFAULTS
from sim_bridge.plant import IDLE, Command

STABILIZE, ACRO, ALT_HOLD, AUTO, GUIDED, LOITER, RTL, CIRCLE = 0, 1, 2, 3, 4, 5, 6, 7
LAND, POSHOLD, BRAKE, SMART_RTL = 9, 16, 17, 21
KNOWN_MODES = {STABILIZE, ACRO, ALT_HOLD, AUTO, GUIDED, LOITER, RTL, CIRCLE, LAND, POSHOLD,
               BRAKE, SMART_RTL}
NEEDS_POSITION = {AUTO, GUIDED, LOITER, RTL, CIRCLE, POSHOLD, BRAKE, SMART_RTL}
ARMABLE_MODES = {STABILIZE, ACRO, ALT_HOLD, GUIDED, LOITER, POSHOLD}
POSITION_MODES = {AUTO, GUIDED, LOITER, RTL, CIRCLE, POSHOLD, BRAKE, SMART_RTL}
M = mavlink
# ArduPilot stream groups (REQUEST_DATA_STREAM) -> message ids we can send.
STREAM_GROUPS = {
    M.MAV_DATA_STREAM_EXTENDED_STATUS: (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT,
                                        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                                        M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED),
    M.MAV_DATA_STREAM_POSITION: (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                 M.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE,),
    M.MAV_DATA_STREAM_EXTRA2: (M.MAVLINK_MSG_ID_VFR_HUD,),
    M.MAV_DATA_STREAM_EXTRA3: (M.MAVLINK_MSG_ID_BATTERY_STATUS, M.MAVLINK_MSG_ID_SYSTEM_TIME,
                               M.MAVLINK_MSG_ID_EKF_STATUS_REPORT),
}
LAND_DISARM_DELAY_S = 1.0



class ArduPilot(Autopilot):
    name = "ardupilot"
    mav_autopilot = M.MAV_AUTOPILOT_ARDUPILOTMEGA
    param_defaults = APM_DEFAULTS
    bytewise_params = False
    sysid_param = "SYSID_THISMAV"
    arm_refused_result = FAILED
    mode_refused_result = FAILED
    flight_sw_version = firmware_version(4, 5, 7)
    capabilities = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                    | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                    | M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
                    | M.MAV_PROTOCOL_CAPABILITY_COMPASS_CALIBRATION
                    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                    | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
                    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)

    def __init__(self, vehicle: Host, *, ready_after_s: float) -> None:
        super().__init__(vehicle, ready_after_s=ready_after_s)
        self.mode = STABILIZE
        self.gcs_seen = False

    # ------------------------------------------------------------ identity
    def custom_mode(self) -> int:
        return self.mode

    def base_mode(self) -> int:
        m = (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
             | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if self.mode in POSITION_MODES:
            m |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            m |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return m

    def system_status(self) -> int:
        if self.failsafe:
            return M.MAV_STATE_CRITICAL
        return M.MAV_STATE_STANDBY if (self.on_ground() or not self.armed) else M.MAV_STATE_ACTIVE

    def default_interval(self, msgid: int) -> float | None:
        return 1.0 if msgid != M.MAVLINK_MSG_ID_ATTITUDE else 0.25

    def on_param_set(self, msg: Any, src: Sender) -> None:
        super().on_param_set(msg, src)
        # SYSID_MYGCS (Copter <= 4.6) and MAV_GCS_SYSID (4.7) name the same setting.
        name = msg.param_id.decode() if isinstance(msg.param_id, bytes) else str(msg.param_id)
        name = name.rstrip("\x00")
        if name in ("SYSID_MYGCS", "MAV_GCS_SYSID"):
            other = "MAV_GCS_SYSID" if name == "SYSID_MYGCS" else "SYSID_MYGCS"
            self.params.set(other, self.params.get(name))

    def gcs_heartbeat(self, src: Sender) -> None:
        if src.sysid == int(self.params.get("MAV_GCS_SYSID")):
            self.last_gcs_heartbeat_s = self.now()
            self.gcs_seen = True

    def on_ready(self) -> None:
        self.statustext(M.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS")
        self.statustext(M.MAV_SEVERITY_INFO, "EKF3 IMU0 origin set")
        self.v.send_now(M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        self.v.send_now(M.MAVLINK_MSG_ID_HOME_POSITION)

    # ------------------------------------------------------------ modes
    def set_flight_mode(self, mode: int) -> bool:
        """Enter ``mode`` if allowed; False (and a STATUSTEXT) when refused."""
        if mode not in KNOWN_MODES:
            return False
        if mode in NEEDS_POSITION and not self.is_ready():
            self.statustext(M.MAV_SEVERITY_WARNING, "Flight mode change failed")
            return False
        if mode == AUTO:
            self.statustext(M.MAV_SEVERITY_WARNING, "Mode change to AUTO failed: no mission")
            return False
        self.mode = mode
        self.failsafe = ""
        self.setpoint = None
        if mode == LAND:
            self.start_land()
        elif mode in (RTL, SMART_RTL):
            self.start_rtl()
        elif mode == GUIDED:
            # GUIDED starts holding where it is (pos_control_start); setpoints replace that.
            self.start_hold()
        else:
            self.start_hold()
        return True

    def in_setpoint_mode(self) -> bool:
        return self.mode == GUIDED

    def leave_setpoint_mode(self) -> None:
        self.statustext(M.MAV_SEVERITY_WARNING, "Mode switch: LOITER")
        self.set_flight_mode(LOITER)

    def cmd_set_mode(self, p: tuple, src: Sender) -> int:
        if not (pint(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return UNSUPPORTED
        mode = pint(p[1])
        if mode == self.mode:
            return ACCEPTED
        return ACCEPTED if self.set_flight_mode(mode) else FAILED

    def pers_set_mode_msg(self, base_mode: int, custom_mode: int, src: Sender) -> None:
        if custom_mode != self.mode:
            self.set_flight_mode(custom_mode)

    # ------------------------------------------------------------ arming / commands
    def arm_refusal(self, *, forced: bool) -> str | None:
        if forced:
            return None
        if not self.is_ready():
            return "PreArm: Need Position Estimate"
        if self.mode not in ARMABLE_MODES:
            return "Arm: Mode not armable"
        return None

    def armed_text(self) -> str:
        return "Arming motors"

    def disarm_in_air_text(self) -> str:
        return "Disarm: not landed"

    def cmd_takeoff(self, p: tuple, src: Sender) -> int:
        alt = p[6]
        if (self.mode not in (GUIDED, LOITER, ALT_HOLD, POSHOLD) or not self.armed
                or not self.on_ground() or not (alt == alt) or alt <= 0):
            return FAILED
        self.setpoint = None
        self.start_takeoff(float(alt))
        return ACCEPTED

    def cmd_land(self, p: tuple, src: Sender) -> int:
        return ACCEPTED if (self.mode == LAND or self.set_flight_mode(LAND)) else FAILED

    def cmd_rtl(self, p: tuple, src: Sender) -> int:
        return ACCEPTED if (self.mode == RTL or self.set_flight_mode(RTL)) else FAILED

    def pers_command(self, cmd: int, p: tuple, src: Sender) -> int | None:
        if cmd == M.MAV_CMD_NAV_LOITER_UNLIM:
            return ACCEPTED if self.set_flight_mode(LOITER) else FAILED
        return UNSUPPORTED

    def on_takeoff_done(self) -> None:
        self.start_hold()

    def on_disarmed(self) -> None:
        # ArduPilot stays in its mode after a disarm (LAND stays LAND); only the failsafe ends.
        self.failsafe = ""

    def auto_disarm(self, now: float) -> None:
        if not self.on_ground() or self.behaviour == "takeoff":
            return
        if self.landed_at_s is not None and self.behaviour in ("land", "rtl"):
            if now - self.landed_at_s >= LAND_DISARM_DELAY_S:
                self.disarm("landed")
            return
        delay = self.params.get("DISARM_DELAY")
        since = self.landed_at_s if self.landed_at_s is not None else self.armed_at_s
        if delay > 0 and now - since >= delay:
            self.disarm("auto disarm")

    # ------------------------------------------------------------ speeds
    def takeoff_speed(self) -> float:
        return self.params.get("WPNAV_SPEED_UP") / 100.0

    def land_speed(self, height_m: float) -> float:
        if height_m > self.params.get("LAND_ALT_LOW") / 100.0:
            return self.params.get("WPNAV_SPEED_DN") / 100.0
        return self.params.get("LAND_SPEED") / 100.0

    def cruise_speed(self) -> float:
        return self.params.get("WPNAV_SPEED") / 100.0

    def rtl_height(self) -> float:
        return self.params.get("RTL_ALT") / 100.0

    # ------------------------------------------------------------ streams
    def on_request_data_stream(self, msg: Any, src: Sender) -> None:
        if msg.target_system not in (0, self.v.sysid):
            self.v.stats.reject("other_sysid")
            return
        groups = (list(STREAM_GROUPS) if msg.req_stream_id == M.MAV_DATA_STREAM_ALL
                  else [msg.req_stream_id])
        rate = msg.req_message_rate
        for g in groups:
            for msgid in STREAM_GROUPS.get(g, ()):
                if msg.start_stop == 0 or rate <= 0:
                    self.v.set_stream(msgid, None)
                else:
                    self.v.set_stream(msgid, 1.0 / rate)

    # ------------------------------------------------------------ setpoints
    def pers_setpoint(self, msg: Any, src: Sender) -> None:
        stats = self.v.stats
        if self.mode != GUIDED or not self.armed:
            stats.setpoints_ignored += 1
            return
        if msg.coordinate_frame not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED,
                                        M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED):
            stats.setpoints_ignored += 1
            return
        tm = msg.type_mask
        pos = None if tm & 0x007 else np.array([msg.x, msg.y, msg.z], float)
        vel = None if tm & 0x038 else np.array([msg.vx, msg.vy, msg.vz], float)
        acc = None if tm & 0x1C0 else np.array([msg.afx, msg.afy, msg.afz], float)
        finite = all(self.finite(g) for g in (pos, vel, acc))
        valid = (pos is not None and vel is not None) or (pos is None and vel is not None) or \
            (pos is None and vel is None and acc is not None) or \
            (pos is not None and vel is None and acc is None)
        now = self.now()
        if tm & FORCE_BIT or not finite or not valid:
            stats.reject("invalid_setpoint")
            self.stop_guided()
            return
        if pos is not None and vel is None:
            acc = None
        self.setpoint = Setpoint(pos, vel, acc, tm, now, setpoint_yaw(msg))
        self.last_setpoint_s = now
        if self.behaviour == "takeoff":
            self.statustext(M.MAV_SEVERITY_INFO, "Takeoff aborted by a guided target")
        self.behaviour = "setpoint"
        if self.on_ground():
            stats.setpoints_ignored += 1   # landed: GUIDED keeps the motors at ground idle
        else:
            stats.setpoints_applied += 1

    def stop_guided(self) -> None:
        """ArduPilot's guided ``init(true)``: hold at the current position, stay in GUIDED."""
        self.setpoint = None
        self.start_hold()

    def setpoint_command(self) -> Any:
        if self.on_ground():
            return IDLE   # no takeoff from setpoints
        sp = self.setpoint
        if sp is None:
            return Command(kind="pos", pos_ned_m=self.hold_pos)
        if sp.vel is not None or sp.acc is not None:
            if self.now() - sp.received_s > self.params.get("GUID_TIMEOUT"):
                if sp.pos is not None:
                    return Command(kind="pos", pos_ned_m=sp.pos)
                return Command(kind="vel", vel_ned_mps=np.zeros(3))
        return sp.command()

    # ------------------------------------------------------------ failsafes
    def pers_update(self, now: float) -> None:
        fs = int(self.params.get("FS_GCS_ENABLE"))
        if (fs and self.armed and self.gcs_seen and not self.failsafe
                and self.last_gcs_heartbeat_s is not None
                and now - self.last_gcs_heartbeat_s > self.params.get("FS_GCS_TIMEOUT")):
            self.statustext(M.MAV_SEVERITY_CRITICAL, "GCS Failsafe")
            if self.on_ground():
                self.disarm("GCS failsafe")
            elif fs == 5:
                self.set_flight_mode(LAND)
            else:
                self.set_flight_mode(RTL)
            self.failsafe = "gcs"
        if self.failsafe == "gcs" and self.last_gcs_heartbeat_s is not None and \
                now - self.last_gcs_heartbeat_s < 1.0:
            self.failsafe = ""

"""What PX4 and ArduPilot personalities share: arming, commands, parameters, services, streams.

A personality decides *what* the vehicle does (mode rules, result codes, setpoint rules); how
it flies each behaviour (hold, takeoff, land, RTL, setpoint) is ``flying.Flying``, the base of
:class:`Autopilot`. The vehicle it runs on is seen through ``host.Host``; the shared MAVLink
vocabulary (result codes, type_mask bits, ``Setpoint``) is in ``messages``.

All times are sim seconds; positions NED metres around the vehicle's own EKF origin (= home).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from sim_bridge.autopilot.flying import Flying
from sim_bridge.autopilot.host import Host, Sender
from sim_bridge.autopilot.messages import (
    ACC_BITS,
    ACCEPTED,
    LANDED_IN_AIR,
    LANDED_LANDING,
    LANDED_ON_GROUND,
    LANDED_TAKEOFF,
    POS_BITS,
    TEMP_REJECTED,
    UNSUPPORTED,
    VEL_BITS,
    Setpoint,
    param_name,
    pint,
)
from sim_bridge.codec import mavlink
from sim_bridge.params import ParamStore
from sim_bridge.plant import IDLE

log = logging.getLogger(__name__)


class Autopilot(Flying):
    """Base personality. Subclasses set the class attributes and the ``pers_*`` hooks."""

    name = "base"
    mav_autopilot = mavlink.MAV_AUTOPILOT_GENERIC
    param_defaults: ClassVar[list] = []
    bytewise_params = False
    sysid_param = "MAV_SYS_ID"
    arm_refused_result = TEMP_REJECTED
    mode_refused_result = TEMP_REJECTED
    flight_sw_version = 0
    capabilities = 0

    def __init__(self, vehicle: Host, *, ready_after_s: float) -> None:
        self.v = vehicle
        self.params = ParamStore(self.param_defaults, bytewise=self.bytewise_params)
        self.params.set(self.sysid_param, vehicle.sysid)
        # Values at boot (fleet `params`, like PX4_PARAM_<NAME>); fleet.py checked the names.
        self.boot_params = dict(getattr(vehicle.spec, "params", ()))
        for name, value in self.boot_params.items():
            self.params.set(name, value)
        self.ready_after_s = ready_after_s
        self.armed = False
        self.armed_at_s = 0.0
        self.airborne_since_arm = False
        self.landed_at_s: float | None = None
        self.behaviour = "idle"
        self.hold_pos = np.zeros(3)
        self.takeoff_alt_m = 0.0          # target height above home (positive up)
        self.rtl_phase = "climb"
        self.setpoint: Setpoint | None = None
        self.last_setpoint_s = -math.inf  # any well-formed setpoint (PX4 proof of life)
        self.last_gcs_heartbeat_s: float | None = None
        self.failsafe = ""
        self.target_for_report: Any = None
        self.ready_announced = False
        self._handlers: dict[str, Callable[[Any, Sender], None]] = {
            "HEARTBEAT": self.on_heartbeat,
            "COMMAND_LONG": self.on_command_long,
            "COMMAND_INT": self.on_command_int,
            "SET_MODE": self.on_set_mode_msg,
            "SET_POSITION_TARGET_LOCAL_NED": self.on_set_position_target,
            "PARAM_REQUEST_LIST": self.on_param_request_list,
            "PARAM_REQUEST_READ": self.on_param_request_read,
            "PARAM_SET": self.on_param_set,
            "REQUEST_DATA_STREAM": self.on_request_data_stream,
            "TIMESYNC": self.on_timesync,
            "PING": self.on_ping,
        }

    # ---------------------------------------------------------------- identity (overridden)
    def custom_mode(self) -> int:
        return 0

    def base_mode(self) -> int:
        m = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        return m | mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else m

    def system_status(self) -> int:
        return mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY

    def default_streams(self) -> dict[int, float]:
        """msgid -> interval (s) streamed from boot."""
        return {mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0}

    # ---------------------------------------------------------------- state queries
    def now(self) -> float:
        return self.v.clock.now()

    def is_ready(self) -> bool:
        """Boot and GPS/EKF warm-up done: armable, position valid."""
        return self.now() >= self.ready_after_s

    def landed_state(self) -> int:
        if self.on_ground():
            return LANDED_TAKEOFF if (self.armed and self.behaviour == "takeoff") \
                else LANDED_ON_GROUND
        if self.behaviour == "takeoff":
            return LANDED_TAKEOFF
        if self.behaviour == "land" or (self.behaviour == "rtl" and self.rtl_phase == "land"):
            return LANDED_LANDING
        return LANDED_IN_AIR

    # ---------------------------------------------------------------- messages in
    def handle(self, msg: Any, src: Sender) -> None:
        """Dispatch one accepted message; messages without a handler are ignored."""
        h = self._handlers.get(msg.get_type())
        if h is not None:
            h(msg, src)

    def targets_me(self, target_system: int, target_component: int, *, command: int = -1) -> bool:
        """Whether a message addressed to (system, component) is for this vehicle."""
        return (target_system in (0, self.v.sysid)
                and target_component in (0, mavlink.MAV_COMP_ID_AUTOPILOT1))

    def on_heartbeat(self, msg: Any, src: Sender) -> None:
        if msg.type == mavlink.MAV_TYPE_GCS:
            self.gcs_heartbeat(src)

    def gcs_heartbeat(self, src: Sender) -> None:
        self.last_gcs_heartbeat_s = self.now()

    def ack(self, src: Sender, command: int, result: int, progress: int = 0) -> None:
        self.v.send(mavlink.MAVLink_command_ack_message(
            command, result, progress, 0, src.sysid, src.compid))

    def statustext(self, severity: int, text: str) -> None:
        self.v.send(mavlink.MAVLink_statustext_message(severity, text[:50].encode(), 0, 0))

    def on_command_long(self, msg: Any, src: Sender) -> None:
        if not self.targets_me(msg.target_system, msg.target_component, command=msg.command):
            self.v.stats.reject("other_sysid")
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7)
        self.dispatch_command(msg.command, params, src)

    def on_command_int(self, msg: Any, src: Sender) -> None:
        if not self.targets_me(msg.target_system, msg.target_component, command=msg.command):
            self.v.stats.reject("other_sysid")
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7,
                  msg.z)
        self.dispatch_command(msg.command, params, src)

    def dispatch_command(self, cmd: int, p: tuple, src: Sender) -> None:
        C = mavlink
        if cmd == C.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self.cmd_arm(p, src)
        elif cmd == C.MAV_CMD_NAV_TAKEOFF:
            result = self.cmd_takeoff(p, src)
        elif cmd == C.MAV_CMD_NAV_LAND:
            result = self.cmd_land(p, src)
        elif cmd == C.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = self.cmd_rtl(p, src)
        elif cmd == C.MAV_CMD_DO_SET_MODE:
            result = self.cmd_set_mode(p, src)
        elif cmd == C.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self.cmd_set_message_interval(p)
        elif cmd == C.MAV_CMD_REQUEST_MESSAGE:
            result = self.cmd_request_message(p, src)
        elif cmd == C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.v.send_now(C.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            result = ACCEPTED
        else:
            result = self.pers_command(cmd, p, src)
        if result is not None:
            self.ack(src, cmd, result)

    # ---------------------------------------------------------------- commands
    def cmd_arm(self, p: tuple, src: Sender) -> int:
        if p[0] >= 0.5:
            if self.armed:
                return ACCEPTED
            reason = self.arm_refusal(forced=pint(p[1]) == 21196)
            if reason:
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, reason)
                return self.arm_refused_result
            self.arm()
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if not self.on_ground() and pint(p[1]) != 21196:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, self.disarm_in_air_text())
            return self.arm_refused_result
        self.disarm("command")
        return ACCEPTED

    def disarm_in_air_text(self) -> str:
        return "Disarming denied: not landed"

    def arm_refusal(self, *, forced: bool) -> str | None:
        """A STATUSTEXT line saying why arming is refused now, or None."""
        return None

    def arm(self) -> None:
        self.armed = True
        self.armed_at_s = self.now()
        self.airborne_since_arm = False
        self.landed_at_s = None
        self.hold_pos = self.v.plant.believed_pos_ned_m()
        self.statustext(mavlink.MAV_SEVERITY_INFO, self.armed_text())
        self.on_armed()

    def armed_text(self) -> str:
        return "Armed by external command"

    def on_armed(self) -> None:
        pass

    def disarm(self, why: str) -> None:
        self.armed = False
        self.behaviour = "idle"
        self.setpoint = None
        self.statustext(mavlink.MAV_SEVERITY_INFO, f"Disarmed by {why}")
        self.on_disarmed()

    def on_disarmed(self) -> None:
        pass

    def cmd_takeoff(self, p: tuple, src: Sender) -> int:
        return UNSUPPORTED

    def cmd_land(self, p: tuple, src: Sender) -> int:
        return UNSUPPORTED

    def cmd_rtl(self, p: tuple, src: Sender) -> int:
        return UNSUPPORTED

    def cmd_set_mode(self, p: tuple, src: Sender) -> int:
        return UNSUPPORTED

    def pers_command(self, cmd: int, p: tuple, src: Sender) -> int | None:
        return UNSUPPORTED

    def on_set_mode_msg(self, msg: Any, src: Sender) -> None:
        """SET_MODE (id 11), used by pymavlink's set_mode paths; no ack is defined for it."""
        if msg.target_system != self.v.sysid:
            self.v.stats.reject("other_sysid")
            return
        self.pers_set_mode_msg(msg.base_mode, msg.custom_mode, src)

    def pers_set_mode_msg(self, base_mode: int, custom_mode: int, src: Sender) -> None:
        pass

    def cmd_set_message_interval(self, p: tuple) -> int:
        msgid = pint(p[0])
        interval_us = p[1]
        if not self.v.can_stream(msgid):
            return UNSUPPORTED
        if interval_us < 0:
            self.v.set_stream(msgid, None)
        elif interval_us == 0:
            self.v.set_stream(msgid, self.default_interval(msgid))
        else:
            self.v.set_stream(msgid, interval_us * 1e-6)
        return ACCEPTED

    def default_interval(self, msgid: int) -> float | None:
        return None

    def cmd_request_message(self, p: tuple, src: Sender) -> int:
        msgid = pint(p[0])
        if msgid == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
            return UNSUPPORTED
        if not self.v.can_send(msgid):
            return UNSUPPORTED
        self.ack(src, mavlink.MAV_CMD_REQUEST_MESSAGE, ACCEPTED)
        self.v.send_now(msgid)
        return None

    # ---------------------------------------------------------------- setpoints
    def on_set_position_target(self, msg: Any, src: Sender) -> None:
        if msg.target_system not in (0, self.v.sysid):
            self.v.stats.reject("other_sysid")
            return
        self.pers_setpoint(msg, src)

    def pers_setpoint(self, msg: Any, src: Sender) -> None:
        pass

    @staticmethod
    def finite(g: np.ndarray | None) -> bool:
        """A setpoint group is absent or three finite numbers (Python floats: a numpy
        reduction per group per setpoint cost more than the rest of the check)."""
        return g is None or all(map(math.isfinite, g.tolist()))

    @staticmethod
    def groups(msg: Any) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """The position/velocity/acceleration groups a type_mask uses (any clear bit = used)."""
        tm = msg.type_mask
        pos = None if (tm & POS_BITS) == POS_BITS else np.array([msg.x, msg.y, msg.z], float)
        vel = None if (tm & VEL_BITS) == VEL_BITS else np.array([msg.vx, msg.vy, msg.vz], float)
        acc = None if (tm & ACC_BITS) == ACC_BITS else np.array([msg.afx, msg.afy, msg.afz], float)
        return pos, vel, acc

    # ---------------------------------------------------------------- parameters
    def param_target_ok(self, msg: Any) -> bool:
        """Parameter requests for this system (or 0) and the autopilot component (or 0)."""
        ok = (msg.target_system in (0, self.v.sysid)
              and msg.target_component in (0, mavlink.MAV_COMP_ID_AUTOPILOT1))
        if not ok:
            self.v.stats.reject("other_sysid")
        return ok

    def on_param_request_list(self, msg: Any, src: Sender) -> None:
        if not self.param_target_ok(msg):
            return
        for p in self.params:
            self.v.send(self.params.value_message(p))

    def on_param_request_read(self, msg: Any, src: Sender) -> None:
        if not self.param_target_ok(msg):
            return
        if msg.param_index >= 0:
            p = self.params.by_index(msg.param_index)
        else:
            p = self.params.lookup(param_name(msg.param_id))
        if p is not None:
            self.v.send(self.params.value_message(p))

    def on_param_set(self, msg: Any, src: Sender) -> None:
        if not self.param_target_ok(msg):
            return
        name = param_name(msg.param_id)
        p = self.params.lookup(name)
        if p is None:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"Unknown parameter {name}")
            return
        value = self.params.from_wire(p, msg.param_value, msg.param_type)
        if value is None:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"Invalid value for {name}")
        else:
            p.value = value
        self.v.send(self.params.value_message(p))

    # ---------------------------------------------------------------- streams / services
    def on_request_data_stream(self, msg: Any, src: Sender) -> None:
        pass

    def on_timesync(self, msg: Any, src: Sender) -> None:
        if msg.tc1 == 0:
            self.v.send(mavlink.MAVLink_timesync_message(int(self.now() * 1e9), msg.ts1))

    def on_ping(self, msg: Any, src: Sender) -> None:
        if msg.target_system == 0:
            self.v.send(mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, src.sysid,
                                                     src.compid))

    # ---------------------------------------------------------------- the control step
    # (how each behaviour flies: flying.Flying)
    def update(self) -> Any:
        """One control step: run the rules (failsafes, timers), return the physics Command."""
        now = self.now()
        if not self.ready_announced and self.is_ready():
            self.ready_announced = True
            self.on_ready()
        self.pers_update(now)
        if self.in_setpoint_mode() and self.v.faults.leave_mode_due(now):
            self.leave_setpoint_mode()
        if not self.armed:
            self.target_for_report = None
            return IDLE
        if not self.on_ground():
            self.airborne_since_arm = True
            self.landed_at_s = None
        elif self.airborne_since_arm and self.landed_at_s is None:
            self.landed_at_s = now
        self.auto_disarm(now)
        if not self.armed:
            return IDLE
        cmd = self.behaviour_command()
        self.target_for_report = cmd
        return cmd

    def on_ready(self) -> None:
        pass

    def in_setpoint_mode(self) -> bool:
        """In the mode where external setpoints are flown (PX4 OFFBOARD, ArduPilot GUIDED)."""
        return False

    def leave_setpoint_mode(self) -> None:
        """The ``leave_mode_at_s`` fault: switch to the hold mode, as a pilot's switch does."""

    def pers_update(self, now: float) -> None:
        pass

    def auto_disarm(self, now: float) -> None:
        pass

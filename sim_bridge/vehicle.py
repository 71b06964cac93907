"""One emulated vehicle: its endpoint, codec, personality, airframe and message streams.

Incoming path: endpoint -> (faults) -> ``on_frame``: reject unusable frames (garbage, CRC,
unknown ids), check the signature if signing is on, drop our own echo, then hand the message to
the personality; a handler that raises is logged and counted, never fatal.
Outgoing path: ``send`` packs with this vehicle's codec (sysid i+1, compid 1, signed if a key is
set) and gives the bytes to the endpoint. Streams are sent from ``tick`` when due (sim time).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

from sim_bridge import signing
from sim_bridge.autopilot.ardupilot import ArduPilot
from sim_bridge.autopilot.base import Autopilot
from sim_bridge.autopilot.host import Sender
from sim_bridge.autopilot.px4 import PX4
from sim_bridge.clock import SimClock
from sim_bridge.codec import encode, encode_payload, make_sender, mavlink, reject_reason
from sim_bridge.faults import FaultInjector, FaultSpec
from sim_bridge.geo import Geodetic, ned_to_geodetic
from sim_bridge.plant import IDLE, Plant
from sim_bridge.stats import VehicleStats
from sim_bridge.telemetry import FAST

log = logging.getLogger(__name__)

M = mavlink
SENSORS_BASE = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                | M.MAV_SYS_STATUS_SENSOR_BATTERY)
SENSORS_POSITION = (M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_AHRS
                    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL)


@dataclass(frozen=True, kw_only=True)
class VehicleSpec:
    """Everything needed to build one vehicle (from flags or the fleet YAML)."""

    index: int
    sysid: int
    name: str
    autopilot: str                    # 'px4' | 'ardupilot'
    home: Geodetic
    link: str                         # 'udp' | 'tcp'
    bind_host: str = "127.0.0.1"
    bind_port: int = 0                # UDP local port (0 = any) or TCP listen port
    target: tuple[str, int] | None = None   # UDP destination
    model: str = "calibrated"
    ready_after_s: float = 5.0
    faults: FaultSpec = field(default_factory=FaultSpec)
    seed: int = 0
    max_stream_hz: float | None = None
    noise: str = "none"               # 'none' (estimate = truth) | 'sitl'
    share_group: int | None = None    # UDP serve mode: the shared port's group (udp_share)
    params: tuple[tuple[str, float], ...] = ()   # parameter values at boot (fleet `params`)


class Vehicle:
    """Runs one vehicle; ``tick(dt)`` is called by the shared physics loop."""

    def __init__(self, spec: VehicleSpec, clock: SimClock, *, signing_key: bytes | None,
                 endpoint: Any) -> None:
        self.spec = spec
        self.sysid = spec.sysid
        self.name = spec.name
        self.home = spec.home
        self.clock = clock
        self.stats = VehicleStats()
        f = spec.faults
        self.faults = FaultInjector(spec.faults, seed=spec.seed + 7919)
        self.plant = Plant(spec.autopilot, spec.model, seed=spec.seed, noise=spec.noise,
                           wind_ned_mps=(f.wind_north_mps, f.wind_east_mps, 0.0),
                           gust_std_mps=f.gust_std_mps, gust_seed=spec.seed // 1000,
                           jump_ned_m=self.faults.jump_ned_m if f.jump_at_s is not None else None)
        self.battery_pct = 100.0
        # Faults that act on every tick, known at boot (most vehicles have neither).
        self._battery_fault = f.battery_at_s is not None
        self._may_freeze = f.freeze_at_s is not None
        self._home_up_m = f.home_up_m   # the home_up_m fault, until the first arming
        self.mav = make_sender(spec.sysid, 1)
        self.verifier = signing.Verifier(signing_key) if signing_key else None
        if signing_key:
            signing.enable_outgoing(self.mav, signing_key, link_id=0)
        self.endpoint = endpoint
        endpoint.sink = self.on_frame
        self.autopilot: Autopilot = _make_autopilot(spec, self)
        self.streams: dict[int, float] = {}          # msgid -> interval (sim s)
        self.next_due: dict[int, float] = {}
        self._next_any = math.inf                    # earliest next_due (sim s)
        for msgid, interval in self.autopilot.default_streams().items():
            self.set_stream(msgid, interval)
        self._est_pos = [0.0, 0.0, 0.0]
        self._est_vel = [0.0, 0.0, 0.0]
        self._est_stale = True
        self.command: Any = None
        self._errors_logged = 0
        self._builders = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            M.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            M.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            M.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._gps_global_origin,
            M.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw_int,
            M.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self._position_target_local_ned,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            M.MAVLINK_MSG_ID_SYSTEM_TIME: self._system_time,
            M.MAVLINK_MSG_ID_VFR_HUD: self._vfr_hud,
        }
        if self.autopilot.name == "ardupilot":
            self._builders[M.MAVLINK_MSG_ID_EKF_STATUS_REPORT] = self._ekf_status_report

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        await self.endpoint.start()

    def close(self) -> None:
        self.endpoint.close()

    def describe(self) -> str:
        return (f"vehicle {self.name} sysid {self.sysid} {self.spec.autopilot} "
                f"{self.endpoint.describe()} home {self.home.lat_deg:.7f},"
                f"{self.home.lon_deg:.7f},{self.home.alt_m:.2f} physics {self.plant.backend}")

    # ------------------------------------------------------------------ incoming
    def on_frame(self, msg: Any, peer: Any) -> None:
        """One parsed item from a peer: validate, then dispatch. Never raises."""
        try:
            reason = reject_reason(msg)
            if reason is not None:
                self.stats.reject(reason)
                return
            if self.verifier is not None:
                reason = self.verifier.check(msg.get_msgbuf())
                if reason is not None:
                    self.stats.reject(reason)
                    return
            src = Sender(msg.get_srcSystem(), msg.get_srcComponent())
            if src.sysid == self.sysid and src.compid == 1:
                self.stats.reject("own_echo")
                return
            self.stats.packets_in += 1
            self.endpoint.confirm_peer(peer)
            self.autopilot.handle(msg, src)
        except Exception:
            self.stats.reject("handler_error")
            self.log_error("handler failed on %s", getattr(msg, "get_type", lambda: "?")())

    def log_error(self, fmt: str, *args: Any) -> None:
        """Log with traceback, but only the first few times (a fuzz run must not flood)."""
        self._errors_logged += 1
        if self._errors_logged <= 5:
            log.exception("vehicle %s: " + fmt, self.name, *args)
        elif self._errors_logged == 6:
            log.error("vehicle %s: further errors counted, not logged", self.name)

    # ------------------------------------------------------------------ outgoing
    def send(self, msg: Any) -> None:
        if self.verifier is not None:
            signing.refresh_outgoing(self.mav)
        buf = encode(self.mav, msg)
        self.stats.packets_out += 1
        self.endpoint.send(buf)

    def send_payload(self, msgid: int, crc_extra: int, payload: bytes) -> None:
        """:meth:`send` for a payload packed by ``sim_bridge.telemetry`` (no message object)."""
        if self.verifier is not None:
            signing.refresh_outgoing(self.mav)
        buf = encode_payload(self.mav, msgid, crc_extra, payload)
        self.stats.packets_out += 1
        self.endpoint.send(buf)

    def can_send(self, msgid: int) -> bool:
        return msgid in self._builders

    def can_stream(self, msgid: int) -> bool:
        return msgid in self._builders and msgid != M.MAVLINK_MSG_ID_AUTOPILOT_VERSION

    def send_now(self, msgid: int) -> None:
        fast = FAST.get(msgid)
        if fast is not None:
            self.send_payload(msgid, fast[0], fast[1](self))
            return
        build = self._builders.get(msgid)
        if build is not None:
            msg = build()
            if msg is not None:
                self.send(msg)

    def set_stream(self, msgid: int, interval_s: float | None) -> None:
        """Stream ``msgid`` every ``interval_s`` sim seconds (None stops it)."""
        if interval_s is None or not math.isfinite(interval_s) or interval_s <= 0:
            self.streams.pop(msgid, None)
            self.next_due.pop(msgid, None)
            return
        cap = self.spec.max_stream_hz
        if cap and msgid != M.MAVLINK_MSG_ID_HEARTBEAT:
            interval_s = max(interval_s, 1.0 / cap)
        self.streams[msgid] = interval_s
        self.next_due[msgid] = self.clock.now()
        self._next_any = min(self._next_any, self.next_due[msgid])

    # ------------------------------------------------------------------ loop
    def tick(self, dt: float) -> None:
        """One fixed physics step of ``dt`` sim seconds, then the streams that are due."""
        self.control(dt)
        self.after_step(dt)

    def control(self, dt: float) -> None:
        """The first half of :meth:`tick`: the autopilot's command, given to the plant (which
        steps now, or with the fleet when it is bound to a ``FleetPhysics``)."""
        try:
            cmd = self.autopilot.update()
        except Exception:
            self.log_error("autopilot update failed; keeping the last command")
            self.stats.reject("handler_error")
            cmd = self.command if self.command is not None else IDLE
        self.command = cmd
        self.plant.step(cmd, dt)

    def after_step(self, dt: float) -> None:
        """The second half of :meth:`tick`, once the plant has stepped: battery, estimate,
        the streams that are due."""
        now = self.clock.now()
        if self.autopilot.armed or self._battery_fault:
            self._drain_battery(now, dt)
        # The estimate is drawn lazily (only on ticks that send a position message); a frozen
        # estimate keeps the last one.
        self._est_stale = not self._may_freeze or not self.faults.frozen(now)
        if now + 1e-9 < self._next_any:
            return   # no stream due on this tick
        ep = self.endpoint
        ep.begin_batch()
        try:
            for msgid, due in self.next_due.items():
                if now + 1e-9 >= due:
                    interval = self.streams[msgid]
                    nxt = due + interval
                    self.next_due[msgid] = nxt if nxt > now else now + interval
                    self.send_now(msgid)
        finally:
            ep.end_batch()
            self._next_any = min(self.next_due.values(), default=math.inf)

    def _drain_battery(self, now: float, dt: float) -> None:
        if self.autopilot.armed:
            self.battery_pct = max(0.0, self.battery_pct - BATTERY_DRAIN_PCT_PER_S * dt)
        cap = self.faults.battery_cap_pct(now)
        if cap is not None and self.battery_pct > cap:
            self.battery_pct = cap

    # ------------------------------------------------------------------ estimate
    def _refresh_estimate(self) -> None:
        if self._est_stale:
            # Python floats: the builders do scalar maths, which is slow on numpy scalars.
            self._est_pos, self._est_vel = self.plant.estimate_lists()
            jump = self.faults.jump_ned_m(self.clock.now())
            if jump is not None:
                self._est_pos[0] += jump[0]
                self._est_pos[1] += jump[1]
            self._est_stale = False

    @property
    def est_pos(self) -> list[float]:
        """Reported position (NED m, 3 floats): what the autopilot's estimator says."""
        self._refresh_estimate()
        return self._est_pos

    @property
    def est_vel(self) -> list[float]:
        """Reported velocity (NED m/s, 3 floats)."""
        self._refresh_estimate()
        return self._est_vel

    # ------------------------------------------------------------------ builders
    def _time_boot_ms(self) -> int:
        return int(self.clock.now() * 1000) & 0xFFFFFFFF

    def _heartbeat(self) -> Any:
        ap = self.autopilot
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, ap.mav_autopilot, ap.base_mode(),
                                           ap.custom_mode(), ap.system_status(), 3)

    def sensor_bits(self) -> tuple[int, int]:
        """SYS_STATUS (present = enabled, health): position sensors healthy once ready."""
        present = SENSORS_BASE | SENSORS_POSITION | M.MAV_SYS_STATUS_PREARM_CHECK
        health = SENSORS_BASE
        if self.autopilot.is_ready():
            health |= SENSORS_POSITION | M.MAV_SYS_STATUS_PREARM_CHECK
        return present, health

    def _sys_status(self) -> Any:
        present, health = self.sensor_bits()
        return M.MAVLink_sys_status_message(present, present, health, 200,
                                            self.battery_mv(), 500,
                                            round(self.battery_pct), 0, 0, 0, 0, 0, 0)

    def battery_mv(self) -> int:
        """A 4S pack's voltage for the charge left: 3.5 V per cell empty, 4.2 V full."""
        return int(4 * (3500 + 7 * self.battery_pct))

    def _extended_sys_state(self) -> Any:
        return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED,
                                                    self.autopilot.landed_state())

    def _global(self) -> Geodetic:
        p = self.est_pos
        return ned_to_geodetic(float(p[0]), float(p[1]), float(p[2]), self.home)

    def _global_position_int(self) -> Any:
        g = self._global()
        v = self.est_vel
        hdg = int(math.degrees(self.plant.yaw_rad) % 360 * 100)
        return M.MAVLink_global_position_int_message(
            self._time_boot_ms(), round(g.lat_deg * 1e7), round(g.lon_deg * 1e7),
            round(g.alt_m * 1000), round(-self.est_pos[2] * 1000),
            _i16(v[0] * 100), _i16(v[1] * 100), _i16(v[2] * 100), hdg)

    def _local_position_ned(self) -> Any:
        p, v = self.est_pos, self.est_vel
        return M.MAVLink_local_position_ned_message(self._time_boot_ms(), float(p[0]),
                                                    float(p[1]), float(p[2]), float(v[0]),
                                                    float(v[1]), float(v[2]))

    def attitude_rpy(self) -> tuple[float, float, float]:
        """Roll, pitch, yaw (rad) consistent with the rotor acceleration (physics.attitude)."""
        return self.plant.attitude()

    def _attitude(self) -> Any:
        roll, pitch, yaw = self.attitude_rpy()
        return M.MAVLink_attitude_message(self._time_boot_ms(), roll, pitch, yaw, 0.0, 0.0, 0.0)

    def _home_position(self) -> Any:
        if not self.autopilot.is_ready():
            return None
        h = self.home
        if self.autopilot.armed:
            self._home_up_m = 0.0   # PX4 sets its home where it arms (Commander::arm)
        up = self._home_up_m
        return M.MAVLink_home_position_message(
            round(h.lat_deg * 1e7), round(h.lon_deg * 1e7), round((h.alt_m + up) * 1000),
            0.0, 0.0, -up, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.clock.now() * 1e6))

    def _gps_global_origin(self) -> Any:
        if not self.autopilot.is_ready():
            return None
        h = self.home
        return M.MAVLink_gps_global_origin_message(
            round(h.lat_deg * 1e7), round(h.lon_deg * 1e7), round(h.alt_m * 1000),
            int(self.clock.now() * 1e6))

    def _gps_raw_int(self) -> Any:
        ready = self.autopilot.is_ready()
        g = self._global()
        v = self.est_vel
        fix = M.GPS_FIX_TYPE_3D_FIX if ready else M.GPS_FIX_TYPE_NO_FIX
        return M.MAVLink_gps_raw_int_message(
            int(self.clock.now() * 1e6), fix, round(g.lat_deg * 1e7),
            round(g.lon_deg * 1e7), round(g.alt_m * 1000), 80 if ready else 9999,
            120 if ready else 9999, int(math.hypot(v[0], v[1]) * 100),
            int(math.degrees(math.atan2(v[1], v[0])) % 360 * 100), 12 if ready else 0)

    def _battery_status(self) -> Any:
        cell = self.battery_mv() // 4
        voltages = [cell] * 4 + [65535] * 6
        return M.MAVLink_battery_status_message(
            0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767, voltages, 500, 100,
            -1, round(self.battery_pct))

    def _position_target_local_ned(self) -> Any:
        cmd = self.command
        if cmd is None or getattr(cmd, "kind", "idle") == "idle":
            return None
        mask = 0x0C00 | FORCE_MASK_NONE
        p = cmd.pos_ned_m if cmd.pos_ned_m is not None else None
        v = cmd.vel_ned_mps if cmd.vel_ned_mps is not None else None
        a = cmd.acc_ned_mps2 if cmd.acc_ned_mps2 is not None else None
        if p is None:
            mask |= 0x007
        if v is None:
            mask |= 0x038
        if a is None:
            mask |= 0x1C0
        z3 = (0.0, 0.0, 0.0)
        p = tuple(map(float, p)) if p is not None else z3
        v = tuple(map(float, v)) if v is not None else z3
        a = tuple(map(float, a)) if a is not None else z3
        return M.MAVLink_position_target_local_ned_message(
            self._time_boot_ms(), M.MAV_FRAME_LOCAL_NED, mask, *p, *v, *a, 0.0, 0.0)

    def _autopilot_version(self) -> Any:
        ap = self.autopilot
        uid = self.sysid
        return M.MAVLink_autopilot_version_message(
            ap.capabilities, ap.flight_sw_version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
            0x26AC if ap.name == "px4" else 0x1209, 0x0011 if ap.name == "px4" else 0x5740,
            uid, [0] * 18)

    def _ekf_status_report(self) -> Any:
        """ArduPilot's EKF health: 831 (attitude, velocity, position rel/abs, predicted) once
        the EKF is ready; attitude + vertical velocity + constant-position mode before."""
        if self.autopilot.is_ready():
            flags = (M.EKF_ATTITUDE | M.EKF_VELOCITY_HORIZ | M.EKF_VELOCITY_VERT
                     | M.EKF_POS_HORIZ_REL | M.EKF_POS_HORIZ_ABS | M.EKF_POS_VERT_ABS
                     | M.EKF_PRED_POS_HORIZ_REL | M.EKF_PRED_POS_HORIZ_ABS)
            var = 0.02
        else:
            flags = M.EKF_ATTITUDE | M.EKF_VELOCITY_VERT | M.EKF_CONST_POS_MODE
            var = 0.8
        return M.MAVLink_ekf_status_report_message(flags, var, var, var, var, 0.0, 0.0)

    def _system_time(self) -> Any:
        return M.MAVLink_system_time_message(0, self._time_boot_ms())

    def _vfr_hud(self) -> Any:
        v = self.est_vel
        g = self._global()
        return M.MAVLink_vfr_hud_message(float(math.hypot(v[0], v[1])),
                                         float(math.hypot(v[0], v[1])),
                                         int(math.degrees(self.plant.yaw_rad) % 360), 50,
                                         float(g.alt_m), float(-v[2]))

    # ------------------------------------------------------------------ truth
    def truth_row(self) -> tuple:
        """(pos (3,), vel (3,), acc (3,), armed, custom_mode) for the truth recorder."""
        ap = self.autopilot
        return (self.plant.pos_ned_m.copy(), self.plant.vel_ned_mps.copy(),
                self.plant.acc_ned_mps2.copy(), ap.armed, ap.custom_mode())


FORCE_MASK_NONE = 0
#: Battery drain while armed, percent per sim second: a 30-minute pack (the emulator has no
#: power model; the charge matters only for the station's battery check and the fault).
BATTERY_DRAIN_PCT_PER_S = 100.0 / 1800.0


def _i16(x: float) -> int:
    return int(max(-32768, min(32767, round(x))))


def _make_autopilot(spec: VehicleSpec, vehicle: Vehicle) -> Autopilot:
    if spec.autopilot == "px4":
        return PX4(vehicle, ready_after_s=spec.ready_after_s)
    return ArduPilot(vehicle, ready_after_s=spec.ready_after_s)

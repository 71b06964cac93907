"""What differs between PX4 and ArduPilot Copter, behind one interface.

Sources checked: PX4 ``px4_custom_mode.h`` / ``mavlink_receiver.cpp`` / navigator takeoff,
ArduPilot ``GCS_MAVLink_Copter.cpp`` / ``mode_guided.cpp`` / ``mode.h``, MAVSDK
``action_impl.cpp`` / ``offboard_impl.cpp`` (see docs/mavlink.md for the table).

==================  ====================================  =====================================
concern             PX4                                   ArduPilot Copter
==================  ====================================  =====================================
mode word           custom_mode = main<<16 | sub<<24      custom_mode = mode number
DO_SET_MODE         p1=1, p2=main, p3=sub (small ints)    p1=1, p2=number
take off            arm, NAV_TAKEOFF (p7 = AMSL alt)      GUIDED, arm, NAV_TAKEOFF (p7 = rel alt),
                    -> AUTO.TAKEOFF                       wait for the climb (no setpoints!)
streams             streams by default; LOCAL_POSITION    nothing until SET_MESSAGE_INTERVAL
                    raised to the loop rate
setpoints obeyed    only in OFFBOARD; stream first,       only in GUIDED; ignored otherwise
                    then switch (refused otherwise)
stop streaming      switch to AUTO.LOITER first (else     stay GUIDED, send a position target
                    OFFBOARD-loss failsafe after 1 s)     at the current position (holds there)
==================  ====================================  =====================================
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

from gcs_formation.errors import SafetyError, VehicleError
from gcs_formation.mavlink.dialect import mav

if TYPE_CHECKING:
    from gcs_formation.mavlink.commands import CommandAck
    from gcs_formation.mavlink.telemetry import Telemetry, Vec3

log = logging.getLogger(__name__)


class FlownVehicle(Protocol):
    """What the flight procedures below need of the vehicle they fly: a
    :class:`gcs_formation.mavlink.vehicle.Vehicle` supplies it (defined here, so that this
    module does not depend on the vehicle that depends on it)."""

    name: str

    @property
    def telemetry(self) -> Telemetry: ...
    def altitude_above_home_m(self) -> float | None: ...
    def hold_setpoint_ned(self) -> Vec3: ...
    def send_setpoint(self, pos_ned_m: Any = None, vel_ned_mps: Any = None,
                      acc_ned_mps2: Any = None) -> bool: ...
    async def wait_for(self, predicate: Callable[[Telemetry], bool], timeout_s: float,
                       what: str) -> Telemetry: ...
    async def command(self, command: int, *params: float, timeout_s: float | None = None,
                      retries: int | None = None) -> CommandAck: ...
    async def arm(self, *, force: bool = False) -> CommandAck: ...
    async def set_mode(self, name: str, *, wait_s: float | None = 3.0) -> CommandAck: ...
    async def request_message(self, msg_id: int) -> CommandAck: ...
    async def set_param(self, name: str, value: float | int, *, timeout_s: float = 1.0,
                        retries: int = 3) -> float | int: ...

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (POSITION_TARGET_TYPEMASK).
IGNORE_POS = 0x0007
IGNORE_VEL = 0x0038
IGNORE_ACC = 0x01C0
FORCE_SET = 0x0200  # never sent: PX4 drops the message, ArduPilot stops the vehicle
IGNORE_YAW = 0x0400
IGNORE_YAW_RATE = 0x0800

#: The three forms the formation loop uses, and their masks (yaw and yaw rate ignored).
TYPE_MASK_ACCEL = 3135          # 0x0C3F
TYPE_MASK_VEL_ACCEL = 3079      # 0x0C07
TYPE_MASK_POS_VEL_ACCEL = 3072  # 0x0C00


def type_mask(has_pos: bool, has_vel: bool, has_acc: bool) -> int:
    """type_mask for a setpoint carrying the given groups; yaw and yaw rate always ignored."""
    mask = IGNORE_YAW | IGNORE_YAW_RATE
    if not has_pos:
        mask |= IGNORE_POS
    if not has_vel:
        mask |= IGNORE_VEL
    if not has_acc:
        mask |= IGNORE_ACC
    return mask


MAV_CMD_NAV_TAKEOFF = mav.MAV_CMD_NAV_TAKEOFF  # 22
MAV_CMD_NAV_LAND = mav.MAV_CMD_NAV_LAND  # 21
MAV_CMD_NAV_RTL = mav.MAV_CMD_NAV_RETURN_TO_LAUNCH  # 20
MAV_CMD_DO_SET_MODE = mav.MAV_CMD_DO_SET_MODE  # 176


class Autopilot:
    """The interface; subclasses fill the tables and override the flight procedures."""

    name: ClassVar[str] = "generic"
    offboard_mode: ClassVar[str | None] = None
    #: Modes the autopilot refuses to arm in, and the mode ``prepare_arm`` switches to.
    not_armable: ClassVar[frozenset[str]] = frozenset()
    arm_mode: ClassVar[str | None] = None
    modes: ClassVar[dict[str, tuple[int, int]]] = {}   # name -> (main/number, sub)
    aliases: ClassVar[dict[str, str]] = {}
    #: (message id, rate Hz) asked for with SET_MESSAGE_INTERVAL on connect; ``None`` rate
    #: means "the loop rate", a negative one "stop it".
    intervals: ClassVar[tuple[tuple[int, float | None], ...]] = ()
    #: Message ids asked for once with REQUEST_MESSAGE on connect.
    one_shot: ClassVar[tuple[int, ...]] = (mav.MAVLINK_MSG_ID_HOME_POSITION,
                                           mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)

    # ---- modes
    def mode_name(self, base_mode: int, custom_mode: int) -> str:
        """Decode a HEARTBEAT's mode into this autopilot's mode name."""
        return f"CUSTOM({custom_mode})"

    def canonical(self, name: str) -> str:
        key = name.strip().upper()
        return self.aliases.get(key, key)

    def set_mode_params(self, name: str, vehicle: str = "?") -> tuple[float, float, float]:
        """DO_SET_MODE params 1..3 for a mode name (``VehicleError`` if unknown)."""
        key = self.canonical(name)
        if key not in self.modes:
            raise VehicleError(
                f"unknown {self.name} mode {name!r} (known: {', '.join(sorted(self.modes))})",
                vehicle=vehicle)
        main, sub = self.modes[key]
        return (float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub))

    def check_setpoint(self, has_pos: bool, has_vel: bool, has_acc: bool, vehicle: str) -> None:
        """Refuse setpoint combinations this autopilot mishandles (``SafetyError``)."""
        if not (has_pos or has_vel or has_acc):
            raise SafetyError(f"{vehicle}: a setpoint needs a position, velocity or "
                              "acceleration")

    # ---- flight procedures (Vehicle calls these; they call back into the Vehicle)
    async def prepare_arm(self, v: FlownVehicle) -> None:
        """Leave a mode this autopilot refuses to arm in for ``arm_mode``.

        Why: after a landing the vehicle stays in the mode that landed it (PX4 OFFBOARD or
        AUTO.LAND, ArduPilot LAND), and both refuse to arm there (measured on SITL: PX4
        TEMPORARILY_REJECTED "Resolve system health failures first", ArduCopter FAILED "Arm:
        LAND mode not armable"), so a second flight on the same vehicles never started.
        """
        mode = v.telemetry.mode
        if self.arm_mode is not None and mode in self.not_armable:
            await v.set_mode(self.arm_mode)

    async def takeoff(self, v: FlownVehicle, alt_m: float, *, wait: bool,
                      timeout_s: float) -> None:
        raise VehicleError(f"takeoff is not supported for autopilot {self.name}", vehicle=v.name)

    async def start_offboard(self, v: FlownVehicle, timeout_s: float,
                             prime: bool = True) -> None:
        raise VehicleError(f"offboard control is not supported for autopilot {self.name}",
                           vehicle=v.name)

    async def hold(self, v: FlownVehicle) -> None:
        raise VehicleError(f"hold is not supported for autopilot {self.name}", vehicle=v.name)

    def is_offboard(self, mode: str | None) -> bool:
        """True when setpoints reach the controller in this mode."""
        return mode is not None and mode == self.offboard_mode


async def _wait_climb(v: FlownVehicle, alt_m: float, timeout_s: float,
                      height: Callable[[], float | None] | None = None) -> None:
    """Wait until the vehicle is within 5 % (min 0.2 m) of ``alt_m`` up (``height()``: its
    height now; default above home) and, where it reports EXTENDED_SYS_STATE, its landed
    state is IN_AIR (the takeoff phase is over: a setpoint sent earlier would abort
    ArduPilot's takeoff)."""
    tol = max(0.2, 0.05 * alt_m)
    up = height if height is not None else v.altitude_above_home_m

    def reached(t: Any) -> bool:
        alt = up()
        climbed = alt is not None and alt >= alt_m - tol
        return climbed and (t.landed is None or t.landed.state == "in_air")

    await v.wait_for(reached, timeout_s, f"climb to {alt_m:g} m")


def _standing_down_m(v: FlownVehicle) -> float:
    """The vehicle's local z (NED, m) now; ``VehicleError`` without LOCAL_POSITION_NED."""
    lp = v.telemetry.local_position
    if lp is None:
        raise VehicleError("no LOCAL_POSITION_NED yet: cannot take off", vehicle=v.name)
    return float(lp.pos_ned_m[2])


def _amsl_of_down(v: FlownVehicle, down_m: float) -> float:
    """The altitude AMSL of local z ``down_m``: from the EKF origin (GPS_GLOBAL_ORIGIN, or the
    one derived from HOME_POSITION, whose altitude plus local z is the origin's in PX4), else
    from GLOBAL_POSITION_INT's altitude and the local z of the same moment."""
    t = v.telemetry
    if t.origin is not None:
        return float(t.origin.alt_m) - down_m
    if t.global_position is not None and t.local_position is not None:
        return float(t.global_position.alt_amsl_m) + float(t.local_position.pos_ned_m[2]) \
            - down_m
    raise VehicleError("no EKF origin, HOME_POSITION or GLOBAL_POSITION_INT yet: cannot "
                       "take off", vehicle=v.name)


def _height_above(v: FlownVehicle, down_m: float) -> float | None:
    lp = v.telemetry.local_position
    return None if lp is None else down_m - float(lp.pos_ned_m[2])


class PX4(Autopilot):
    """PX4: ``custom_mode = main << 16 | sub << 24`` (px4_custom_mode.h)."""

    name = "px4"
    offboard_mode = "OFFBOARD"
    # OFFBOARD without a setpoint stream fails the health check; the landing and return
    # modes are not armable (PX4 commander's mode requirements). Hold is.
    not_armable = frozenset({"OFFBOARD", "AUTO.LAND", "AUTO.RTL", "AUTO.PRECLAND"})
    arm_mode = "AUTO.LOITER"
    modes: ClassVar[dict[str, tuple[int, int]]] = {
        "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0),
        "AUTO.READY": (4, 1), "AUTO.TAKEOFF": (4, 2), "AUTO.LOITER": (4, 3),
        "AUTO.MISSION": (4, 4), "AUTO.RTL": (4, 5), "AUTO.LAND": (4, 6),
        "AUTO.FOLLOW_TARGET": (4, 8), "AUTO.PRECLAND": (4, 9),
        "ACRO": (5, 0), "OFFBOARD": (6, 0), "STABILIZED": (7, 0),
    }
    aliases: ClassVar[dict[str, str]] = {
        "HOLD": "AUTO.LOITER", "LOITER": "AUTO.LOITER", "LAND": "AUTO.LAND",
        "RTL": "AUTO.RTL", "TAKEOFF": "AUTO.TAKEOFF", "MISSION": "AUTO.MISSION",
        "POSITION": "POSCTL", "ALTITUDE": "ALTCTL",
    }
    # PX4's onboard link streams ATTITUDE at 100 Hz and GLOBAL_POSITION_INT at 50 Hz by
    # default (mavlink_main.cpp): the station needs only the local position at the loop rate
    # and reads neither, so both are lowered to 2 Hz (the .tlog keeps a trace of them), and
    # GPS_RAW_INT and POSITION_TARGET_LOCAL_NED (10 Hz each, read by nothing) are stopped:
    # at 200 vehicles every message a second costs the station 1 % of a core.
    intervals = ((mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, None),
                 (mav.MAVLINK_MSG_ID_ATTITUDE, 2.0),
                 (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 2.0),
                 (mav.MAVLINK_MSG_ID_GPS_RAW_INT, -1.0),
                 (mav.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, -1.0))
    _names: ClassVar[dict[tuple[int, int], str]] = {v: k for k, v in modes.items()}

    def mode_name(self, base_mode: int, custom_mode: int) -> str:
        if not base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return "UNKNOWN"
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        if main != 4:
            sub = 0
        return self._names.get((main, sub), f"PX4({main}.{sub})")

    async def takeoff(self, v: FlownVehicle, alt_m: float, *, wait: bool,
                      timeout_s: float) -> None:
        # PX4 climbs to param7 (AMSL) when it is finite, else to its altitude +
        # MIS_TAKEOFF_ALT (navigator Takeoff::set_takeoff_position); set the parameter too,
        # as MAVSDK does, for a PX4 that ignores param7.
        try:
            await v.set_param("MIS_TAKEOFF_ALT", float(alt_m))
        except VehicleError as exc:  # includes VehicleTimeout
            log.warning("%s: MIS_TAKEOFF_ALT not set (%s); relying on param7", v.name, exc)
        if not v.telemetry.armed:
            await v.arm()
        # ``alt_m`` above where the vehicle stands, in its own local frame: param7 is the EKF
        # origin's altitude minus the goal's local z, the very conversion PX4 makes back
        # (FlightTaskAuto: z = -(alt - ref_alt); EKF2: local z = -(alt - origin alt)). Not
        # from HOME_POSITION: PX4's home moves by itself (commander HomePosition::update
        # "corrects" its altitude in steps of over 1 m for 120 s after each takeoff, from
        # GNSS against baro; on SIH it wandered +-1.4 m and was left 1.2 m off the ground
        # after a landing, benchmarks/px4_takeoff_repeat.py), so a takeoff counted from one
        # home and sent from another climbed 1.2 m short (docs/sitl.md).
        start_down = _standing_down_m(v)
        amsl = _amsl_of_down(v, start_down)
        nan = float("nan")
        await v.command(MAV_CMD_NAV_TAKEOFF, -1.0, 0.0, 0.0, nan, nan, nan, amsl + alt_m)
        if wait:
            await _wait_climb(v, alt_m, timeout_s, lambda: _height_above(v, start_down))

    async def start_offboard(self, v: FlownVehicle, timeout_s: float,
                             prime: bool = True) -> None:
        # Setpoints first (PX4 refuses OFFBOARD without a recent stream), and keep them
        # coming while the mode command is in flight; a caller already streaming says so.
        if not prime:
            await v.set_mode("OFFBOARD", wait_s=timeout_s)
            return
        hold = v.hold_setpoint_ned()

        async def prime() -> None:
            while True:
                v.send_setpoint(pos_ned_m=hold, vel_ned_mps=(0.0, 0.0, 0.0))
                await asyncio.sleep(0.05)

        task = asyncio.get_running_loop().create_task(prime(), name=f"{v.name}:offboard-prime")
        try:
            await asyncio.sleep(0.5)
            await v.set_mode("OFFBOARD", wait_s=timeout_s)
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

    async def hold(self, v: FlownVehicle) -> None:
        await v.set_mode("AUTO.LOITER")


class ArduPilot(Autopilot):
    """ArduPilot Copter: ``custom_mode`` is the mode number (ArduCopter ``mode.h``)."""

    name = "ardupilot"
    offboard_mode = "GUIDED"
    # Copter's Mode::allows_arming() is false for these; the station takes off in GUIDED.
    not_armable = frozenset({"LAND", "RTL", "SMART_RTL", "AUTO_RTL", "AUTO", "CIRCLE",
                             "BRAKE", "FOLLOW", "AVOID_ADSB", "AUTOROTATE"})
    arm_mode = "GUIDED"
    modes: ClassVar[dict[str, tuple[int, int]]] = {
        "STABILIZE": (0, 0), "ACRO": (1, 0), "ALT_HOLD": (2, 0), "AUTO": (3, 0),
        "GUIDED": (4, 0), "LOITER": (5, 0), "RTL": (6, 0), "CIRCLE": (7, 0), "LAND": (9, 0),
        "DRIFT": (11, 0), "SPORT": (13, 0), "FLIP": (14, 0), "AUTOTUNE": (15, 0),
        "POSHOLD": (16, 0), "BRAKE": (17, 0), "THROW": (18, 0), "AVOID_ADSB": (19, 0),
        "GUIDED_NOGPS": (20, 0), "SMART_RTL": (21, 0), "FLOWHOLD": (22, 0), "FOLLOW": (23, 0),
        "ZIGZAG": (24, 0), "SYSTEMID": (25, 0), "AUTOROTATE": (26, 0), "AUTO_RTL": (27, 0),
    }
    aliases: ClassVar[dict[str, str]] = {"HOLD": "BRAKE", "OFFBOARD": "GUIDED",
                                         "POSCTL": "LOITER"}
    intervals = (
        (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, None),
        # Read by nothing in the station (see PX4's): a trace for the .tlog.
        (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 2.0),
        (mav.MAVLINK_MSG_ID_ATTITUDE, 2.0),
        (mav.MAVLINK_MSG_ID_SYS_STATUS, 2.0),
        (mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2.0),
        (mav.MAVLINK_MSG_ID_HOME_POSITION, 0.5),
    )
    _names: ClassVar[dict[int, str]] = {v[0]: k for k, v in modes.items()}

    def mode_name(self, base_mode: int, custom_mode: int) -> str:
        return self._names.get(custom_mode, f"ARDUPILOT({custom_mode})")

    def check_setpoint(self, has_pos: bool, has_vel: bool, has_acc: bool, vehicle: str) -> None:
        super().check_setpoint(has_pos, has_vel, has_acc, vehicle)
        if has_pos and has_acc and not has_vel:
            # GCS_MAVLink_Copter: position + acceleration without velocity stops the vehicle.
            raise SafetyError(f"{vehicle}: ArduPilot stops on position + acceleration without "
                              "velocity; send velocity too")

    async def takeoff(self, v: FlownVehicle, alt_m: float, *, wait: bool,
                      timeout_s: float) -> None:
        # Copter takes off only from NAV_TAKEOFF in GUIDED (param7 = altitude above home), and
        # any setpoint during the climb aborts it: wait for the climb before streaming.
        if v.telemetry.mode != "GUIDED":
            await v.set_mode("GUIDED")
        if not v.telemetry.armed:
            await v.arm()
        await v.command(MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m)
        if wait:
            await _wait_climb(v, alt_m, timeout_s)

    async def start_offboard(self, v: FlownVehicle, timeout_s: float,
                             prime: bool = True) -> None:
        await v.set_mode("GUIDED", wait_s=timeout_s)

    async def hold(self, v: FlownVehicle) -> None:
        # Stay in GUIDED with a position target where the vehicle is: it holds there
        # indefinitely (GUID_TIMEOUT applies to velocity/acceleration targets only), and the
        # formation can resume without a mode change.
        if v.telemetry.mode != "GUIDED":
            await v.set_mode("GUIDED")
        target = v.hold_setpoint_ned()
        for _ in range(3):  # UDP may lose one; the target is idempotent
            v.send_setpoint(pos_ned_m=target)


def for_heartbeat(autopilot: int) -> Autopilot:
    """Adapter for a HEARTBEAT ``autopilot`` field (MAV_AUTOPILOT)."""
    if autopilot == mav.MAV_AUTOPILOT_PX4:
        return PX4()
    if autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ArduPilot()
    return Autopilot()


def by_name(name: str) -> Autopilot:
    """Adapter by configured name: ``px4`` or ``ardupilot``."""
    key = name.strip().lower()
    if key == "px4":
        return PX4()
    if key in ("ardupilot", "arducopter", "apm"):
        return ArduPilot()
    raise ValueError(f"unknown autopilot {name!r} (expected px4 or ardupilot)")

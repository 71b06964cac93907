"""One vehicle's commands, parameters and setpoints: what goes from the station to it.

The other half of :class:`gcs_formation.mavlink.vehicle.Vehicle` (its telemetry, liveness and
streams are in :mod:`gcs_formation.mavlink.vehicle`): :class:`VehicleCommands` is a mixin the
vehicle is built from, holding the state only these methods use (the command channel, the
parameter and TIMESYNC waiters, the setpoint counters). Commands are awaited on their
``COMMAND_ACK`` (``CommandRejected`` / ``CommandTimeout``), parameters on their
``PARAM_VALUE``; the flight procedures that differ between PX4 and ArduPilot are the
adapter's (:mod:`gcs_formation.mavlink.autopilots`).
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from gcs_formation.errors import (
    CommandRejected,
    CommandTimeout,
    SafetyError,
    VehicleError,
    VehicleTimeout,
)
from gcs_formation.mavlink import autopilots
from gcs_formation.mavlink.commands import CommandAck, CommandChannel
from gcs_formation.mavlink.dialect import mav
from gcs_formation.mavlink.telemetry import Vec3

if TYPE_CHECKING:
    import numpy as np

    from gcs_formation.mavlink.autopilots import Autopilot
    from gcs_formation.mavlink.link import Link
    from gcs_formation.mavlink.telemetry import Telemetry

# The vehicle's logger: these are the vehicle's warnings, as they always were.
log = logging.getLogger("gcs_formation.mavlink.vehicle")

#: The station's "time since boot" for the setpoints it sends (``time_boot_ms``; also the
#: epoch of ``batch.SetpointBatch``'s frames).
_T0 = time.monotonic()


class VehicleCommands:
    """Commands, parameters and setpoints of one vehicle (a mixin of ``Vehicle``)."""

    if TYPE_CHECKING:   # provided by the Vehicle
        link: Link
        sysid: int
        compid: int
        name: str
        autopilot: Autopilot
        telemetry_rate_hz: float
        max_speed_mps: float | None
        max_accel_mps2: float | None

        @property
        def telemetry(self) -> Telemetry: ...
        def _raise_if_failed(self) -> None: ...
        def hold_setpoint_ned(self) -> Vec3: ...
        async def wait_for(self, predicate: Callable[[Telemetry], bool], timeout_s: float,
                           what: str) -> Telemetry: ...

    def _init_commands(self, command_timeout_s: float, command_retries: int) -> None:
        """This half's state (called once by ``Vehicle.__init__``)."""
        self._setpoints_sent = 0
        self._setpoints_dropped = 0
        self._setpoint_counts: list[tuple[np.ndarray, np.ndarray, int]] = []
        self.warnings: list[str] = []
        self._param_waiters: dict[str, list[asyncio.Future[tuple[float, int]]]] = {}
        self._timesync: dict[int, asyncio.Future[float]] = {}   # ts1 (ns) -> answer time
        self.commands = CommandChannel(
            self._send, vehicle=self.name, target_system=self.sysid,
            target_component=self.compid, station_sysid=self.link.sysid,
            station_compid=self.link.compid, timeout_s=command_timeout_s,
            retries=command_retries)

    def _send(self, msg: Any) -> bool:
        return self.link.send(self.sysid, msg)

    async def request_streams(self) -> None:
        """Ask for the adapter's message intervals and one-shot messages (refusals logged)."""
        for msg_id, rate in self.autopilot.intervals:
            try:
                await self.set_message_interval(msg_id, rate or self.telemetry_rate_hz)
            except (CommandRejected, CommandTimeout) as exc:
                self.warnings.append(str(exc))
                log.warning("%s", exc)
        for msg_id in self.autopilot.one_shot:
            try:
                await self.request_message(msg_id)
            except (CommandRejected, CommandTimeout) as exc:
                self.warnings.append(str(exc))
                log.info("%s", exc)


    # ----------------------------------------------------------------- commands
    async def command(self, command: int, *params: float, timeout_s: float | None = None,
                      retries: int | None = None) -> CommandAck:
        """COMMAND_LONG to (sysid, compid 1) awaited on its COMMAND_ACK (with retries)."""
        self._raise_if_failed()
        return await self.commands.send(command, tuple(params), timeout_s=timeout_s,
                                        retries=retries)

    async def arm(self, *, force: bool = False) -> CommandAck:
        """Arm (MAV_CMD_COMPONENT_ARM_DISARM 1; ``force`` adds the 21196 magic)."""
        return await self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196 if force else 0)

    async def disarm(self, *, force: bool = False) -> CommandAck:
        """Disarm (``force`` also in the air: the vehicle falls)."""
        return await self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196 if force else 0)

    async def set_mode(self, name: str, *, wait_s: float | None = 3.0) -> CommandAck:
        """DO_SET_MODE by the autopilot's mode name; waits for the HEARTBEAT to show it."""
        params = self.autopilot.set_mode_params(name, self.name)
        ack = await self.command(mav.MAV_CMD_DO_SET_MODE, *params)
        if wait_s:
            target = self.autopilot.canonical(name)
            await self.wait_for(lambda t: t.mode == target, wait_s, f"mode {target}")
        return ack

    async def takeoff(self, alt_m: float, *, wait: bool = True, timeout_s: float = 60.0) -> None:
        """Take off to ``alt_m`` above where the vehicle stands (PX4: its local position; ArduPilot:
        the home it sets where it arms), the adapter's way; with ``wait``, until there."""
        if not (math.isfinite(alt_m) and alt_m > 0):
            raise SafetyError(f"{self.name}: takeoff altitude must be a positive number "
                              f"(got {alt_m})")
        await self.autopilot.takeoff(self, alt_m, wait=wait, timeout_s=timeout_s)

    async def land(self) -> CommandAck:
        """MAV_CMD_NAV_LAND where the vehicle is."""
        nan = float("nan")
        return await self.command(mav.MAV_CMD_NAV_LAND, 0, 0, 0, nan, nan, nan, nan)

    async def rtl(self) -> CommandAck:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH."""
        return await self.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)

    async def hold(self) -> None:
        """Hold position; call this *before* stopping a setpoint stream (PX4: AUTO.LOITER;
        ArduPilot: a GUIDED position target at the current position)."""
        await self.autopilot.hold(self)

    async def start_offboard(self, *, timeout_s: float = 3.0, prime: bool = True) -> None:
        """Enter the mode in which setpoints are obeyed (PX4 OFFBOARD; ArduPilot GUIDED).

        PX4 refuses OFFBOARD without a setpoint stream: with ``prime`` this streams a hold
        setpoint (current position, zero velocity) at 20 Hz for 0.5 s and during the mode
        command; pass ``prime=False`` when the caller is already streaming its own. Either way
        the caller must stream at ≥ 2 Hz once this returns."""
        await self.autopilot.start_offboard(self, timeout_s, prime)

    start_guided = start_offboard

    @property
    def in_offboard(self) -> bool:
        """True when the last HEARTBEAT shows the mode in which setpoints are obeyed."""
        return self.autopilot.is_offboard(self.telemetry.mode)

    async def set_message_interval(self, msg_id: int, rate_hz: float) -> CommandAck:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``rate_hz`` > 0, 0 = default, < 0 = stop."""
        interval_us = 1e6 / rate_hz if rate_hz > 0 else (0 if rate_hz == 0 else -1)
        return await self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)

    async def round_trip_s(self, *, count: int = 5, timeout_s: float = 0.5) -> float | None:
        """The link's round trip (monotonic s): the fastest of ``count`` TIMESYNC exchanges
        (PX4 and ArduPilot answer a TIMESYNC whose ``tc1`` is 0, echoing ``ts1``); None when
        none was answered. Half of it is the one-way latency the setpoints travel with."""
        best: float | None = None
        loop = asyncio.get_running_loop()
        for _ in range(count):
            ts1 = time.monotonic_ns()
            fut: asyncio.Future[float] = loop.create_future()
            self._timesync[ts1] = fut   # before sending
            sent = time.monotonic()
            self._send(mav.MAVLink_timesync_message(0, ts1))
            try:
                got = await asyncio.wait_for(fut, timeout_s)
            except TimeoutError:
                continue
            finally:
                self._timesync.pop(ts1, None)
            rtt = got - sent
            best = rtt if best is None else min(best, rtt)
        return best

    async def request_message(self, msg_id: int) -> CommandAck:
        """MAV_CMD_REQUEST_MESSAGE: ask for one message now."""
        return await self.command(mav.MAV_CMD_REQUEST_MESSAGE, msg_id)

    # ----------------------------------------------------------------- parameters
    def _on_param(self, msg: Any) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
        name = name.rstrip("\x00")
        for fut in self._param_waiters.pop(name, []):
            if not fut.done():
                fut.set_result((msg.param_value, msg.param_type))

    def _decode_param(self, value: float, ptype: int) -> float | int:
        if ptype == mav.MAV_PARAM_TYPE_REAL32:
            return float(value)
        if self.autopilot.name == "px4":  # PX4 sends integer bits inside the float field
            return int(struct.unpack("<i", struct.pack("<f", value))[0])
        return int(value)

    async def _param_exchange(self, name: str, build: Callable[[], Any], timeout_s: float,
                              retries: int) -> tuple[float, int]:
        if len(name) > 16:
            raise VehicleError(f"parameter name {name!r} is longer than 16 characters",
                               vehicle=self.name)
        for _ in range(retries + 1):
            self._raise_if_failed()
            fut: asyncio.Future[tuple[float, int]] = asyncio.get_running_loop().create_future()
            self._param_waiters.setdefault(name, []).append(fut)  # before sending
            self._send(build())
            try:
                return await asyncio.wait_for(fut, timeout_s)
            except TimeoutError:
                continue
        raise VehicleTimeout(f"parameter {name}: no PARAM_VALUE after {retries + 1} attempts",
                             vehicle=self.name)

    async def get_param(self, name: str, *, timeout_s: float = 1.0,
                        retries: int = 3) -> float | int:
        """Read one parameter (PARAM_REQUEST_READ → PARAM_VALUE)."""
        value, ptype = await self._param_exchange(
            name, lambda: mav.MAVLink_param_request_read_message(
                self.sysid, self.compid, name.encode(), -1), timeout_s, retries)
        return self._decode_param(value, ptype)

    async def set_param(self, name: str, value: float | int, *, timeout_s: float = 1.0,
                        retries: int = 3) -> float | int:
        """Write one parameter (PARAM_SET, REAL32 for a float, INT32 for an int) and return
        the value the vehicle echoes; ``VehicleError`` if the echo differs."""
        if isinstance(value, float):
            ptype, wire = mav.MAV_PARAM_TYPE_REAL32, value
            if not math.isfinite(value):
                raise SafetyError(f"{self.name}: parameter {name} = {value} is not finite")
        else:
            ptype = mav.MAV_PARAM_TYPE_INT32
            wire = (struct.unpack("<f", struct.pack("<i", int(value)))[0]
                    if self.autopilot.name == "px4" else float(value))
        got, gtype = await self._param_exchange(
            name, lambda: mav.MAVLink_param_set_message(
                self.sysid, self.compid, name.encode(), wire, ptype), timeout_s, retries)
        echoed = self._decode_param(got, gtype)
        if (abs(float(echoed) - float(value)) > 1e-6 * max(1.0, abs(float(value)))):
            raise VehicleError(f"parameter {name}: set {value}, vehicle kept {echoed}",
                               vehicle=self.name)
        return echoed

    # ----------------------------------------------------------------- setpoints
    def send_setpoint(self, pos_ned_m: Vec3 | Any = None, vel_ned_mps: Vec3 | Any = None,
                      acc_ned_mps2: Vec3 | Any = None) -> bool:
        """Send one SET_POSITION_TARGET_LOCAL_NED (frame LOCAL_NED, to compid 1).

        Each argument is a 3-sequence in NED SI units or ``None`` (that group is ignored by the
        type_mask; yaw is never commanded). Raises ``SafetyError`` and sends nothing on NaN/inf,
        on a combination the autopilot mishandles, or beyond ``max_speed_mps``/``max_accel_mps2``.
        Returns False if the link dropped it (no route yet, buffer full).
        """
        groups = []
        for label, value in (("position", pos_ned_m), ("velocity", vel_ned_mps),
                             ("acceleration", acc_ned_mps2)):
            if value is None:
                groups.append(None)
                continue
            try:
                vec = tuple(float(x) for x in value)
            except (TypeError, ValueError):
                raise SafetyError(f"{self.name}: setpoint {label} {value!r} is not 3 numbers") \
                    from None
            if len(vec) != 3 or not all(math.isfinite(x) for x in vec):
                raise SafetyError(f"{self.name}: refusing setpoint with {label} {vec} "
                                  "(not 3 finite numbers)")
            groups.append(vec)
        pos, vel, acc = groups
        self.autopilot.check_setpoint(pos is not None, vel is not None, acc is not None,
                                      self.name)
        self.check_limits(vel, acc)
        mask = autopilots.type_mask(pos is not None, vel is not None, acc is not None)
        z = (0.0, 0.0, 0.0)
        msg = mav.MAVLink_set_position_target_local_ned_message(
            int((time.monotonic() - _T0) * 1000) & 0xFFFFFFFF, self.sysid, self.compid,
            mav.MAV_FRAME_LOCAL_NED, mask, *(pos or z), *(vel or z), *(acc or z), 0.0, 0.0)
        ok = self.link.send(self.sysid, msg)
        self.count_setpoint(ok)
        return ok

    def check_limits(self, vel: Any, acc: Any) -> None:
        """``SafetyError`` when a setpoint's speed or acceleration passes this vehicle's hard
        limits (``max_speed_mps`` / ``max_accel_mps2``)."""
        if vel is not None and self.max_speed_mps is not None:
            speed = math.hypot(*vel)
            if speed > self.max_speed_mps * (1 + 1e-9):
                raise SafetyError(f"{self.name}: refusing setpoint speed {speed:.3f} m/s "
                                  f"> limit {self.max_speed_mps:g} m/s")
        if acc is not None and self.max_accel_mps2 is not None:
            norm = math.hypot(*acc)
            if norm > self.max_accel_mps2 * (1 + 1e-9):
                raise SafetyError(f"{self.name}: refusing setpoint acceleration {norm:.3f} "
                                  f"m/s² > limit {self.max_accel_mps2:g} m/s²")

    def add_setpoint_counts(self, sent: np.ndarray, dropped: np.ndarray, row: int) -> None:
        """Count the setpoints another sender (``batch.SetpointBatch``) keeps at ``row`` of
        its ``sent`` and ``dropped`` arrays as this vehicle's too (in :meth:`stats`)."""
        self._setpoint_counts.append((sent, dropped, row))

    def count_setpoint(self, sent: bool) -> None:
        """Count one setpoint sent (or dropped by the link), whoever built its frame."""
        if sent:
            self._setpoints_sent += 1
        else:
            self._setpoints_dropped += 1


"""One vehicle (one sysid on one link): latest telemetry, streams, commands, setpoints.

    async with Link("udpin://0.0.0.0:14540") as link:
        async with Vehicle(link, sysid=1, name="uav1") as uav:
            await uav.connect(timeout_s=30)          # VehicleTimeout names it if silent
            print(uav.telemetry.local_position)      # frozen snapshot, receive times inside
            await uav.takeoff(5.0)                   # the PX4 or the ArduPilot way
            await uav.start_offboard()               # OFFBOARD / GUIDED
            uav.send_setpoint(acc_ned_mps2=(0.0, 0.5, 0.0))
            await uav.hold()                         # before the setpoint stream stops

``Vehicle`` is an async context manager owning its liveness task. Telemetry iterators
(:meth:`Vehicle.stream`) are bounded (the oldest item is dropped and counted) and raise when the
link dies (``LinkError``), when the vehicle is lost (``VehicleTimeout``, heartbeat older than
``lost_after_s``) or when another peer claims the same sysid (``VehicleError``).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import struct
import time
import weakref
from collections import deque
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from gcs_formation.errors import (
    CommandRejected,
    CommandTimeout,
    SafetyError,
    VehicleError,
    VehicleTimeout,
)
from gcs_formation.mavlink import autopilots
from gcs_formation.mavlink.autopilots import Autopilot
from gcs_formation.mavlink.codec import mav
from gcs_formation.mavlink.commands import CommandAck, CommandChannel
from gcs_formation.mavlink.link import Link
from gcs_formation.mavlink.sinks import PositionSink
from gcs_formation.mavlink.telemetry import (
    HANDLERS,
    PARTS,
    LocalPosition,
    Status,
    Telemetry,
    Vec3,
)

if TYPE_CHECKING:
    import numpy as np

log = logging.getLogger(__name__)

_T0 = time.monotonic()
_LPN = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED


def _restamp_status(parts: dict[str, Any], msg: Any, received_s: float) -> None:
    """A HEARTBEAT equal to the last one: the status part as it was, received now."""
    status = parts.get("status")
    if status is not None:
        parts["status"] = dataclasses.replace(status, received_s=received_s)


@dataclass(frozen=True)
class VehicleStats:
    """Counters of one vehicle."""

    messages: int
    stream_dropped: int
    setpoints_sent: int
    setpoints_dropped: int
    heartbeat_age_s: float | None


class _Queue:
    """A bounded queue that drops its oldest item (counted) and can be failed."""

    def __init__(self, maxsize: int):
        self.items: deque[Any] = deque(maxlen=maxsize)
        self.dropped = 0
        self.error: BaseException | None = None
        self._waiter: asyncio.Future[None] | None = None

    def push(self, item: Any) -> None:
        if len(self.items) == self.items.maxlen:
            self.dropped += 1
        self.items.append(item)
        self._wake()

    def fail(self, exc: BaseException) -> None:
        self.error = exc
        self._wake()

    def _wake(self) -> None:
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    async def get(self) -> Any:
        while not self.items:
            if self.error is not None:
                raise self.error
            self._waiter = asyncio.get_running_loop().create_future()
            await self._waiter
        return self.items.popleft()


class _LivenessWatch:
    """Every open vehicle's HEARTBEAT age, checked by one task per event loop: hundreds of
    vehicles need one timer, not hundreds of tasks waking four times a second."""

    @classmethod
    def of_running_loop(cls) -> _LivenessWatch:
        loop = asyncio.get_running_loop()
        watch = _WATCHES.get(loop)
        if watch is None:
            _WATCHES[loop] = watch = cls()
        return watch

    def __init__(self) -> None:
        self.vehicles: dict[Vehicle, None] = {}
        self._task: asyncio.Task[None] | None = None

    def add(self, v: Vehicle) -> None:
        self.vehicles[v] = None
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run(),
                                                                name="vehicle liveness")

    def discard(self, v: Vehicle) -> None:
        self.vehicles.pop(v, None)
        if not self.vehicles and self._task is not None:
            self._task.cancel()
            self._task = None

    async def _run(self) -> None:
        while self.vehicles:
            await asyncio.sleep(min(v.liveness_period_s for v in self.vehicles))
            for v in list(self.vehicles):
                try:
                    v.check_liveness()
                except Exception:
                    log.exception("%s: liveness check failed", v.name)


_WATCHES: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, _LivenessWatch] = \
    weakref.WeakKeyDictionary()


class Vehicle:
    """A vehicle on a :class:`Link` by sysid. See the module docstring.

    ``autopilot``: ``"px4"``, ``"ardupilot"`` or ``None`` (from the HEARTBEAT). ``compid``: the
    autopilot's component (1), the only one telemetry is read from and commands go to.
    ``telemetry_rate_hz``: rate asked for LOCAL_POSITION_NED (the loop rate).
    ``max_speed_mps``/``max_accel_mps2``: optional hard limits :meth:`send_setpoint` refuses
    beyond (the station clamps before; this is the last line).
    """

    def __init__(self, link: Link, sysid: int, *, name: str | None = None, compid: int = 1,
                 autopilot: str | None = None, lost_after_s: float = 3.0,
                 command_timeout_s: float = 0.5, command_retries: int = 3,
                 telemetry_rate_hz: float = 50.0, queue_size: int = 64,
                 max_speed_mps: float | None = None, max_accel_mps2: float | None = None):
        self.link = link
        self.sysid = sysid
        self.compid = compid
        self.name = name or f"sysid {sysid} on {link.spec.url}"
        self.lost_after_s = lost_after_s
        self.telemetry_rate_hz = telemetry_rate_hz
        self.queue_size = queue_size
        self.max_speed_mps = max_speed_mps
        self.max_accel_mps2 = max_accel_mps2
        try:
            self._configured = autopilots.by_name(autopilot) if autopilot else None
        except ValueError as exc:
            raise VehicleError(str(exc), vehicle=self.name) from None
        self.autopilot: Autopilot = self._configured or Autopilot()
        self._parts: dict[str, Any] = dict.fromkeys(PARTS)
        self._snapshot: Telemetry | None = Telemetry(sysid=sysid, compid=compid)
        self._last_heartbeat_s: float | None = None
        self._messages = 0
        self._setpoints_sent = 0
        self._setpoints_dropped = 0
        self._setpoint_counts: list[tuple[np.ndarray, np.ndarray, int]] = []
        self._heartbeat_key: tuple[int, ...] | None = None   # the last HEARTBEAT's fields
        self._dropped_closed = 0
        self._subs: dict[str | None, list[_Queue]] = {}
        self._update_waiters: list[asyncio.Future[None]] = []
        self._fatal: BaseException | None = None     # link died / sysid conflict
        self._lost: VehicleTimeout | None = None      # heartbeat too old (may come back)
        self._entered = False
        self.warnings: list[str] = []
        self._param_waiters: dict[str, list[asyncio.Future[tuple[float, int]]]] = {}
        self._timesync: dict[int, asyncio.Future[float]] = {}   # ts1 (ns) -> answer time
        self._table: Any = None      # batch.PositionTable, when the station uses one
        self._row = -1
        self._lp_count = 0            # the table row's count when last read
        self._count_base = 0          # ... and when it became this vehicle's
        self._watching = False        # the link calls us for every position (see _watch)
        #: msgid -> (its telemetry update, the latest message, received_s) not applied yet.
        self._pending: dict[int, tuple[Any, Any, float]] = {}
        self._status_table: Any = None   # batch.StatusTable, when the station uses one
        self._status_row = -1
        self.commands = CommandChannel(
            self._send, vehicle=self.name, target_system=sysid, target_component=compid,
            station_sysid=link.sysid, station_compid=link.compid,
            timeout_s=command_timeout_s, retries=command_retries)

    # ----------------------------------------------------------------- lifecycle
    async def __aenter__(self) -> Vehicle:
        if self._entered:
            raise RuntimeError(f"vehicle {self.name} is not re-entrant")
        self._entered = True
        self.link.attach(self.sysid, self.name, self)
        _LivenessWatch.of_running_loop().add(self)
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        _LivenessWatch.of_running_loop().discard(self)
        self.link.detach(self.sysid, self)
        closed = VehicleError("vehicle closed", vehicle=self.name)
        for queues in self._subs.values():
            for q in queues:
                q.fail(closed)
        self.commands.fail(closed)

    # ----------------------------------------------------------------- link callbacks
    def on_message(self, msg: Any, received_s: float) -> None:
        """Called by the link for every message from this sysid."""
        if msg.get_srcComponent() != self.compid:
            return
        msg_id = msg.get_msgId()
        if msg_id == _LPN and self._table is not None:
            # The loop reads the table; the LocalPosition object is built only when someone
            # reads this vehicle's snapshot (or subscribes). Counted by the table.
            self._table.write(self._row, msg, received_s)
            if self._subs or self._update_waiters:
                self._publish(("local_position",))
            return
        self._messages += 1
        if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
            key = (msg.custom_mode, msg.type, msg.autopilot, msg.base_mode, msg.system_status)
            if (key == self._heartbeat_key and self._lost is None and not self._subs
                    and not self._update_waiters):
                # The same as the last one (nearly every HEARTBEAT, at 10 Hz a vehicle): only
                # its time is news; the status part takes it when someone reads it.
                self._last_heartbeat_s = received_s
                pending = self._pending
                pending.pop(msg_id, None)
                pending[msg_id] = (_restamp_status, msg, received_s)
                self._snapshot = None
                return
            self._heartbeat_key = key
            self._on_heartbeat(msg, received_s)
            if self._status_table is not None:
                self._write_status()
            parts: tuple[str, ...] = ("status",)
        elif msg_id == mav.MAVLINK_MSG_ID_COMMAND_ACK:
            self.commands.on_ack(msg)
            return
        elif msg_id == mav.MAVLINK_MSG_ID_PARAM_VALUE:
            self._on_param(msg)
            return
        elif msg_id == mav.MAVLINK_MSG_ID_TIMESYNC:
            fut = self._timesync.pop(msg.ts1, None) if msg.tc1 != 0 else None
            if fut is not None and not fut.done():
                fut.set_result(received_s)
            return
        else:
            entry = HANDLERS.get(msg_id)
            if entry is None:
                return
            parts, update = entry
            if msg_id == mav.MAVLINK_MSG_ID_SYS_STATUS and self._status_table is not None:
                # As telemetry's Battery reads it (-1: not reported).
                self._status_table.battery_pct[self._status_row] = (
                    math.nan if msg.battery_remaining == -1 else float(msg.battery_remaining))
            self._snapshot = None  # rebuilt on the next read
            if not self._subs and not self._update_waiters:
                # Nobody waits for it: keep the message, build its part when someone reads
                # it (hundreds of vehicles send thousands of these a second, read rarely).
                pending = self._pending
                pending.pop(msg_id, None)   # re-inserted: applied in arrival order
                pending[msg_id] = (update, msg, received_s)
                return
            self._materialise()
            update(self._parts, msg, received_s)
        self._snapshot = None  # rebuilt on the next read
        self._publish(parts)

    def use_table(self, table: Any, row: int) -> None:
        """Write every LOCAL_POSITION_NED into ``table`` (a ``batch.PositionTable``) at
        ``row`` as well: the many-vehicle loop reads positions from there."""
        self._materialise()
        self._messages += self._table_positions()
        self._table, self._row = table, row
        self._count_base = self._lp_count = int(table.count[row])
        self.link.add_position_sink(self.sysid, PositionSink(
            self.compid, table, row, self._position_written, self._position_superseded))
        lp = self._parts.get("local_position")
        if lp is not None:
            table.data[row] = (*lp.pos_ned_m, *lp.vel_ned_mps, lp.time_boot_ms, lp.received_s)

    def use_status_table(self, table: Any, row: int) -> None:
        """Keep row ``row`` of ``table`` (a ``batch.StatusTable``) up to date: the setpoint
        mode from every HEARTBEAT, the battery from every SYS_STATUS."""
        self._status_table, self._status_row = table, row
        self._write_status()
        battery = self.part("battery")
        if battery is not None and battery.remaining_pct is not None:
            table.battery_pct[row] = battery.remaining_pct

    def _write_status(self) -> None:
        status = self._parts["status"]
        if status is not None:
            t, row = self._status_table, self._status_row
            t.setpoint_mode[row] = 1 if self.autopilot.is_offboard(status.mode) else 0
            t.mode[row] = status.mode

    def _position_written(self, received_s: float) -> None:
        # Counted by the table; the C walk calls this only while someone watches.
        if self._subs or self._update_waiters:
            self._publish(("local_position",))

    def _table_positions(self) -> int:
        """The positions written into this vehicle's table row since ``use_table``."""
        if self._table is None:
            return 0
        return int(self._table.count[self._row]) - self._count_base

    def _watch(self) -> None:
        """Tell the link whether this vehicle wants a call for every position it writes
        into the table (subscribers or waiters), or only reads the table when asked."""
        want = bool(self._subs) or bool(self._update_waiters)
        if want != self._watching:
            self._watching = want
            self.link.watch_positions(self.sysid, want)

    def _position_superseded(self) -> None:
        self._messages += 1

    def _materialise(self) -> None:
        if self._pending:
            self._apply_pending()
        table = self._table
        if table is not None and table.count[self._row] != self._lp_count:
            # the table holds a newer LOCAL_POSITION_NED
            d = table.data[self._row]
            self._parts["local_position"] = LocalPosition(
                (float(d[0]), float(d[1]), float(d[2])), (float(d[3]), float(d[4]), float(d[5])),
                int(d[6]), float(d[7]))
            self._lp_count = int(table.count[self._row])
            self._snapshot = None

    def _apply_pending(self) -> None:
        pending, self._pending = self._pending, {}
        for update, msg, received_s in pending.values():
            update(self._parts, msg, received_s)

    def part(self, name: str) -> Any:
        """The latest of one telemetry part (a :data:`PARTS` name), without building the
        whole snapshot (the per-tick reads of a many-vehicle loop)."""
        if name == "local_position":
            self._materialise()
        elif self._pending:
            self._apply_pending()
        return self._parts[name]

    def _on_heartbeat(self, msg: Any, now: float) -> None:
        if self._last_heartbeat_s is None and self._configured is None:
            self.autopilot = autopilots.for_heartbeat(msg.autopilot)
        self._last_heartbeat_s = now
        if self._lost is not None:
            log.info("%s: heartbeat is back", self.name)
            self._lost = None
        armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        self._parts["status"] = Status(
            mav_type=msg.type, autopilot=msg.autopilot, base_mode=msg.base_mode,
            custom_mode=msg.custom_mode,
            mode=self.autopilot.mode_name(msg.base_mode, msg.custom_mode),
            armed=armed, system_status=msg.system_status, received_s=now)

    def _publish(self, parts: tuple[str, ...]) -> None:
        if not self._subs and not self._update_waiters:
            return
        self._materialise()
        for part in parts:
            for q in self._subs.get(part, ()):
                q.push(self._parts[part])
        full = self._subs.get(None)
        if full:
            t = self.telemetry
            for q in full:
                q.push(t)
        waiters, self._update_waiters = self._update_waiters, []
        for f in waiters:
            if not f.done():
                f.set_result(None)
        if waiters:
            self._watch()

    def on_link_error(self, exc: BaseException) -> None:
        """Called by the link when it dies or sees a sysid conflict: permanent."""
        if self._fatal is None:
            self._fatal = exc
        self._fail_all(exc)

    def _fail_all(self, exc: BaseException) -> None:
        for queues in self._subs.values():
            for q in queues:
                q.fail(exc)
        if not isinstance(exc, VehicleTimeout):
            self.commands.fail(exc)
        waiters, self._update_waiters = self._update_waiters, []
        for f in waiters:
            if not f.done():
                f.set_exception(exc)
        if waiters:
            self._watch()

    @property
    def liveness_period_s(self) -> float:
        """How often the HEARTBEAT age is checked against ``lost_after_s``."""
        return min(0.25, self.lost_after_s / 4)

    def check_liveness(self) -> None:
        """Declare the vehicle lost (``VehicleTimeout`` to every waiter) when its last
        HEARTBEAT is older than ``lost_after_s``; called by :class:`_LivenessWatch`."""
        age = self.heartbeat_age_s()
        if age is not None and age > self.lost_after_s and self._lost is None:
            self._lost = VehicleTimeout(
                f"lost: no HEARTBEAT for {age:.1f} s on {self.link.spec.url}",
                vehicle=self.name)
            log.warning("%s", self._lost)
            self._fail_all(self._lost)

    def _send(self, msg: Any) -> bool:
        return self.link.send(self.sysid, msg)

    # ----------------------------------------------------------------- telemetry
    @property
    def telemetry(self) -> Telemetry:
        """The latest snapshot (frozen; a new one after every message, built when read)."""
        self._materialise()   # drops the snapshot when the table row holds a newer position
        snap = self._snapshot
        if snap is None:
            snap = self._snapshot = Telemetry(self.sysid, self.compid, **self._parts)
        return snap

    def heartbeat_age_s(self, now: float | None = None) -> float | None:
        """Seconds since the last HEARTBEAT (monotonic clock), ``None`` before the first."""
        if self._last_heartbeat_s is None:
            return None
        return (time.monotonic() if now is None else now) - self._last_heartbeat_s

    @property
    def connected(self) -> bool:
        """A HEARTBEAT arrived within ``lost_after_s`` and the link is alive."""
        age = self.heartbeat_age_s()
        return age is not None and age <= self.lost_after_s and self._fatal is None

    def _raise_if_failed(self) -> None:
        if self._fatal is not None:
            raise self._fatal

    async def wait_for(self, predicate: Callable[[Telemetry], bool], timeout_s: float,
                       what: str) -> Telemetry:
        """Wait until ``predicate(snapshot)`` holds; ``VehicleTimeout`` naming ``what`` if not."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._raise_if_failed()
            if predicate(self.telemetry):
                return self.telemetry
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise VehicleTimeout(f"timed out after {timeout_s:g} s waiting for {what}",
                                     vehicle=self.name)
            fut = asyncio.get_running_loop().create_future()
            self._update_waiters.append(fut)
            self._watch()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(fut, remaining)

    async def connect(self, timeout_s: float = 30.0, *, request_streams: bool = True) -> Telemetry:
        """Wait for the first HEARTBEAT, pick the adapter, ask for the telemetry streams.

        Raises ``VehicleTimeout`` naming the vehicle, sysid and URL when nothing arrives.
        """
        try:
            await self.wait_for(lambda t: t.status is not None, timeout_s, "HEARTBEAT")
        except VehicleTimeout:
            raise VehicleTimeout(
                f"no HEARTBEAT from sysid {self.sysid} (compid {self.compid}) on "
                f"{self.link.spec.url} within {timeout_s:g} s ({self.link.describe_silence()})",
                vehicle=self.name) from None
        status = self.telemetry.status
        assert status is not None
        if self._configured is not None:
            actual = autopilots.for_heartbeat(status.autopilot)
            if actual.name not in ("generic", self._configured.name):
                raise VehicleError(
                    f"configured as {self._configured.name} but its HEARTBEAT says "
                    f"{actual.name}", vehicle=self.name)
        if request_streams:
            await self.request_streams()
        return self.telemetry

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

    async def wait_origin(self, timeout_s: float = 10.0) -> Telemetry:
        """Wait until the EKF origin is known (GPS_GLOBAL_ORIGIN or HOME_POSITION)."""
        return await self.wait_for(lambda t: t.origin is not None, timeout_s,
                                   "the EKF origin (GPS_GLOBAL_ORIGIN / HOME_POSITION)")

    async def stream(self, part: str | None = None, maxsize: int | None = None
                     ) -> AsyncIterator[Any]:
        """Yield every update of ``part`` (a :data:`PARTS` name) or, with ``None``, every new
        :class:`Telemetry` snapshot. Bounded: when the consumer lags the oldest is dropped."""
        if part is not None and part not in PARTS:
            raise ValueError(f"unknown telemetry part {part!r} (one of {', '.join(PARTS)})")
        self._raise_if_failed()
        if self._lost is not None:
            raise self._lost
        q = _Queue(maxsize or self.queue_size)
        self._subs.setdefault(part, []).append(q)
        self._watch()
        try:
            while True:
                yield await q.get()
        finally:
            queues = self._subs[part]
            queues.remove(q)
            if not queues:
                del self._subs[part]   # so that "not self._subs" means nobody subscribes
            self._dropped_closed += q.dropped
            self._watch()

    def stats(self) -> VehicleStats:
        """Counters so far."""
        live = sum(q.dropped for qs in self._subs.values() for q in qs)
        return VehicleStats(messages=self._messages + self._table_positions(),
                            stream_dropped=live + self._dropped_closed,
                            setpoints_sent=self._setpoints_sent + sum(
                                int(s[r]) for s, _, r in self._setpoint_counts),
                            setpoints_dropped=self._setpoints_dropped + sum(
                                int(d[r]) for _, d, r in self._setpoint_counts),
                            heartbeat_age_s=self.heartbeat_age_s())

    def altitude_above_home_m(self) -> float | None:
        """Height above home from LOCAL_POSITION_NED and HOME_POSITION (else relative alt)."""
        t = self.telemetry
        if t.local_position is not None:
            home_d = t.home.pos_ned_m[2] if t.home is not None else 0.0
            return home_d - t.local_position.pos_ned_m[2]
        if t.global_position is not None:
            return t.global_position.relative_alt_m
        return None

    def hold_setpoint_ned(self) -> Vec3:
        """The current local position (NED m), for a hold target; ``VehicleError`` if unknown."""
        lp = self.telemetry.local_position
        if lp is None:
            raise VehicleError("no LOCAL_POSITION_NED yet: cannot hold in place",
                               vehicle=self.name)
        return lp.pos_ned_m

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
        """Take off to ``alt_m`` above home, the adapter's way; with ``wait``, until there."""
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


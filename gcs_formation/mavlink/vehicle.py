"""One vehicle (one sysid on one link): latest telemetry, streams, commands, setpoints.

    async with Link("udpin://0.0.0.0:14540") as link:
        async with Vehicle(link, sysid=1, name="uav1") as uav:
            await uav.connect(timeout_s=30)          # VehicleTimeout names it if silent
            print(uav.telemetry.local_position)      # frozen snapshot, receive times inside
            await uav.takeoff(5.0)                   # the PX4 or the ArduPilot way
            await uav.start_offboard()               # OFFBOARD / GUIDED
            uav.send_setpoint(acc_ned_mps2=(0.0, 0.5, 0.0))
            await uav.hold()                         # before the setpoint stream stops

This module is the telemetry half: what the vehicle sends, kept as its latest snapshot and
streamed; its commands, parameters and setpoints are the other half,
:class:`~gcs_formation.mavlink.vehicle_commands.VehicleCommands`, which ``Vehicle`` is built
from (the queues and the liveness timer are in :mod:`gcs_formation.mavlink.streams`).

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
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any

from gcs_formation.errors import VehicleError, VehicleTimeout
from gcs_formation.mavlink import autopilots
from gcs_formation.mavlink.autopilots import Autopilot
from gcs_formation.mavlink.dialect import mav
from gcs_formation.mavlink.link import Link
from gcs_formation.mavlink.sinks import PositionSink
from gcs_formation.mavlink.streams import LivenessWatch, StreamQueue
from gcs_formation.mavlink.telemetry import (
    HANDLERS,
    PARTS,
    LocalPosition,
    Status,
    Telemetry,
    Vec3,
)
from gcs_formation.mavlink.vehicle_commands import VehicleCommands

log = logging.getLogger(__name__)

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


class Vehicle(VehicleCommands):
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
        self._heartbeat_key: tuple[int, ...] | None = None   # the last HEARTBEAT's fields
        self._dropped_closed = 0
        self._subs: dict[str | None, list[StreamQueue]] = {}
        self._update_waiters: list[asyncio.Future[None]] = []
        self._fatal: BaseException | None = None     # link died / sysid conflict
        self._lost: VehicleTimeout | None = None      # heartbeat too old (may come back)
        self._entered = False
        self._table: Any = None      # batch.PositionTable, when the station uses one
        self._row = -1
        self._lp_count = 0            # the table row's count when last read
        self._count_base = 0          # ... and when it became this vehicle's
        self._watching = False        # the link calls us for every position (see _watch)
        #: msgid -> (its telemetry update, the latest message, received_s) not applied yet.
        self._pending: dict[int, tuple[Any, Any, float]] = {}
        self._status_table: Any = None   # batch.StatusTable, when the station uses one
        self._status_row = -1
        # The commands, parameters and setpoints half (vehicle_commands.py).
        self._init_commands(command_timeout_s, command_retries)

    # ----------------------------------------------------------------- lifecycle
    async def __aenter__(self) -> Vehicle:
        if self._entered:
            raise RuntimeError(f"vehicle {self.name} is not re-entrant")
        self._entered = True
        self.link.attach(self.sysid, self.name, self)
        LivenessWatch.of_running_loop().add(self)
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        LivenessWatch.of_running_loop().discard(self)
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
        HEARTBEAT is older than ``lost_after_s``; called by :class:`LivenessWatch`."""
        age = self.heartbeat_age_s()
        if age is not None and age > self.lost_after_s and self._lost is None:
            self._lost = VehicleTimeout(
                f"lost: no HEARTBEAT for {age:.1f} s on {self.link.spec.url}",
                vehicle=self.name)
            log.warning("%s", self._lost)
            self._fail_all(self._lost)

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
        q = StreamQueue(maxsize or self.queue_size)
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

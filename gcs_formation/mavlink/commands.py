"""COMMAND_LONG with COMMAND_ACK: register the waiter, send, retry, raise on refusal.

The MAVLink command protocol (and MAVSDK's ``mavlink_command_sender.cpp``): a command is acked
by COMMAND_ACK carrying the same command id; on no ack within 0.5 s it is resent with
``confirmation`` incremented, up to 3 retries; MAV_RESULT_IN_PROGRESS means "working on it,
do not resend, keep waiting"; any result other than ACCEPTED is a refusal.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from gcs_formation.errors import CommandRejected, CommandTimeout
from gcs_formation.mavlink.dialect import command_name, mav, result_name


@dataclass(frozen=True)
class CommandAck:
    """An accepted command: its result, the attempt that got through and the round trip."""

    command: int
    command_name: str
    result: int
    result_name: str
    progress: int
    result_param2: int
    attempts: int
    rtt_s: float


class _Pending:
    """One command in flight: the future its ack resolves, and whether IN_PROGRESS was seen."""

    __slots__ = ("fut", "in_progress")

    def __init__(self, fut: asyncio.Future[Any]):
        self.fut = fut
        self.in_progress = False


class CommandChannel:
    """Sends COMMAND_LONG to one vehicle's component and matches the COMMAND_ACKs.

    ``send(msg) -> bool`` puts one message on the link. One command id is in flight at a time
    per vehicle (the ack names only the command id, so two concurrent identical commands could
    not be told apart); different ids run concurrently.
    """

    def __init__(self, send: Callable[[Any], bool], *, vehicle: str, target_system: int,
                 target_component: int, station_sysid: int, station_compid: int,
                 timeout_s: float = 0.5, retries: int = 3, in_progress_timeout_s: float = 30.0):
        self._send = send
        self.vehicle = vehicle
        self.target_system = target_system
        self.target_component = target_component
        self.station_sysid = station_sysid
        self.station_compid = station_compid
        self.timeout_s = timeout_s
        self.retries = retries
        self.in_progress_timeout_s = in_progress_timeout_s
        self._waiters: dict[int, _Pending] = {}
        self._locks: dict[int, asyncio.Lock] = {}
        self._failure: BaseException | None = None

    def on_ack(self, msg: Any) -> None:
        """Feed a COMMAND_ACK that came from the target component."""
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.station_sysid):
            return  # an ack for another ground station
        pending = self._waiters.get(msg.command)
        if pending is None or pending.fut.done():
            return
        if msg.result == mav.MAV_RESULT_IN_PROGRESS:
            pending.in_progress = True  # not the end: stop resending, keep waiting
            return
        pending.fut.set_result(msg)

    def fail(self, exc: BaseException | None) -> None:
        """Fail every waiting command with ``exc`` (link died / vehicle lost); None clears."""
        self._failure = exc
        if exc is None:
            return
        for pending in self._waiters.values():
            if not pending.fut.done():
                pending.fut.set_exception(exc)

    async def send(self, command: int, params: tuple[float, ...] = (), *,
                   timeout_s: float | None = None, retries: int | None = None) -> CommandAck:
        """Send ``command`` with up to 7 params; return the ACCEPTED ack.

        Raises ``CommandRejected`` (any other MAV_RESULT) or ``CommandTimeout``.
        """
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError("COMMAND_LONG takes at most 7 params")
        timeout = self.timeout_s if timeout_s is None else timeout_s
        tries = 1 + (self.retries if retries is None else retries)
        lock = self._locks.setdefault(command, asyncio.Lock())
        async with lock:
            return await self._exchange(command, p, attempt_s=timeout, tries=tries)

    async def _exchange(self, command: int, p: list[float], *, attempt_s: float,
                        tries: int) -> CommandAck:
        timeout = attempt_s
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()
        pending = _Pending(fut)
        self._waiters[command] = pending  # registered before the first send: no lost fast ack
        name = command_name(command)
        start = time.monotonic()
        attempt = 0
        try:
            if self._failure is not None:
                raise self._failure
            while True:
                msg = mav.MAVLink_command_long_message(
                    self.target_system, self.target_component, command, min(attempt, 255), *p)
                self._send(msg)
                attempt += 1
                try:
                    ack = await asyncio.wait_for(asyncio.shield(fut), timeout)
                    break
                except TimeoutError:
                    if pending.in_progress:
                        ack = await asyncio.wait_for(asyncio.shield(fut),
                                                     self.in_progress_timeout_s)
                        break
                    if attempt >= tries:
                        raise CommandTimeout(vehicle=self.vehicle, command=command,
                                             command_name=name, attempts=attempt,
                                             timeout_s=timeout) from None
        except TimeoutError:
            raise CommandTimeout(vehicle=self.vehicle, command=command, command_name=name,
                                 attempts=attempt, timeout_s=self.in_progress_timeout_s) from None
        finally:
            if self._waiters.get(command) is pending:
                del self._waiters[command]
            if not fut.done():
                fut.cancel()
        if ack.result != mav.MAV_RESULT_ACCEPTED:
            detail = ""
            if getattr(ack, "result_param2", 0):
                detail = f"result_param2={ack.result_param2}"
            raise CommandRejected(vehicle=self.vehicle, command=command, command_name=name,
                                  result=ack.result, result_name=result_name(ack.result),
                                  detail=detail)
        return CommandAck(command=command, command_name=name, result=ack.result,
                          result_name=result_name(ack.result),
                          progress=getattr(ack, "progress", 0),
                          result_param2=getattr(ack, "result_param2", 0),
                          attempts=attempt, rtt_s=time.monotonic() - start)

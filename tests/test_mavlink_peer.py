"""A real MAVLink vehicle endpoint for the link-layer tests (pymavlink codec, real sockets).

Not a mock: it is a MAVLink peer that speaks the protocol over a real UDP/TCP socket or a pty,
heartbeats, streams LOCAL_POSITION_NED, answers COMMAND_LONG with COMMAND_ACK as told, and
records everything it receives so a test can check what the station put on the wire.
The tests at the bottom check the peer itself against pymavlink.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import os
import time
from collections.abc import Callable, Coroutine
from typing import Any

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mav

PX4_OFFBOARD = 6 << 16
PX4_LOITER = (4 << 16) | (3 << 24)
Reply = int | Callable[[Any], int | list[int] | None] | None


def aio(fn: Callable[..., Coroutine[Any, Any, None]]) -> Callable[..., None]:
    """Run an async test function in a fresh event loop (no pytest-asyncio here)."""

    @functools.wraps(fn)
    def run(*args: Any, **kwargs: Any) -> None:
        asyncio.run(fn(*args, **kwargs))

    return run


class PeerCore:
    """Sans-IO vehicle: ``feed(bytes)`` in, ``write(bytes)`` out (set by the transport)."""

    def __init__(self, sysid: int = 1, compid: int = 1, autopilot: int = mav.MAV_AUTOPILOT_PX4,
                 origin: tuple[float, float, float] = (47.397742, 8.545594, 488.0),
                 signing_key: bytes | None = None):
        self.sysid = sysid
        self.compid = compid
        self.autopilot = autopilot
        self.origin = origin
        self.rx = mav.MAVLink(None, 0, 0)
        self.rx.robust_parsing = True
        if signing_key is not None:
            self.rx.signing.secret_key = signing_key
            self.rx.signing.allow_unsigned_callback = lambda m, msg_id: False
        self.tx = mav.MAVLink(None, sysid, compid)
        self.write: Callable[[bytes], None] = lambda data: None
        self.received: list[Any] = []
        self.rejected_signatures = 0
        self.replies: dict[int, Reply] = {}
        self.custom_mode = 0
        self.base_mode = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        self.pos_ned = [1.0, 2.0, -3.0]
        self.vel_ned = [0.1, 0.2, -0.3]
        self.heartbeats = True
        self.t0 = time.monotonic()

    def feed(self, data: bytes) -> None:
        try:
            msgs = self.rx.parse_buffer(data) or []
        except Exception:
            self.rejected_signatures += 1
            return
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                if "signature" in str(getattr(m, "reason", "")).lower():
                    self.rejected_signatures += 1
                continue
            self.received.append(m)
            if m.get_type() == "COMMAND_LONG":
                self._command(m)

    def _command(self, m: Any) -> None:
        if m.target_system != self.sysid or m.target_component != self.compid:
            return  # like PX4: not for us, no ack
        reply = self.replies.get(m.command, mav.MAV_RESULT_ACCEPTED)
        if callable(reply):
            reply = reply(m)
        if reply is None:
            return  # silent: the station must retry
        for result in reply if isinstance(reply, list) else [reply]:
            if m.command == mav.MAV_CMD_DO_SET_MODE and result == mav.MAV_RESULT_ACCEPTED:
                if self.autopilot == mav.MAV_AUTOPILOT_PX4:
                    self.custom_mode = (int(m.param2) << 16) | (int(m.param3) << 24)
                else:
                    self.custom_mode = int(m.param2)
                self.send_heartbeat()
            if m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM and result == 0:
                if m.param1 == 1:
                    self.base_mode |= mav.MAV_MODE_FLAG_SAFETY_ARMED
                else:
                    self.base_mode &= ~mav.MAV_MODE_FLAG_SAFETY_ARMED
                self.send_heartbeat()
            self.send(self.tx.command_ack_encode(m.command, result, 0, 0, m.get_srcSystem(),
                                                 m.get_srcComponent()))
            if m.command == mav.MAV_CMD_REQUEST_MESSAGE and result == 0:
                if int(m.param1) == mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
                    self.send_origin()
                if int(m.param1) == mav.MAVLINK_MSG_ID_HOME_POSITION:
                    self.send_home()

    def send(self, msg: Any) -> None:
        buf = msg.pack(self.tx)
        self.tx.seq = (self.tx.seq + 1) % 256
        self.write(bytes(buf))

    def send_heartbeat(self) -> None:
        self.send(self.tx.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, self.autopilot,
                                           self.base_mode, self.custom_mode,
                                           mav.MAV_STATE_STANDBY))

    def send_origin(self) -> None:
        lat, lon, alt = self.origin
        self.send(self.tx.gps_global_origin_encode(int(lat * 1e7), int(lon * 1e7),
                                                   int(alt * 1e3), 0))

    def send_home(self) -> None:
        lat, lon, alt = self.origin
        self.send(self.tx.home_position_encode(int(lat * 1e7), int(lon * 1e7), int(alt * 1e3),
                                               0, 0, 0, [1, 0, 0, 0], 0, 0, 0))

    def send_position(self) -> None:
        ms = int((time.monotonic() - self.t0) * 1000)
        self.send(self.tx.local_position_ned_encode(ms, *self.pos_ned, *self.vel_ned))

    def of_type(self, name: str) -> list[Any]:
        return [m for m in self.received if m.get_type() == name]

    async def run(self, rate_hz: float = 20.0) -> None:
        """Heartbeat at 5 Hz, position at ``rate_hz``, until cancelled."""
        n = 0
        every = max(1, int(rate_hz / 5))
        while True:
            if self.heartbeats and n % every == 0:
                self.send_heartbeat()
            self.send_position()
            n += 1
            await asyncio.sleep(1.0 / rate_hz)


class _Udp(asyncio.DatagramProtocol):
    def __init__(self, core: PeerCore):
        self.core = core
        self.remote: tuple[str, int] | None = None

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.remote = addr
        self.core.feed(data)


@contextlib.asynccontextmanager
async def udp_peer(core: PeerCore, *, remote: tuple[str, int] | None = None):
    """UDP vehicle: sends to ``remote`` (station udpin) or, without it, binds 127.0.0.1:0 and
    answers whoever talks first (station udpout). Yields the bound (host, port)."""
    loop = asyncio.get_running_loop()
    transport, proto = await loop.create_datagram_endpoint(lambda: _Udp(core),
                                                           local_addr=("127.0.0.1", 0))
    proto.remote = remote

    def write(data: bytes) -> None:
        if proto.remote is not None:
            transport.sendto(data, proto.remote)

    core.write = write
    task = loop.create_task(core.run())
    try:
        yield transport.get_extra_info("sockname")[:2]
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        transport.close()


async def _tcp_session(core: PeerCore, reader: asyncio.StreamReader,
                       writer: asyncio.StreamWriter) -> None:
    core.write = writer.write
    task = asyncio.get_running_loop().create_task(core.run())
    try:
        while data := await reader.read(65536):
            core.feed(data)
    except ConnectionError:
        pass
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        writer.close()


@contextlib.asynccontextmanager
async def tcp_server_peer(core: PeerCore):
    """TCP vehicle serving on 127.0.0.1:0 (like ArduPilot SITL); yields (host, port, server)."""
    sessions: set[asyncio.Task[Any]] = set()

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        sessions.add(asyncio.current_task())  # type: ignore[arg-type]
        await _tcp_session(core, reader, writer)

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    host, port = server.sockets[0].getsockname()[:2]
    try:
        yield host, port, sessions
    finally:
        server.close()
        for t in list(sessions):
            t.cancel()
        await asyncio.gather(*sessions, return_exceptions=True)


@contextlib.asynccontextmanager
async def tcp_client_peer(core: PeerCore, host: str, port: int):
    """TCP vehicle connecting to the station's tcpin server."""
    reader, writer = await asyncio.open_connection(host, port)
    task = asyncio.get_running_loop().create_task(_tcp_session(core, reader, writer))
    try:
        yield
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


@contextlib.asynccontextmanager
async def pty_peer(core: PeerCore):
    """Serial vehicle on the master side of a pty pair; yields the slave's device path."""
    master, slave = os.openpty()
    path = os.ttyname(slave)
    os.set_blocking(master, False)
    loop = asyncio.get_running_loop()

    def readable() -> None:
        try:
            data = os.read(master, 65536)
        except OSError:
            return
        core.feed(data)

    def write(data: bytes) -> None:
        with contextlib.suppress(BlockingIOError):
            os.write(master, data)

    core.write = write
    loop.add_reader(master, readable)
    task = loop.create_task(core.run())
    state = {"master": master}
    try:
        yield path, state
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        loop.remove_reader(master)
        with contextlib.suppress(OSError):
            os.close(master)
        os.close(slave)


# --------------------------------------------------------------------------- the peer itself
def test_peer_answers_a_command_with_an_ack() -> None:
    core = PeerCore(sysid=3)
    out: list[bytes] = []
    core.write = out.append
    gcs = mav.MAVLink(None, 255, 190)
    core.feed(gcs.command_long_encode(3, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs))
    parser = mav.MAVLink(None, 0, 0)
    msgs = [m for chunk in out for m in (parser.parse_buffer(chunk) or [])]
    acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
    assert acks and acks[0].command == 400 and acks[0].result == 0
    assert acks[0].target_system == 255


def test_peer_ignores_commands_for_another_sysid() -> None:
    core = PeerCore(sysid=3)
    out: list[bytes] = []
    core.write = out.append
    gcs = mav.MAVLink(None, 255, 190)
    core.feed(gcs.command_long_encode(0, 0, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs))
    assert out == []

"""MAVLink endpoints of one vehicle (asyncio), and the fault wrapper around them.

* ``UdpEndpoint`` (PX4 style): binds its own UDP port and sends to a target address
  (127.0.0.1:udp_base+i); it also answers every peer that sent it a valid message.
* ``TcpEndpoint`` (ArduPilot style): a TCP server; every connected client gets the stream.
* ``FaultyEndpoint``: loss, latency/jitter and link cuts (sim_bridge.faults) wrapped around
  either, so the vehicle code never knows about faults.

Between ``begin_batch()`` and ``end_batch()`` (one physics tick's streams) frames are packed
into as few datagrams / writes as possible, as PX4 does; replies to incoming messages go out
at once. Loss is still decided per frame, before batching.

Each peer (UDP address or TCP connection) has its own parsing codec, so interleaved streams
never corrupt each other. Parsed items go to ``sink(msg, peer)``; the vehicle validates them.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from sim_bridge import rxfast
from sim_bridge.clock import SimClock
from sim_bridge.codec import BadData, make_parser
from sim_bridge.errors import EndpointError
from sim_bridge.faults import FaultInjector
from sim_bridge.stats import VehicleStats

log = logging.getLogger(__name__)

Sink = Callable[[Any, Any], None]
MAX_UDP_PEERS = 16          # parsers kept for distinct source addresses (LRU)
MAX_TCP_BACKLOG = 1 << 20   # bytes queued for a slow TCP client before frames are dropped
MAX_DATAGRAM = 1400         # bytes per batched UDP datagram (under a 1500-byte MTU)
MAX_DRAIN = 512             # datagrams read in one callback beyond the first
RECV_MAX = 65536            # bytes read per datagram (the UDP maximum is 65,507)


def _reset_parser(mav: Any) -> None:
    """Forget partial bytes: a UDP datagram is self-contained, so leftovers are garbage."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = 8


class _Drained(asyncio.DatagramProtocol):
    """A datagram protocol that reads every datagram waiting on its socket in one callback.

    asyncio reads one datagram per loop iteration (a select call and a callback each); a
    station streaming to hundreds of vehicles sends hundreds of datagrams a tick, and the
    loop's own overhead per datagram cost as much as handling it. ``_drain`` reads on from a
    duplicate of the transport's socket (the same socket, non-blocking) until it is empty, at
    most ``MAX_DRAIN`` datagrams, so the physics loop still gets its turn.
    """

    _rx: socket.socket | None = None
    _transport: asyncio.DatagramTransport | None = None
    #: One parser per source address (the least recently heard dropped past MAX_UDP_PEERS),
    #: and the addresses that sent something valid: replies go to them.
    _parsers: OrderedDict[Any, Any]
    _reply: OrderedDict[Any, None]

    def _received(self, data: bytes, addr: Any) -> None:
        raise NotImplementedError

    def _messages(self, data: bytes, addr: Any) -> list[Any]:
        """One datagram from ``addr`` as messages: split by their headers when it holds only
        whole setpoint frames, else through that sender's pymavlink parser."""
        msgs = rxfast.split(data)
        if msgs is not None:
            return msgs
        parser = self._parsers.get(addr)
        if parser is None:
            parser = make_parser()
            self._parsers[addr] = parser
            if len(self._parsers) > MAX_UDP_PEERS:
                self._parsers.popitem(last=False)
        else:
            self._parsers.move_to_end(addr)
        return _parse_datagram(parser, data, addr)

    @property
    def local_port(self) -> int:
        assert self._transport is not None
        return self._transport.get_extra_info("sockname")[1]

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable when nobody listens on the target: normal for UDP.
        log.debug("udp error %s", exc)

    def confirm_peer(self, peer: Any) -> None:
        """A valid message came from ``peer``: send to it from now on."""
        if peer not in self._reply:
            self._reply[peer] = None
            while len(self._reply) > MAX_UDP_PEERS:
                self._reply.popitem(last=False)

    def _send_to_peers(self, buf: bytes) -> None:
        """Send ``buf`` as one datagram to every reply peer now."""
        if self._transport is None or self._transport.is_closing():
            return
        for addr in self._reply:
            self._transport.sendto(buf, addr)

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        ts = transport.get_extra_info("socket")
        self._rx = socket.fromfd(ts.fileno(), ts.family, ts.type)
        self._rx.setblocking(False)

    def connection_lost(self, exc: Exception | None) -> None:
        self._close_drain()

    def _close_drain(self) -> None:
        if self._rx is not None:
            self._rx.close()
            self._rx = None

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self._received(data, addr)
        rx = self._rx
        if rx is None:
            return
        for _ in range(MAX_DRAIN):
            try:
                data, addr = rx.recvfrom(RECV_MAX)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:   # ICMP errors surface here as on the transport
                self.error_received(exc)
                return
            self._received(data, addr)


def _parse_datagram(parser: Any, data: bytes, addr: Any) -> list[Any]:
    """pymavlink's parser over one datagram (self-contained: leftovers are not kept)."""
    try:
        msgs = parser.parse_buffer(data) or []
    except Exception:
        log.exception("parser failed on a datagram from %s", addr)
        msgs = []
    if parser.buf_len() > 0:
        # A frame cut short by the end of its datagram: count it (as malformed) rather than
        # dropping it silently with the parser's leftovers.
        msgs.append(BadData(parser.buf[parser.buf_index:], "frame truncated by datagram end"))
    _reset_parser(parser)
    return msgs


class UdpEndpoint(_Drained):
    """PX4-style UDP endpoint: own port, default target, replies to senders."""

    def __init__(self, bind: tuple[str, int], target: tuple[str, int] | None) -> None:
        self.bind = bind
        self.target = target
        self.sink: Sink = lambda msg, peer: None
        self._transport: asyncio.DatagramTransport | None = None
        self._parsers: OrderedDict[Any, Any] = OrderedDict()
        self._reply: OrderedDict[Any, None] = OrderedDict()
        self._batch: list[bytes] | None = None
        self._batch_len = 0
        if target is not None:
            self._reply[target] = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            self._transport, _ = await loop.create_datagram_endpoint(lambda: self,
                                                                     local_addr=self.bind)
        except OSError as exc:
            raise EndpointError(f"cannot bind UDP {self.bind[0]}:{self.bind[1]}: {exc}") from exc

    def describe(self) -> str:
        tgt = f"{self.target[0]}:{self.target[1]}" if self.target else "-"
        return f"udp {self.bind[0]}:{self.local_port} -> {tgt}"

    def _received(self, data: bytes, addr: Any) -> None:
        for m in self._messages(data, addr):
            self.sink(m, addr)

    def begin_batch(self) -> None:
        """Collect frames into as few datagrams as possible until ``end_batch`` (PX4 packs a
        loop iteration's messages into one datagram too; clients parse datagrams as streams)."""
        self._batch = []
        self._batch_len = 0

    def end_batch(self) -> None:
        batch, self._batch = self._batch, None
        if batch:
            self.send_unbatched(b"".join(batch))

    def send(self, buf: bytes) -> None:
        batch = self._batch
        if batch is None:
            self.send_unbatched(buf)
            return
        if self._batch_len + len(buf) > MAX_DATAGRAM:
            self.send_unbatched(b"".join(batch))
            batch.clear()
            self._batch_len = 0
        batch.append(buf)
        self._batch_len += len(buf)

    def send_unbatched(self, buf: bytes) -> None:
        """Send ``buf`` as one datagram to every reply peer now."""
        self._send_to_peers(buf)

    def close(self) -> None:
        self._close_drain()
        if self._transport is not None:
            self._transport.close()


class SharedUdp(_Drained):
    """One UDP port serving many vehicles, as a MAVLink router or a radio does: every
    vehicle's frames of one physics step go out together, packed into as few datagrams as
    fit (``flush``, called by the physics loop once every vehicle has ticked); what comes in
    goes to the vehicle its ``target_system`` names (to all when it names none: HEARTBEAT,
    garbage). Each vehicle sees a :class:`SharedUdpPort`, an endpoint like the others."""

    def __init__(self, bind: tuple[str, int]) -> None:
        self.bind = bind
        self._transport: asyncio.DatagramTransport | None = None
        self._parsers: OrderedDict[Any, Any] = OrderedDict()
        self._reply: OrderedDict[Any, None] = OrderedDict()
        self.ports: list[SharedUdpPort] = []
        self._by_sysid: dict[int, list[SharedUdpPort]] = {}
        self._pending: list[bytes] = []
        self._pending_len = 0
        self._starting: asyncio.Future[None] | None = None

    def port_for(self, sysid: int) -> SharedUdpPort:
        port = SharedUdpPort(self)
        self.ports.append(port)
        self._by_sysid.setdefault(sysid, []).append(port)
        return port

    async def start(self) -> None:
        if self._starting is None:
            self._starting = asyncio.get_running_loop().create_future()
            try:
                self._transport, _ = await asyncio.get_running_loop().create_datagram_endpoint(
                    lambda: self, local_addr=self.bind)
            except OSError as exc:
                self._starting.set_exception(EndpointError(
                    f"cannot bind UDP {self.bind[0]}:{self.bind[1]}: {exc}"))
            else:
                self._starting.set_result(None)
        await asyncio.shield(self._starting)

    def _received(self, data: bytes, addr: Any) -> None:
        for m in self._messages(data, addr):
            target = getattr(m, "target_system", 0)
            ports = self._by_sysid.get(target) if target else None
            for port in (ports if ports is not None else self.ports):
                port.sink(m, addr)

    def queue(self, buf: bytes) -> None:
        if self._pending_len + len(buf) > MAX_DATAGRAM:
            self.flush()
        self._pending.append(buf)
        self._pending_len += len(buf)

    def flush(self) -> None:
        """Send what the vehicles queued since the last flush."""
        if self._pending:
            data = b"".join(self._pending)
            self._pending.clear()
            self._pending_len = 0
            self.send_now(data)

    def send_now(self, buf: bytes) -> None:
        self._send_to_peers(buf)

    def close(self) -> None:
        self._close_drain()
        if self._transport is not None:
            self._transport.close()
            self._transport = None


class SharedUdpPort:
    """One vehicle's view of a :class:`SharedUdp` (the endpoint interface)."""

    def __init__(self, shared: SharedUdp) -> None:
        self.shared = shared
        self.sink: Sink = lambda msg, peer: None

    async def start(self) -> None:
        await self.shared.start()

    @property
    def local_port(self) -> int:
        return self.shared.local_port

    def describe(self) -> str:
        return f"udp {self.shared.bind[0]}:{self.local_port} (shared by " \
               f"{len(self.shared.ports)} vehicles)"

    def confirm_peer(self, peer: Any) -> None:
        self.shared.confirm_peer(peer)

    def begin_batch(self) -> None:
        pass  # the shared port batches every vehicle's step until its flush

    def end_batch(self) -> None:
        pass

    def send(self, buf: bytes) -> None:
        self.shared.queue(buf)

    def send_unbatched(self, buf: bytes) -> None:
        self.shared.send_now(buf)

    def close(self) -> None:
        self.shared.close()


class _TcpConn(asyncio.Protocol):
    def __init__(self, owner: TcpEndpoint) -> None:
        self.owner = owner
        self.parser = make_parser()
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self.owner.conns.add(self)

    def connection_lost(self, exc: Exception | None) -> None:
        self.owner.conns.discard(self)

    def data_received(self, data: bytes) -> None:
        try:
            msgs = self.parser.parse_buffer(data) or []
        except Exception:
            log.exception("parser failed on TCP data")
            _reset_parser(self.parser)
            msgs = []
        for m in msgs:
            self.owner.sink(m, self)


class TcpEndpoint:
    """ArduPilot-style TCP server (SITL SERIAL0): every client gets the vehicle's stream."""

    def __init__(self, bind: tuple[str, int]) -> None:
        self.bind = bind
        self.sink: Sink = lambda msg, peer: None
        self.conns: set[_TcpConn] = set()
        self._server: asyncio.AbstractServer | None = None
        self.dropped_backlog = 0
        self._batch: list[bytes] | None = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            self._server = await loop.create_server(lambda: _TcpConn(self), *self.bind)
        except OSError as exc:
            raise EndpointError(f"cannot listen on TCP {self.bind[0]}:{self.bind[1]}: {exc}") \
                from exc

    @property
    def local_port(self) -> int:
        assert self._server is not None
        return self._server.sockets[0].getsockname()[1]

    def describe(self) -> str:
        return f"tcp server {self.bind[0]}:{self.local_port}"

    def confirm_peer(self, peer: Any) -> None:
        pass

    def begin_batch(self) -> None:
        """Collect frames and write them once at ``end_batch`` (one syscall per tick)."""
        self._batch = []

    def end_batch(self) -> None:
        batch, self._batch = self._batch, None
        if batch:
            self.send_unbatched(b"".join(batch))

    def send(self, buf: bytes) -> None:
        if self._batch is not None:
            self._batch.append(buf)
        else:
            self.send_unbatched(buf)

    def send_unbatched(self, buf: bytes) -> None:
        """Write ``buf`` to every connected client now."""
        for c in list(self.conns):
            t = c.transport
            if t is None or t.is_closing():
                continue
            if t.get_write_buffer_size() > MAX_TCP_BACKLOG:
                self.dropped_backlog += 1
                continue
            t.write(buf)

    def close(self) -> None:
        for c in list(self.conns):
            if c.transport is not None:
                c.transport.close()
        if self._server is not None:
            self._server.close()


class FaultyEndpoint:
    """Wraps an endpoint with a FaultInjector: drops and delays frames in both directions."""

    def __init__(self, inner: Any, injector: FaultInjector, clock: SimClock,
                 stats: VehicleStats) -> None:
        self.inner = inner
        self.injector = injector
        self.clock = clock
        self.stats = stats
        self.sink: Sink = lambda msg, peer: None
        inner.sink = self._incoming
        # Delivery times on the event loop's clock, per direction: a delayed frame is never
        # delivered before the one delayed before it. The injector keeps the order in sim
        # time, but the sim clock runs in bursts when the physics loop catches up after a
        # stall, and a burst would let a later frame's wall delay undercut an earlier one's
        # (the station's codec then sees its sequence numbers go back).
        self._last_wall = {"in": 0.0, "out": 0.0}

    def _wall_delay(self, direction: str, d: float) -> float:
        loop = asyncio.get_running_loop()
        now = loop.time()
        due = max(now + self.clock.to_wall(d), self._last_wall[direction])
        self._last_wall[direction] = due
        return due - now

    async def start(self) -> None:
        await self.inner.start()

    @property
    def local_port(self) -> int:
        return self.inner.local_port

    def describe(self) -> str:
        return self.inner.describe() + " (faults)"

    def confirm_peer(self, peer: Any) -> None:
        self.inner.confirm_peer(peer)

    def _incoming(self, msg: Any, peer: Any) -> None:
        d = self.injector.delay_or_drop("in", self.clock.now())
        if d is None:
            self.stats.fault_dropped_in += 1
        elif d <= 0.0:
            self.sink(msg, peer)
        else:
            asyncio.get_running_loop().call_later(self._wall_delay("in", d), self._deliver, msg,
                                                  peer)

    def _deliver(self, msg: Any, peer: Any) -> None:
        self.sink(msg, peer)

    def begin_batch(self) -> None:
        self.inner.begin_batch()

    def end_batch(self) -> None:
        self.inner.end_batch()

    def send(self, buf: bytes) -> None:
        d = self.injector.delay_or_drop("out", self.clock.now())
        if d is None:
            self.stats.fault_dropped_out += 1
        elif d <= 0.0:
            self.inner.send(buf)
        else:
            # Delivered later on its own (outside any batch), so the delay is the delay.
            asyncio.get_running_loop().call_later(self._wall_delay("out", d),
                                                  self.inner.send_unbatched, buf)

    def close(self) -> None:
        self.inner.close()

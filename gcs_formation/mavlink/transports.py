"""The transports under a :class:`~gcs_formation.mavlink.link.Link`: UDP (``udpin``, ``udpout``),
TCP (``tcpin`` server, ``tcp`` reconnecting client) and serial (a raw non-blocking fd with
termios). Each turns bytes on the wire into ``Link._receive(peer, data)`` calls and gives every
remote endpoint a peer (``Link._new_peer``) with its write function; what a peer's bytes mean
is the link's business.

No threads: UDP and TCP use asyncio transports, serial ``loop.add_reader``/``add_writer``.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import os
import socket
import termios
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from gcs_formation.errors import LinkError

if TYPE_CHECKING:
    from gcs_formation.mavlink.peers import Peer
    from gcs_formation.mavlink.tasks import TaskSet
    from gcs_formation.mavlink.url import LinkSpec

log = logging.getLogger("gcs_formation.mavlink.link")

#: Outgoing bytes buffered for a slow TCP/serial peer beyond which we drop (and count).
MAX_WRITE_BUFFER = 256 * 1024


class Transports:
    """The transport half of :class:`~gcs_formation.mavlink.link.Link` (a mixin: the link
    holds the state and the peers; these methods open, read, write and close its transport)."""

    spec: LinkSpec
    reconnect_max_s: float
    _tasks: TaskSet
    _peers: dict[Any, Peer]
    _transport: asyncio.DatagramTransport | None
    _server: asyncio.Server | None
    _serial_fd: int | None
    _serial_out: bytearray
    _local_address: tuple[str, int] | None
    _connect_error: str | None
    _reconnects: int

    # Provided by the link (``_receive`` by its receive path, receive.py).
    def _new_peer(self, key: Any, label: str, write: Callable[[bytes], bool]) -> Peer:
        raise NotImplementedError

    def _retire(self, peer: Peer) -> None:
        raise NotImplementedError

    def _receive(self, peer: Peer, data: bytes, datagram: bool = False) -> None:
        raise NotImplementedError

    def _fail(self, exc: BaseException) -> None:
        raise NotImplementedError

    async def _open(self) -> None:
        spec = self.spec
        loop = asyncio.get_running_loop()
        if spec.kind == "udpin":
            sock = await _udp_socket(spec.host, spec.port, bind=True)
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _UdpProtocol(self, sock), sock=sock)
            self._transport = transport
            self._local_address = transport.get_extra_info("sockname")[:2]
        elif spec.kind == "udpout":
            sock = await _udp_socket(spec.host, spec.port, bind=False)
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _UdpProtocol(self, sock), sock=sock)
            self._transport = transport
            self._local_address = transport.get_extra_info("sockname")[:2]
            peer = self._new_peer(("udp", spec.host, spec.port), f"udp {spec.host}:{spec.port}",
                                  lambda data: self._udp_send(data, None))
            peer.fixed = True  # type: ignore[attr-defined]
        elif spec.kind == "tcpin":
            self._server = await asyncio.start_server(self._tcp_accept, spec.host, spec.port)
            self._local_address = self._server.sockets[0].getsockname()[:2]
        elif spec.kind == "tcp":
            self._tasks.start(self._tcp_client_loop(), "tcp-client")
        elif spec.kind == "serial":
            self._open_serial()
        else:  # pragma: no cover - parse_url guarantees the kind
            raise LinkError(f"{spec.url}: unsupported link kind {spec.kind}")

    async def _close_transport(self) -> None:
        for peer in list(self._peers.values()):
            self._retire(peer)
        if self._transport is not None:
            protocol = self._transport.get_protocol()
            self._transport.close()
            self._transport = None
            # The socket closes on a later loop iteration: wait, so the port is free on return.
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(asyncio.shield(protocol.closed), 2.0)
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
            self._server = None
        if self._serial_fd is not None:
            loop = asyncio.get_running_loop()
            loop.remove_reader(self._serial_fd)
            loop.remove_writer(self._serial_fd)
            os.close(self._serial_fd)
            self._serial_fd = None

    # UDP
    def _udp_send(self, data: bytes, addr: tuple[str, int] | None) -> bool:
        if self._transport is None or self._transport.is_closing():
            return False
        if addr is None:
            self._transport.sendto(data)
        else:
            self._transport.sendto(data, addr)
        return True

    def _udp_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        key = ("udp", addr[0], addr[1])
        peer = self._peers.get(key)
        if peer is None:
            if self.spec.kind == "udpout":
                # A connected UDP socket only receives from its remote; take the fixed peer.
                peer = next(iter(self._peers.values()), None)
            if peer is None:
                peer = self._new_peer(key, f"udp {addr[0]}:{addr[1]}",
                                      lambda d, a=addr: self._udp_send(d, a))
        self._receive(peer, data, datagram=True)

    # TCP server
    async def _tcp_accept(self, reader: asyncio.StreamReader,
                          writer: asyncio.StreamWriter) -> None:
        addr = writer.get_extra_info("peername")
        label = f"tcp {addr[0]}:{addr[1]}"
        key = ("tcp", addr[0], addr[1])
        peer = self._new_peer(key, label, lambda d: self._tcp_write(writer, d))
        await self._tcp_session(peer, reader, writer)

    async def _tcp_session(self, peer: Peer, reader: asyncio.StreamReader,
                           writer: asyncio.StreamWriter) -> None:
        """Read ``peer``'s connection until it ends, then retire the peer and close it."""
        try:
            await self._tcp_read(peer, reader)
        finally:
            self._retire(peer)
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    async def _tcp_read(self, peer: Peer, reader: asyncio.StreamReader) -> None:
        while True:
            try:
                data = await reader.read(65536)
            except (ConnectionError, OSError):
                return
            if not data:
                return
            self._receive(peer, data)

    def _tcp_write(self, writer: asyncio.StreamWriter, data: bytes) -> bool:
        if writer.is_closing():
            return False
        if writer.transport.get_write_buffer_size() > MAX_WRITE_BUFFER:
            return False
        writer.write(data)
        return True

    # TCP client, reconnecting
    async def _tcp_client_loop(self) -> None:
        spec = self.spec
        backoff = 0.1
        first = True
        while True:
            try:
                reader, writer = await asyncio.open_connection(spec.host, spec.port)
            except OSError as exc:
                self._connect_error = os.strerror(exc.errno) if exc.errno else str(exc)
                log.info("%s: connect failed (%s), retrying in %.1f s", spec.url, exc, backoff)
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2, self.reconnect_max_s)
                continue
            self._connect_error = None
            if not first:
                self._reconnects += 1
            first = False
            backoff = 0.1
            with contextlib.suppress(Exception):
                writer.get_extra_info("socket").setsockopt(
                    socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            peer = self._new_peer(("tcp", spec.host, spec.port), f"tcp {spec.host}:{spec.port}",
                                  lambda d, w=writer: self._tcp_write(w, d))
            self._local_address = writer.get_extra_info("sockname")[:2]
            await self._tcp_session(peer, reader, writer)
            log.info("%s: connection closed, reconnecting", spec.url)
            await asyncio.sleep(backoff)

    # Serial
    def _open_serial(self) -> None:
        spec = self.spec
        assert spec.device is not None and spec.baud is not None
        speed = getattr(termios, f"B{spec.baud}", None)
        if speed is None:
            raise LinkError(f"{spec.url}: baud rate {spec.baud} is not supported on this system")
        fd = os.open(spec.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            iflag, oflag, cflag, lflag, _, _, cc = termios.tcgetattr(fd)
            iflag &= ~(termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP
                       | termios.INLCR | termios.IGNCR | termios.ICRNL | termios.IXON
                       | termios.IXOFF | termios.IXANY)
            oflag &= ~termios.OPOST
            lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG
                       | termios.IEXTEN)
            cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | termios.CRTSCTS)
            cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
            if spec.flow_control:
                cflag |= termios.CRTSCTS
            cc[termios.VMIN] = 0
            cc[termios.VTIME] = 0
            termios.tcsetattr(fd, termios.TCSANOW,
                              [iflag, oflag, cflag, lflag, speed, speed, cc])
        except termios.error as exc:
            os.close(fd)
            raise LinkError(f"{spec.url}: {spec.device} is not a serial port ({exc})") from exc
        self._serial_fd = fd
        self._new_peer(("serial", spec.device), f"serial {spec.device}", self._serial_write)
        asyncio.get_running_loop().add_reader(fd, self._serial_readable)

    def _serial_readable(self) -> None:
        fd = self._serial_fd
        if fd is None:
            return
        try:
            data = os.read(fd, 65536)
        except BlockingIOError:
            return
        except OSError as exc:
            # EIO: the device went away (USB unplugged, pty master closed).
            asyncio.get_running_loop().remove_reader(fd)
            self._fail(LinkError(f"{self.spec.url}: read failed: {exc.strerror or exc}"))
            return
        if not data:
            return
        peer = next(iter(self._peers.values()), None)
        if peer is not None:
            self._receive(peer, data)

    def _serial_write(self, data: bytes) -> bool:
        fd = self._serial_fd
        if fd is None:
            return False
        if self._serial_out:
            if len(self._serial_out) + len(data) > MAX_WRITE_BUFFER:
                return False
            self._serial_out += data
            return True
        try:
            n = os.write(fd, data)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            if exc.errno in (errno.EIO, errno.ENXIO, errno.EBADF):
                self._fail(LinkError(f"{self.spec.url}: write failed: {exc.strerror or exc}"))
            return False
        if n < len(data):
            self._serial_out += data[n:]
            asyncio.get_running_loop().add_writer(fd, self._serial_writable)
        return True

    def _serial_writable(self) -> None:
        fd = self._serial_fd
        if fd is None:
            return
        try:
            n = os.write(fd, self._serial_out)
        except BlockingIOError:
            return
        except OSError as exc:
            asyncio.get_running_loop().remove_writer(fd)
            self._fail(LinkError(f"{self.spec.url}: write failed: {exc.strerror or exc}"))
            return
        del self._serial_out[:n]
        if not self._serial_out:
            asyncio.get_running_loop().remove_writer(fd)


#: Datagrams read in one go after the one asyncio hands over (see ``_UdpProtocol``).
DRAIN_MAX = 256


async def _udp_socket(host: str, port: int, *, bind: bool) -> socket.socket:
    """A non-blocking UDP socket bound to (udpin) or connected to (udpout) ``host:port``; ours,
    not asyncio's, so that the protocol can drain it."""
    infos = await asyncio.get_running_loop().getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    family, _, _, _, addr = infos[0]
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.setblocking(False)
        if bind:
            sock.bind(addr)
        else:
            sock.connect(addr)
    except OSError:
        sock.close()
        raise
    return sock


class _UdpProtocol(asyncio.DatagramProtocol):
    """Hands each datagram to the link, then drains what else is waiting in the socket in the
    same callback: asyncio reads one datagram per wake-up, and a link carrying many vehicles
    (or a station behind after a stall) would otherwise take one loop iteration per datagram
    (at 200 vehicles, one udpout socket each, a third of the datagrams come this way)."""

    def __init__(self, link: Transports, sock: socket.socket):
        self._link = link
        self._sock = sock
        self.closed: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.closed.done():
            self.closed.set_result(None)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        link = self._link
        link._udp_datagram(data, addr)
        recv = self._sock.recvfrom
        for _ in range(DRAIN_MAX):
            if link._transport is None:
                return
            try:
                data, addr = recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # ICMP port unreachable reported on a connected socket
                self.error_received(exc)
                return
            link._udp_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable on udpout before the vehicle is up: not fatal.
        log.debug("%s: %s", self._link.spec.url, exc)

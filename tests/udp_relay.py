"""A UDP relay between emulated vehicles and the station, that can inject datagrams.

Stands where a radio or a router would: ``sim-bridge`` (PX4 style) sends vehicle i's traffic to
``relay.vehicle_ports[i]``; the relay forwards it to the station's ``udpin`` port from one
socket per vehicle, so the station sees the relay as that vehicle's peer, and forwards the
station's answers back. :meth:`inject` sends bytes to the station from that same socket (the
same peer as the real vehicle: what a corrupting radio or an attacker on the link does);
:meth:`spoof` sends from a separate socket (a third process on the station's port);
:meth:`glue` appends bytes to the vehicle's next real datagram.
The last frames from each vehicle are kept (``recent``) for replay tests.
"""

from __future__ import annotations

import collections
import contextlib
import select
import socket
import threading
from collections.abc import Iterator


class UdpRelay:
    def __init__(self, station_ports: list[int], host: str = "127.0.0.1", keep: int = 200):
        self.host = host
        self.station_ports = list(station_ports)
        self._in: list[socket.socket] = []     # vehicle side (sim-bridge sends here)
        self._out: list[socket.socket] = []    # station side (our "vehicle" peer)
        self._vehicle_addr: list[tuple[str, int] | None] = []
        for _ in station_ports:
            a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            a.bind((host, 0))
            b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            b.bind((host, 0))
            self._in.append(a)
            self._out.append(b)
            self._vehicle_addr.append(None)
        self.vehicle_ports = [s.getsockname()[1] for s in self._in]
        self.recent: list[collections.deque[bytes]] = [collections.deque(maxlen=keep)
                                                       for _ in station_ports]
        self.forwarded = [0] * len(station_ports)
        self.injected = 0
        self._tails: list[list[bytes]] = [[] for _ in station_ports]
        self._spoofer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._spoofer.bind((host, 0))
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True, name="udp relay")

    def __enter__(self) -> UdpRelay:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for s in [*self._in, *self._out, self._spoofer]:
            s.close()

    def _run(self) -> None:
        socks = [*self._in, *self._out]
        while not self._stop.is_set():
            ready, _, _ = select.select(socks, [], [], 0.05)
            for s in ready:
                try:
                    data, addr = s.recvfrom(65536)
                except OSError:
                    continue
                if s in self._in:
                    i = self._in.index(s)
                    self._vehicle_addr[i] = addr
                    self.recent[i].append(data)
                    with self._lock, contextlib.suppress(OSError):
                        if self._tails[i]:
                            data = data + self._tails[i].pop(0)
                        self._out[i].sendto(data, (self.host, self.station_ports[i]))
                    self.forwarded[i] += 1
                else:
                    i = self._out.index(s)
                    to = self._vehicle_addr[i]
                    if to is not None:
                        with contextlib.suppress(OSError):
                            self._in[i].sendto(data, to)

    def inject(self, i: int, data: bytes) -> None:
        """Send ``data`` to the station as one datagram from vehicle ``i``'s peer."""
        with self._lock, contextlib.suppress(OSError):
            self._out[i].sendto(data, (self.host, self.station_ports[i]))
        self.injected += 1

    def glue(self, i: int, data: bytes) -> None:
        """Append ``data`` to the next real datagram of vehicle ``i`` (junk after real frames,
        in one datagram: what a corrupting bridge delivers)."""
        with self._lock:
            if len(self._tails[i]) < 100:
                self._tails[i].append(data)
        self.injected += 1

    def spoof(self, i: int, data: bytes) -> None:
        """Send ``data`` to vehicle ``i``'s station port from another socket (a third peer)."""
        with contextlib.suppress(OSError):
            self._spoofer.sendto(data, (self.host, self.station_ports[i]))

    def frames(self, i: int) -> Iterator[bytes]:
        """Every whole MAVLink 2 frame in the datagrams kept from vehicle ``i``."""
        for data in list(self.recent[i]):
            j = 0
            while j + 12 <= len(data) and data[j] == 0xFD:
                n = data[j + 1] + 12 + (13 if data[j + 2] & 1 else 0)
                yield data[j:j + n]
                j += n

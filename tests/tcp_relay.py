"""A TCP relay between emulated ArduPilot vehicles and the station, that can inject bytes.

The station connects to ``relay.station_ports[i]`` (``tcp://127.0.0.1:PORT``); the relay
connects on to vehicle i's TCP server and pumps both ways. :meth:`inject` writes bytes into
the stream towards the station *between* two chunks of the vehicle's own stream (never inside
one chunk; the emulator writes whole frames per chunk): what a corrupting serial-to-TCP bridge
delivers. Same interface as :class:`tests.udp_relay.UdpRelay` for the fuzzer.
"""

from __future__ import annotations

import collections
import contextlib
import socket
import threading


class TcpRelay:
    def __init__(self, vehicle_ports: list[int], host: str = "127.0.0.1"):
        self.host = host
        self.vehicle_ports = list(vehicle_ports)
        self._servers = []
        for _ in vehicle_ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, 0))
            s.listen(4)
            self._servers.append(s)
        self.station_ports = [s.getsockname()[1] for s in self._servers]
        self._to_station: list[socket.socket | None] = [None] * len(vehicle_ports)
        self._locks = [threading.Lock() for _ in vehicle_ports]
        self.recent: list[collections.deque[bytes]] = [collections.deque(maxlen=50)
                                                       for _ in vehicle_ports]
        self.forwarded = [0] * len(vehicle_ports)
        self.injected = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._socks: list[socket.socket] = []

    def __enter__(self) -> TcpRelay:
        for i in range(len(self._servers)):
            t = threading.Thread(target=self._accept, args=(i,), daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for s in [*self._servers, *self._socks]:
            with contextlib.suppress(OSError):
                s.close()

    def _accept(self, i: int) -> None:
        srv = self._servers[i]
        srv.settimeout(0.2)
        while not self._stop.is_set():
            try:
                station, _ = srv.accept()
            except (TimeoutError, OSError):
                continue
            try:
                vehicle = socket.create_connection((self.host, self.vehicle_ports[i]), 5)
            except OSError:
                station.close()
                continue
            for s in (station, vehicle):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._socks += [station, vehicle]
            self._to_station[i] = station
            threading.Thread(target=self._pump, args=(vehicle, station, i), daemon=True).start()
            threading.Thread(target=self._pump, args=(station, vehicle, None),
                             daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, i: int | None) -> None:
        while not self._stop.is_set():
            try:
                data = src.recv(65536)
            except OSError:
                return
            if not data:
                with contextlib.suppress(OSError):
                    dst.shutdown(socket.SHUT_WR)
                return
            try:
                if i is None:
                    dst.sendall(data)
                else:
                    with self._locks[i]:
                        dst.sendall(data)
                    self.recent[i].append(data)
                    self.forwarded[i] += 1
            except OSError:
                return

    def inject(self, i: int, data: bytes) -> None:
        sock = self._to_station[i]
        if sock is None:
            return
        with self._locks[i], contextlib.suppress(OSError):
            sock.sendall(data)
            self.injected += 1

    def glue(self, i: int, data: bytes) -> None:
        """On a byte stream there is no datagram to glue to: the same as :meth:`inject`."""
        self.inject(i, data)

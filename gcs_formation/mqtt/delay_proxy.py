"""A TCP relay that delays every byte by a fixed time each way: broker latency on one machine.

``python3 -m gcs_formation.mqtt.delay_proxy --listen-port P --target HOST:PORT --delay-ms D``
listens on 127.0.0.1:P (0: a free port) and relays each connection to HOST:PORT, holding
every chunk D ms in each direction (order kept, no batching: each chunk leaves D ms after it
arrived). It prints ``delay-proxy: ready PORT`` once it listens. ``demo --distributed
--broker-latency-ms D`` puts one in front of the broker for the agents: a neighbour's state
then travels agent → proxy → broker → proxy → agent and arrives at least 2·D later.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import socket
import sys


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                delay_s: float) -> None:
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[tuple[float, bytes] | None] = asyncio.Queue()

    async def feed() -> None:
        try:
            while data := await reader.read(65536):
                queue.put_nowait((loop.time() + delay_s, data))
        finally:
            queue.put_nowait(None)

    async def drain() -> None:
        try:
            while (item := await queue.get()) is not None:
                due, data = item
                await asyncio.sleep(max(0.0, due - loop.time()))
                writer.write(data)
                await writer.drain()
        finally:
            writer.close()

    with contextlib.suppress(OSError, ConnectionError):
        await asyncio.gather(feed(), drain())


async def serve(listen_port: int, host: str, port: int, delay_s: float) -> None:
    async def handle(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        try:
            ur, uw = await asyncio.open_connection(host, port)
        except OSError:
            w.close()
            return
        for s in (w, uw):
            sock = s.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        await asyncio.gather(_pipe(r, uw, delay_s), _pipe(ur, w, delay_s))

    server = await asyncio.start_server(handle, "127.0.0.1", listen_port)
    bound = server.sockets[0].getsockname()[1]
    print(f"delay-proxy: ready {bound}", flush=True)
    async with server:
        await server.serve_forever()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="delay_proxy", description=__doc__)
    p.add_argument("--listen-port", type=int, default=0)
    p.add_argument("--target", required=True, metavar="HOST:PORT")
    p.add_argument("--delay-ms", type=float, required=True)
    a = p.parse_args(argv)
    host, _, port = a.target.rpartition(":")
    if not port.isdigit() or not (a.delay_ms >= 0):
        print("delay-proxy: error: --target HOST:PORT and --delay-ms >= 0", file=sys.stderr)
        return 2
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(serve(a.listen_port, host or "127.0.0.1", int(port), a.delay_ms / 1000.0))
    return 0


if __name__ == "__main__":
    sys.exit(main())

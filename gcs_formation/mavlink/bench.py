"""Micro-benchmark of the MAVLink layer: ``python3 -m gcs_formation.mavlink.bench [N]``.

Prints a table: decoding a LOCAL_POSITION_NED frame, the snapshot update per message,
``send_setpoint``, and the COMMAND_LONG → COMMAND_ACK round trip over localhost UDP against a
minimal pymavlink responder in the same process; and what the flight log and signing add per
frame: the tlog tap, signing a frame, checking a signature. Figures are per call, on this
machine, as it is loaded at the time; they are shown, never asserted.
"""

from __future__ import annotations

import asyncio
import statistics
import sys
import time
from typing import Any

from gcs_formation.mavlink.codec import PeerCodec, mav
from gcs_formation.mavlink.link import Link
from gcs_formation.mavlink.vehicle import Vehicle


class _Responder(asyncio.DatagramProtocol):
    """Heartbeats as sysid 1 and acks every COMMAND_LONG: the smallest real peer."""

    def __init__(self, station: tuple[str, int]):
        self.station = station
        self.rx = mav.MAVLink(None, 0, 0)
        self.tx = mav.MAVLink(None, 1, 1)
        self.transport: Any = None

    def connection_made(self, transport: Any) -> None:
        self.transport = transport
        self.send(self.tx.heartbeat_encode(2, 12, 1, 0, 3))

    def send(self, msg: Any) -> None:
        self.transport.sendto(bytes(msg.pack(self.tx)), self.station)
        # pack() does not advance the sequence: a sender stuck at one number looks like
        # two interleaved senders to the link (every packet a backward jump).
        self.tx.seq = (self.tx.seq + 1) % 256

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        for m in self.rx.parse_buffer(data) or []:
            if m.get_type() == "COMMAND_LONG":
                self.send(self.tx.command_ack_encode(m.command, 0, 0, 0, 255, 190))


def _per_call_us(fn: Any, n: int) -> float:
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1e6


async def _run(n: int) -> list[tuple[str, str]]:
    tx = mav.MAVLink(None, 1, 1)
    frame = bytes(tx.local_position_ned_encode(1, 1, 2, 3, 4, 5, 6).pack(tx))
    codec = PeerCodec(255, 190)
    decode_us = _per_call_us(lambda: codec.decode(frame), n)
    rows = [("decode LOCAL_POSITION_NED frame", f"{decode_us:.1f} us")]
    rows += _signing_and_tlog(n)
    loop = asyncio.get_running_loop()
    async with Link("udpin://127.0.0.1:0") as link:
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _Responder(link.local_address), local_addr=("127.0.0.1", 0))
        try:
            async with Vehicle(link, 1) as v:
                await v.connect(10, request_streams=False)
                msg = mav.MAVLink_local_position_ned_message(1, 1, 2, 3, 4, 5, 6)
                msg._header = mav.MAVLink_header(32, srcSystem=1, srcComponent=1)

                def update_and_read() -> None:
                    v.on_message(msg, 1.0)
                    _ = v.telemetry

                rows.append(("snapshot update + read per message",
                             f"{_per_call_us(lambda: v.on_message(msg, 1.0), n):.1f} us / "
                             f"{_per_call_us(update_and_read, n):.1f} us"))
                send_us = _per_call_us(
                    lambda: v.send_setpoint(vel_ned_mps=(1, 2, 3), acc_ned_mps2=(0, 0, 0)), n)
                rows.append(("send_setpoint (vel + acc)", f"{send_us:.1f} us"))
                await asyncio.sleep(0.5)  # let the responder drain the setpoint burst
                rtts = [(await v.arm()).rtt_s * 1e3 for _ in range(100)]
                rows.append(("COMMAND_LONG -> ACK, localhost UDP",
                             f"median {statistics.median(rtts):.2f} ms, "
                             f"p99 {sorted(rtts)[98]:.2f} ms"))
        finally:
            transport.close()
    return rows


def _signing_and_tlog(n: int) -> list[tuple[str, str]]:
    import os
    import tempfile

    from gcs_formation.mavlink.signing import SigningKey, Verifier
    from gcs_formation.mavlink.tlog import TlogWriter

    key = os.urandom(32)
    sp = mav.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 3072, *([0.1] * 11))
    plain, signed = PeerCodec(255, 190), PeerCodec(255, 190, key)
    enc_us = _per_call_us(lambda: plain.encode(sp), n)
    sig_us = _per_call_us(lambda: signed.encode(sp), n)
    frame = PeerCodec(1, 1, key).encode(mav.MAVLink_local_position_ned_message(1, 1, 2, 3, 4,
                                                                               5, 6))
    verifier = Verifier(SigningKey(key))

    def verify() -> None:
        verifier.check(frame)
        verifier._streams.clear()  # the same frame again would be a replay

    with tempfile.TemporaryDirectory() as tmp:
        w = TlogWriter(os.path.join(tmp, "bench.tlog"))
        tap_us = _per_call_us(lambda: w.record(frame, False), n)
        w.close()
    return [("encode setpoint, unsigned / signed", f"{enc_us:.1f} us / {sig_us:.1f} us"),
            ("check a signature (require)", f"{_per_call_us(verify, n):.1f} us"),
            ("tlog tap per frame (buffered)", f"{tap_us:.2f} us")]


def main(argv: list[str] | None = None) -> int:
    """Print the table; ``argv[0]`` is the number of calls per figure (default 20000)."""
    args = sys.argv[1:] if argv is None else argv
    n = int(args[0]) if args else 20000
    rows = asyncio.run(_run(n))
    width = max(len(r[0]) for r in rows)
    print(f"{'gcs_formation.mavlink, per call':<{width}}  value")
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

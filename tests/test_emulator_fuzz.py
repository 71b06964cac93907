"""Fuzz: 100,000 random and mutated MAVLink frames at one vehicle's real socket.

The emulator must not crash, must still answer a command afterwards (COMMAND_ACK), and its
exit stats must count what it rejected. The frames are seeded (reproducible) and of six kinds:

* ``random``: random bytes (1-40 of them);
* ``flip``: a valid frame with 1-3 bits flipped;
* ``truncated``: a valid frame cut short;
* ``bad_crc``: a valid frame whose checksum is wrong;
* ``random_msg``: a well-formed frame (correct CRC) of a random message id of the dialect with
  random field values: NaN, inf, huge and denormal floats, random ints, random chars, and
  ``target_system`` = the vehicle so the handlers really run;
* ``huge_len``: a MAVLink 2 or 1 header declaring up to 255 payload bytes followed by fewer.

Valid frames come from a pool built once (pymavlink's packer computes CRCs in pure Python, so
each mutation reuses a pooled frame rather than packing anew). The 100,000-frame run goes over
ArduPilot's TCP port (no loss, so every frame reaches the parser) and again over PX4's UDP port,
one frame per datagram (where the kernel may drop some under load).
"""

from __future__ import annotations

import math
import os
import random
import select
import socket
import threading
import time
from typing import Any

import pytest
from emulator_process import SimBridge, running_sim_bridge

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink

SIZES = {"uint8_t": 1, "int8_t": 1, "char": 1, "uint16_t": 2, "int16_t": 2, "uint32_t": 4,
         "int32_t": 4, "float": 4, "uint64_t": 8, "int64_t": 8, "double": 8}
KINDS = ("random", "flip", "truncated", "bad_crc", "random_msg", "huge_len")
WEIGHTS = (15, 20, 15, 15, 25, 10)
# Valid messages a ground station sends, the ones with the richest handlers.
COMMANDS = (400, 176, 22, 21, 20, 511, 512, 520, 519, 178, 192, 300, 0, 65535)
PARAM_NAMES = (b"GUID_TIMEOUT", b"MIS_TAKEOFF_ALT", b"COM_OF_LOSS_T", b"SYSID_THISMAV",
               b"MAV_SYS_ID", b"DISARM_DELAY", b"", b"\xff" * 16, b"X" * 16)


# ----------------------------------------------------------------------------- frame generator

class Fuzzer:
    """Seeded source of fuzz frames (bytes), ``target`` = the vehicle's sysid."""

    def __init__(self, seed: int, target: int) -> None:
        self.rng = random.Random(seed)
        self.target = target
        self.packer = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.classes = list(mavlink.mavlink_map.values())
        self.pool = [self.random_msg() for _ in range(1500)] + self.gcs_messages(1500)

    def rfloat(self) -> float:
        r = self.rng.random()
        if r < 0.1:
            return math.nan
        if r < 0.15:
            return self.rng.choice((math.inf, -math.inf))
        if r < 0.3:
            return self.rng.choice((0.0, 1.0, -1.0, 3.4e38, -3.4e38, 1e-45, 148.0, 33.0))
        return self.rng.gauss(0.0, 100.0)

    def rint(self, ftype: str) -> int:
        bits = SIZES[ftype] * 8
        if ftype.startswith("u"):
            return self.rng.randrange(0, 1 << bits)
        return self.rng.randrange(-(1 << (bits - 1)), 1 << (bits - 1))

    def value(self, name: str, ftype: str, alen: int) -> Any:
        if name == "target_system":
            return self.target if self.rng.random() < 0.8 else self.rng.randrange(256)
        if name == "target_component":
            return self.rng.choice((0, 1, 1, 1, self.rng.randrange(256)))
        if ftype == "char":
            n = self.rng.randrange(alen + 1) if alen else 1
            return bytes(self.rng.randrange(256) for _ in range(n))
        if ftype in ("float", "double"):
            return [self.rfloat() for _ in range(alen)] if alen else self.rfloat()
        return [self.rint(ftype) for _ in range(alen)] if alen else self.rint(ftype)

    def pack(self, msg: Any) -> bytes:
        # A random source id per frame too: some vehicles care who sent what.
        self.packer.srcSystem = self.rng.choice((255, 255, 245, self.rng.randrange(256)))
        self.packer.seq = self.rng.randrange(256)
        return bytes(msg.pack(self.packer))

    def random_msg(self) -> bytes:
        cls = self.rng.choice(self.classes)
        lens = [cls.array_lengths[cls.ordered_fieldnames.index(n)] for n in cls.fieldnames]
        fields = zip(cls.fieldnames, cls.fieldtypes, lens, strict=True)
        args = [self.value(n, t, a) for n, t, a in fields]
        return self.pack(cls(*args))

    def gcs_messages(self, n: int) -> list[bytes]:
        """Plausible ground-station traffic with hostile values."""
        out, r, t = [], self.rng, self.target
        for _ in range(n):
            kind = r.randrange(5)
            if kind == 0:
                msg = mavlink.MAVLink_command_long_message(
                    t, r.choice((0, 1)), r.choice(COMMANDS), r.randrange(256),
                    *(self.rfloat() for _ in range(7)))
            elif kind == 1:
                msg = mavlink.MAVLink_set_position_target_local_ned_message(
                    r.randrange(1 << 32), t, 1, r.choice((1, 7, 8, 9, 0, 255)),
                    r.choice((3135, 3079, 3072, 0x0DC7, 0x0FFF, 0x0200 | 3135, r.randrange(65536))),
                    *(self.rfloat() for _ in range(11)))
            elif kind == 2:
                msg = mavlink.MAVLink_param_set_message(
                    t, 1, r.choice(PARAM_NAMES), self.rfloat(), r.randrange(12))
            elif kind == 3:
                msg = mavlink.MAVLink_request_data_stream_message(
                    t, 1, r.randrange(256), r.randrange(65536), r.randrange(3))
            else:
                msg = mavlink.MAVLink_set_mode_message(t, r.randrange(256), r.randrange(1 << 32))
            out.append(self.pack(msg))
        return out

    def frame(self, kind: str) -> bytes:
        r = self.rng
        if kind == "random":
            return r.randbytes(r.randrange(1, 41))
        if kind == "random_msg":
            return r.choice(self.pool)
        base = bytearray(r.choice(self.pool))
        if kind == "flip":
            for _ in range(r.randrange(1, 4)):
                i = r.randrange(len(base) * 8)
                base[i // 8] ^= 1 << (i % 8)
            return bytes(base)
        if kind == "truncated":
            return bytes(base[: r.randrange(1, len(base))])
        if kind == "bad_crc":
            crc_at = len(base) - (15 if base[2] & 1 else 2)   # MAVLink 2 signed frames: +13
            base[crc_at] ^= r.randrange(1, 256)
            return bytes(base)
        # huge_len: a header that promises more than follows.
        n = r.randrange(200, 256)
        if r.random() < 0.7:
            head = bytes([0xFD, n, r.randrange(256), 0, r.randrange(256), 255, 190,
                          r.randrange(256), r.randrange(256), r.randrange(256)])
        else:
            head = bytes([0xFE, n, r.randrange(256), 255, 190, r.randrange(256)])
        return head + r.randbytes(r.randrange(0, 40))

    def frames(self, n: int) -> tuple[list[bytes], dict[str, int]]:
        kinds = self.rng.choices(KINDS, weights=WEIGHTS, k=n)
        counts = {k: kinds.count(k) for k in KINDS}
        return [self.frame(k) for k in kinds], counts


# ----------------------------------------------------------------------------- vehicle check

class Reader:
    """Drains the vehicle's output (so its send buffer never fills) and collects COMMAND_ACKs.

    Polls with select() so that the socket itself keeps a long timeout for the fuzz sends (a
    loaded emulator may take a while to drain a full TCP window).
    """

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.acks: list[tuple[float, Any]] = []
        self.versions = 0
        self.stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop:
            try:
                readable, _, _ = select.select([self.sock], [], [], 0.2)
                if not readable:
                    continue
                data = self.sock.recv(65536)
            except (TimeoutError, BlockingIOError):
                continue
            except (OSError, ValueError):
                return                      # closed under us
            if not data:
                return
            for msg in self.parser.parse_buffer(data) or []:
                kind = msg.get_type()
                if kind == "COMMAND_ACK" and msg.target_system == 255:
                    self.acks.append((time.monotonic(), msg))
                elif kind == "AUTOPILOT_VERSION":
                    self.versions += 1


def still_answers(send: Any, reader: Reader) -> Any:
    """After the fuzz: the vehicle acks a plain REQUEST_MESSAGE(AUTOPILOT_VERSION) from us."""
    # Let queued fuzz be processed: wait until no ack has come for 1 s.
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        last = reader.acks[-1][0] if reader.acks else 0.0
        if time.monotonic() - last > 1.0:
            break
        time.sleep(0.2)
    cmd = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    frame = bytes(mavlink.MAVLink_command_long_message(
        1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
        mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0).pack(cmd))
    versions0 = reader.versions
    for _attempt in range(5):
        t_sent = time.monotonic()
        send(frame)
        t_end = t_sent + 3.0
        while time.monotonic() < t_end:
            for t, ack in list(reader.acks):
                if t >= t_sent and ack.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
                    assert ack.result == mavlink.MAV_RESULT_ACCEPTED, ack
                    deadline = time.monotonic() + 5
                    while reader.versions == versions0 and time.monotonic() < deadline:
                        time.sleep(0.05)
                    assert reader.versions > versions0, "acked but no AUTOPILOT_VERSION sent"
                    return ack
            time.sleep(0.05)
    raise AssertionError("the vehicle no longer answers COMMAND_LONG after the fuzz")


def check_exit(sb: SimBridge, sent_kinds: dict[str, int], lossless: bool) -> dict[str, Any]:
    """After the emulator exited: clean exit, and its stats counted the rejects."""
    out = "\n".join(sb.lines + sb.stderr_lines)
    assert "Traceback" not in out, out[-4000:]
    assert sb.returncode == 0, f"sim-bridge exit code {sb.returncode}:\n{out[-3000:]}"
    assert 1 in sb.stats, f"no stats row for sysid 1:\n{out[-3000:]}"
    row = sb.stats[1]
    print(f"sent {sent_kinds}; stats row {row}")
    reasons = row["reasons"]
    assert row["rejected"] == sum(reasons.values())
    assert reasons.get("handler_error", 0) == 0, f"a handler raised on fuzz input: {reasons}"
    if lossless:
        # Every corrupted frame that reached the parser is counted somewhere: bad CRC, garbage
        # or malformed. Resynchronisation can merge neighbours, hence the margins.
        assert reasons.get("bad_crc", 0) >= sent_kinds["bad_crc"] // 2
        assert reasons.get("garbage", 0) > 0
        assert row["rejected"] >= (sent_kinds["bad_crc"] + sent_kinds["flip"]) // 2
        assert row["in"] >= sent_kinds["random_msg"] // 4
    else:
        assert row["rejected"] > 0 and reasons.get("bad_crc", 0) > 0
    return row


@pytest.mark.timeout(300)
def test_fuzz_100k_frames_over_tcp_vehicle_survives_and_counts() -> None:
    fuzzer = Fuzzer(seed=20261213, target=1)
    frames, kinds = fuzzer.frames(100_000)
    with running_sim_bridge(vehicles=1, autopilot="ardupilot") as sb:
        sock = socket.create_connection(("127.0.0.1", sb.tcp_port(0)), timeout=10)
        sock.settimeout(60)                              # sends may wait for a busy vehicle
        reader = Reader(sock)
        try:
            for i in range(0, len(frames), 500):
                sock.sendall(b"".join(frames[i:i + 500]))
            # Zero padding completes any frame a huge_len header left open, so the parser is
            # back in sync before the real command.
            sock.sendall(bytes(600))
            assert sb.proc.poll() is None, "sim-bridge died during the fuzz"
            still_answers(sock.sendall, reader)
        finally:
            reader.stop = True
            reader.thread.join(5)
            sock.close()
    row = check_exit(sb, kinds, lossless=True)
    assert row["rejected"] > 10_000


@pytest.mark.timeout(300)
def test_fuzz_100k_frames_over_udp_px4_vehicle_survives_and_counts() -> None:
    fuzzer = Fuzzer(seed=7, target=1)
    frames, kinds = fuzzer.frames(100_000)
    with running_sim_bridge(vehicles=1, autopilot="px4") as sb:
        listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            listen.bind(("127.0.0.1", sb.udp_port(0)))
            listen.settimeout(30)
            _, vehicle = listen.recvfrom(65536)          # the PX4 vehicle speaks first
            reader = Reader(listen)
            try:
                for i, frame in enumerate(frames):
                    # One frame per datagram: PX4 parses each datagram on its own.
                    listen.sendto(frame, vehicle)
                    if i % 200 == 199:
                        time.sleep(0.002)                # let the vehicle drain its socket
                assert sb.proc.poll() is None, "sim-bridge died during the fuzz"
                still_answers(lambda b: listen.sendto(b, vehicle), reader)
            finally:
                reader.stop = True
                reader.thread.join(5)
        finally:
            listen.close()
    row = check_exit(sb, kinds, lossless=False)
    # Datagrams may be dropped by the kernel under load, so only a loose lower bound.
    assert row["rejected"] > 10_000 and row["in"] > 5_000, row


def test_fuzzer_is_seeded_and_mixes_all_kinds() -> None:
    a, ka = Fuzzer(seed=3, target=1).frames(2000)
    b, kb = Fuzzer(seed=3, target=1).frames(2000)
    assert a == b and ka == kb
    assert all(ka[k] > 0 for k in KINDS)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    good = [m for f in a for m in (parser.parse_buffer(f) or [])
            if not isinstance(m, mavlink.MAVLink_bad_data)]
    assert len(good) > 100          # the pool really holds valid, decodable frames

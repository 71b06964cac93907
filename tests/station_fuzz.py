"""Fuzzing the station's links while it flies: the frames, and one flight under them.

Shared by ``tests/test_station_fuzz.py`` (a few thousand frames) and
``benchmarks/fuzz_station.py`` (100,000 frames, and a table). The frames reach the station's
``udpin`` port through :class:`tests.udp_relay.UdpRelay` from the *vehicle's own peer* (what a
corrupting radio delivers), one per datagram, or (every tenth) glued after the real frames of
a datagram, of these kinds
(seeded):

* ``random``: 1-300 random bytes (a third start with a MAVLink magic byte);
* ``flip``: a valid frame with 1-3 bits flipped;
* ``truncated``: a valid frame cut short (the head of a frame left at the end of a datagram);
* ``bad_crc``: a valid frame with a wrong checksum;
* ``bad_len``: a valid frame whose length byte is wrong (longer or shorter);
* ``unknown_msgid``: a well-framed MAVLink 2 frame of a message id the dialect lacks;
* ``nan``: a valid LOCAL_POSITION_NED / ATTITUDE *from the vehicle itself* (its sysid and
  compid 1, correct CRC) with NaN or infinite fields;
* ``other_sysid``: valid frames of random message types and field values (NaN, inf, huge,
  random ints and chars) from sysids that are no vehicle of the fleet: demultiplexing,
  unknown systems;
* ``mav1``: the same in MAVLink 1 framing, bit-flipped.

Valid frames from the vehicle's own sysid with *finite* values (or with NaN in a message the
station does not drop, HOME_POSITION's) are not fuzz but spoofing: a HEARTBEAT with another
mode takes the vehicle out of the formation, a burst with foreign sequence numbers reads as
two vehicles with one sysid and stops the station, as they should on an unsigned link; signing
(``station.signing.mode: require``) is the defence, tested apart.
"""

from __future__ import annotations

import math
import os
import random
import resource
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mavlink

KINDS = ("random", "flip", "truncated", "bad_crc", "bad_len", "unknown_msgid", "nan",
         "other_sysid", "mav1")
WEIGHTS = (15, 15, 12, 12, 10, 8, 12, 10, 6)
SIZES = {"uint8_t": 1, "int8_t": 1, "char": 1, "uint16_t": 2, "int16_t": 2, "uint32_t": 4,
         "int32_t": 4, "float": 4, "uint64_t": 8, "int64_t": 8, "double": 8}


class StationFuzzer:
    """Seeded fuzz frames for a vehicle ``sysid`` (``fleet``: every vehicle sysid)."""

    def __init__(self, seed: int, sysid: int, fleet: set[int]):
        self.rng = random.Random(seed)
        self.sysid = sysid
        self.others = [s for s in range(2, 250) if s not in fleet]
        self.classes = list(mavlink.mavlink_map.values())
        self.v2 = mavlink.MAVLink(None, sysid, 1)
        self.pool = [self._telemetry() for _ in range(300)]
        self.foreign = [self._random_msg(v1=False) for _ in range(400)]
        self.foreign1 = [self._random_msg(v1=True) for _ in range(200)]
        self.nan = [self._nan_msg() for _ in range(300)]

    def _f(self) -> float:
        r = self.rng.random()
        if r < 0.15:
            return math.nan
        if r < 0.25:
            return self.rng.choice((math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45))
        return self.rng.gauss(0.0, 50.0)

    def _telemetry(self) -> bytes:
        """A plausible frame of the vehicle (mutated before use, never sent valid)."""
        r = self.rng
        self.v2.seq = r.randrange(256)
        kind = r.randrange(3)
        if kind == 0:
            m = mavlink.MAVLink_local_position_ned_message(r.randrange(1 << 31), *(
                r.gauss(0, 5) for _ in range(6)))
        elif kind == 1:
            m = mavlink.MAVLink_attitude_message(r.randrange(1 << 31), *(
                r.gauss(0, 1) for _ in range(6)))
        else:
            m = mavlink.MAVLink_heartbeat_message(2, 12, 0x81, 6 << 16, 4, 3)
        return bytes(m.pack(self.v2))

    def _nan_msg(self) -> bytes:
        r = self.rng
        self.v2.seq = r.randrange(256)
        kind = r.randrange(2)
        nan = [math.nan, math.inf, -math.inf]
        if kind == 0:
            vals = [r.gauss(0, 5) for _ in range(6)]
            for i in r.sample(range(6), r.randrange(1, 7)):
                vals[i] = r.choice(nan)
            m = mavlink.MAVLink_local_position_ned_message(r.randrange(1 << 31), *vals)
        elif kind == 1:
            m = mavlink.MAVLink_attitude_message(r.randrange(1 << 31), *(
                r.choice(nan) for _ in range(6)))
        return bytes(m.pack(self.v2))

    def _value(self, ftype: str, alen: int) -> Any:
        r = self.rng
        if ftype == "char":
            return bytes(r.randrange(256) for _ in range(r.randrange(alen + 1) if alen else 1))
        if ftype in ("float", "double"):
            return [self._f() for _ in range(alen)] if alen else self._f()
        bits = SIZES[ftype] * 8
        lo, hi = (0, 1 << bits) if ftype.startswith("u") else (-(1 << (bits - 1)),
                                                               1 << (bits - 1))
        return [r.randrange(lo, hi) for _ in range(alen)] if alen else r.randrange(lo, hi)

    def _random_msg(self, *, v1: bool) -> bytes:
        r = self.rng
        while True:
            cls = r.choice(self.classes)
            if not v1 or cls.id < 256:
                break
        lens = [cls.array_lengths[cls.ordered_fieldnames.index(n)] for n in cls.fieldnames]
        args = [self._value(t, a) for t, a in zip(cls.fieldtypes, lens, strict=True)]
        enc = mavlink.MAVLink(None, r.choice(self.others), r.randrange(256))
        enc.seq = r.randrange(256)
        try:
            return bytes(cls(*args).pack(enc, force_mavlink1=v1))
        except Exception:  # a random value the packer refuses: a plain heartbeat instead
            return bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(enc))

    def frame(self, kind: str) -> bytes:
        r = self.rng
        if kind == "random":
            data = r.randbytes(r.randrange(1, 301))
            if r.random() < 0.33:
                data = bytes([r.choice((0xFD, 0xFE))]) + data
            return data
        if kind == "nan":
            return r.choice(self.nan)
        if kind == "other_sysid":
            return r.choice(self.foreign)
        base = bytearray(r.choice(self.foreign1 if kind == "mav1" else self.pool))
        if kind in ("flip", "mav1"):
            # Distinct bits: flipping one twice would give back a valid frame (a spoof).
            for i in r.sample(range(len(base) * 8), r.randrange(1, 4)):
                base[i // 8] ^= 1 << (i % 8)
        elif kind == "truncated":
            # At least 3 bytes short: a frame one byte short is completed into the original,
            # valid frame by whatever byte comes next with probability 1/256 (a real frame's
            # magic 0xFD after a UDP datagram, any byte on TCP) — a spoof, not a truncation.
            base = base[: r.randrange(1, len(base) - 2)]
        elif kind == "bad_crc":
            base[-2] ^= r.randrange(1, 256)
        elif kind == "bad_len":
            base[1] = (base[1] + r.choice((-1, 1)) * r.randrange(1, 60)) % 256
        elif kind == "unknown_msgid":
            base[7:10] = bytes((0xF0 | r.randrange(16), r.randrange(256), 0xFF))
            base[-2:] = r.randbytes(2)
        return bytes(base)

    def frames(self, n: int) -> tuple[list[bytes], Counter[str]]:
        kinds = self.rng.choices(KINDS, weights=WEIGHTS, k=n)
        return [self.frame(k) for k in kinds], Counter(kinds)


def fuzz_into(relay: Any, fuzzers: list[StationFuzzer], total: int, duration_s: float,
              stop: threading.Event, sent: Counter[str]) -> None:
    """Spread ``total`` frames over ``duration_s`` (wall) across the relay's vehicles; every
    tenth is glued after the real frames of the vehicle's next datagram instead of alone."""
    per = total // len(fuzzers)
    batches = [f.frames(per) for f in fuzzers]
    for _, counts in batches:
        sent.update(counts)
    rate = total / max(duration_s, 0.1)
    t0 = time.monotonic()
    k = 0
    for j in range(per):
        for i, (frames, _) in enumerate(batches):
            if stop.is_set():
                return
            if j % 10 == 9:
                relay.glue(i, frames[j])  # after the real frames of the next datagram
            else:
                relay.inject(i, frames[j])
            k += 1
        ahead = t0 + k / rate - time.monotonic()
        if ahead > 0:
            time.sleep(ahead)
    sent["_done_s"] = int(time.monotonic() - t0)


def fly_fuzzed(tmp: Path, *, frames: int, duration_s: float, seed: int = 1,
               autopilot: str = "px4", timeout_s: float = 400.0,
               hold_s: float = 2.0) -> dict[str, Any]:
    """Fly the short three-vehicle scenario (tests/data/station-three.yaml) through a relay
    that injects ``frames`` fuzz frames over ``duration_s``; returns the report, what was
    sent, the station's exit status, stderr and its CPU time. ``autopilot="px4"`` goes over
    UDP (:class:`tests.udp_relay.UdpRelay`), ``"ardupilot"`` over TCP
    (:class:`tests.tcp_relay.TcpRelay`: the junk lands between chunks of the byte stream)."""
    import json

    import yaml

    from gcs_formation.emulator import (
        EmulatorProcess,
        fleet_for,
        free_tcp_base,
        free_udp_ports,
    )
    from tests.tcp_relay import TcpRelay
    from tests.udp_relay import UdpRelay

    data = Path(__file__).parent / "data" / "station-three.yaml"
    raw = yaml.safe_load(data.read_text())
    n = len(raw["vehicles"])
    tcp = autopilot == "ardupilot"
    if tcp:
        base = free_tcp_base(n)
        relay_cm: Any = TcpRelay([base + 10 * i for i in range(n)])
        urls = [f"tcp://127.0.0.1:{p}" for p in relay_cm.station_ports]
    else:
        ports = free_udp_ports(n)
        relay_cm = UdpRelay(ports)
        urls = [f"udpin://127.0.0.1:{p}" for p in ports]
    for v, url in zip(raw["vehicles"], urls, strict=True):
        v["url"] = url
        v["autopilot"] = autopilot
    flight = tmp / "flight.yaml"
    flight.write_text(yaml.safe_dump(raw))
    sent: Counter[str] = Counter()
    stop = threading.Event()
    report = tmp / "report.json"
    with relay_cm as relay:
        fleet = fleet_for([v["name"] for v in raw["vehicles"]],
                          [v["start_m"] for v in raw["vehicles"]], autopilot=autopilot,
                          home=(47.397742, 8.545594, 488.0),
                          udp_ports=None if tcp else relay.vehicle_ports,
                          tcp_base=base if tcp else None,
                          model="calibrated", extra={"ready_after_s": 1.0})
        sysids = {int(v["sysid"]) for v in raw["vehicles"]}
        fuzzers = [StationFuzzer(seed * 100 + i, int(v["sysid"]), sysids)
                   for i, v in enumerate(raw["vehicles"])]
        with EmulatorProcess(fleet, workdir=tmp):
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            p = subprocess.Popen(
                [sys.executable, "-m", "gcs_formation", "fly", str(flight), "--start-alt", "2",
                 "--no-table", "--report", str(report), "--hold", f"{hold_s:g}",
                 "--tlog", str(tmp / "flight.tlog")],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
            t = threading.Thread(target=fuzz_into,
                                 args=(relay, fuzzers, frames, duration_s, stop, sent),
                                 daemon=True)
            t.start()
            t_start = time.monotonic()
            cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            try:
                out, err = p.communicate(timeout=timeout_s)
                hung = False
            except subprocess.TimeoutExpired:
                p.kill()
                out, err = p.communicate()
                hung = True
            finally:
                stop.set()
                t.join(timeout=10)
            wall = time.monotonic() - t_start
            # fly is reaped, the emulator not yet: the children's CPU since is fly's.
            cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu_s = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    rep = json.loads(report.read_text()) if report.is_file() else {}
    return {"report": rep, "sent": sent, "returncode": p.returncode, "stderr": err,
            "stdout": out, "hung": hung, "wall_s": wall, "station_cpu_s": cpu_s,
            "injected": relay.injected, "forwarded": list(relay.forwarded)}

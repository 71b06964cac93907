"""The many-vehicle fast path against the one-vehicle-at-a-time path, on real UDP sockets.

Three vehicles, each a real ``Link`` (udpout) + ``Vehicle`` talking to its own UDP socket that
plays the vehicle: it sends LOCAL_POSITION_NED and HEARTBEAT frames built by pymavlink and
reads the setpoints the station sends. The same ``FormationLoop`` tick runs once through
``FleetBatch`` (fast) and once through ``Member`` (slow), with the same controller inputs;
every setpoint field (pymavlink-decoded) must be the same, for each setpoint form. Vehicles
sit in different EKF origins (a rotation and an offset each) and far from their slots, so the
frame change and the clamps are exercised.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import os
import socket
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.config import load_config
from gcs_formation.control.controller import FormationController
from gcs_formation.frames import CommonFrame
from gcs_formation.mavlink.codec import FIELD_IDS, PeerCodec, mav
from gcs_formation.mavlink.link import Link
from gcs_formation.mavlink.vehicle import Vehicle
from gcs_formation.station.clock import StationClock
from gcs_formation.station.core import Station
from gcs_formation.station.fleet import FleetBatch, Member
from gcs_formation.station.loop import FormationLoop
from gcs_formation.station.settings import shifted_law, station_settings

DATA = Path(__file__).parent / "data" / "station-three.yaml"
HOME = (47.397742, 8.545594, 488.0)
# Each vehicle's EKF origin: km apart so the frames' rotations differ measurably.
ORIGINS = [(47.397742, 8.545594, 488.0), (47.40, 8.56, 480.0), (47.39, 8.53, 495.0)]
POS_NED = [(3.0, -2.0, -6.0), (-1.0, 4.0, -4.0), (12.0, 9.0, -7.5)]
VEL_NED = [(0.5, 0.0, -0.2), (0.0, -1.2, 0.0), (2.5, 2.5, 0.3)]


@dataclasses.dataclass
class _Origin:
    lat_deg: float
    lon_deg: float
    alt_m: float


class _FakeVehicleSocket:
    """A UDP socket speaking as sysid ``sysid`` (pymavlink frames) to a station link."""

    def __init__(self, sysid: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.tx = mav.MAVLink(None, sysid, 1)
        self.rx = mav.MAVLink(None, 0, 0)

    def send(self, to: tuple[str, int], *msgs: object) -> None:
        data = b""
        for m in msgs:
            data += bytes(m.pack(self.tx))  # type: ignore[attr-defined]
            self.tx.seq = (self.tx.seq + 1) % 256
        self.sock.sendto(data, to)

    def setpoints(self) -> list[object]:
        out = []
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return out
            out += [m for m in self.rx.parse_buffer(data) or []
                    if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]


async def _rig(form: str):
    cfg = load_config(DATA)
    socks = [_FakeVehicleSocket(i + 1) for i in range(3)]
    links, vehicles, members = [], [], []
    frame = CommonFrame(_Origin(*HOME))
    for i, s in enumerate(socks):
        link = Link(f"udpout://127.0.0.1:{s.port}", heartbeat_hz=0)
        await link.__aenter__()
        v = Vehicle(link, i + 1, name=cfg.names[i], autopilot="px4")
        await v.__aenter__()
        links.append(link)
        vehicles.append(v)
        m = Member(i, cfg.names[i], v, "px4", form)
        m.placement = frame.place(_Origin(*ORIGINS[i]))
        members.append(m)
    for i, s in enumerate(socks):
        s.send(links[i].local_address,
               s.tx.heartbeat_encode(2, 12, 157, 6 << 16, 4),
               s.tx.local_position_ned_encode(1000 + i, *POS_NED[i], *VEL_NED[i]))
    for _ in range(100):
        if all(v.telemetry.local_position is not None for v in vehicles):
            break
        await asyncio.sleep(0.01)
    return cfg, socks, links, vehicles, members


def _loop(cfg, members, clock, batch: FleetBatch | None, form: str) -> FormationLoop:
    st = Station(cfg, clock=clock)   # not entered: only its safety checks are used
    settings = dataclasses.replace(station_settings(cfg), setpoint_form=form)
    law = shifted_law(cfg, np.zeros(3), settings)
    ctl = FormationController(law, leader_start_m=cfg.leader_start_m, settings=settings, seed=0)
    loop = FormationLoop(members, ctl, clock=clock, period_s=0.02, stale_after_s=5.0,
                         safety_fn=st._safety, batch=batch,
                         safety_batch=st._safety_batch if batch is not None else None)
    loop.streaming[:] = True
    return loop


@pytest.mark.parametrize("form", ["accel", "vel_accel", "pos_vel_accel"])
def test_fast_path_sends_what_the_slow_path_sends(form: str) -> None:
    async def run() -> None:
        cfg, socks, links, vehicles, members = await _rig(form)
        try:
            clock = StationClock()
            batch = FleetBatch(members)
            fast, slow = (_loop(cfg, members, clock, batch, form),
                          _loop(cfg, members, clock, None, form))
            now = clock.now_s()
            for a, b in zip(fast.snapshot(now), slow.snapshot(now), strict=True):
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
            for loop in (fast, slow):
                loop.tick(now)
            await asyncio.sleep(0.05)
            got = [s.setpoints() for s in socks]
            assert all(len(g) == 2 for g in got), [len(g) for g in got]
            clamped = 0
            for g in got:
                f, s = g
                for name in s.get_fieldnames():
                    if name == "time_boot_ms":
                        continue
                    assert getattr(f, name) == pytest.approx(getattr(s, name), abs=1e-6), name
                acc = math.hypot(s.afx, s.afy, s.afz)
                assert acc <= cfg.limits.accel_mps2 * (1 + 1e-6)
                clamped += acc > 0.99 * cfg.limits.accel_mps2
                assert s.get_seq() == f.get_seq() + 1   # one sequence per peer, shared
            assert clamped >= 1   # far from their slots: the clamp acted
            assert batch.sender.slow_sent == 0
        finally:
            for v, link in zip(vehicles, links, strict=True):
                await v.__aexit__(None, None, None)
                await link.__aexit__(None, None, None)
            for s in socks:
                s.sock.close()

    asyncio.run(run())


def test_fast_path_signs_through_pymavlink_when_the_link_signs() -> None:
    async def run() -> None:
        _cfg, socks, links, vehicles, members = await _rig("vel_accel")
        try:
            key = os.urandom(32)
            links[1].set_signing(2, key)
            batch = FleetBatch(members)
            batch.send(np.arange(3), pos_m=None, vel_mps=np.ones((3, 3)),
                       accel_mps2=np.zeros((3, 3)))
            await asyncio.sleep(0.05)
            raw = socks[1].sock.recv(65536)
            assert raw[2] & 1, "vehicle 2's setpoint is not signed"
            checker = mav.MAVLink(None, 0, 0)
            checker.signing.secret_key = key
            checker.signing.sig_err_limit = 0
            msgs = checker.parse_buffer(raw)
            assert msgs and msgs[0].get_type() == "SET_POSITION_TARGET_LOCAL_NED"
            assert batch.sender.slow_sent == 1
            assert not socks[0].sock.recv(65536)[2] & 1   # the others stay unsigned
        finally:
            for v, link in zip(vehicles, links, strict=True):
                await v.__aexit__(None, None, None)
                await link.__aexit__(None, None, None)
            for s in socks:
                s.sock.close()

    asyncio.run(run())


def test_fast_decode_matches_pymavlink_and_falls_back_on_damage() -> None:
    tx = mav.MAVLink(None, 3, 1)
    msgs = [tx.heartbeat_encode(2, 12, 157, 6 << 16, 4),
            tx.attitude_encode(5, 0.1, -0.2, 3.0, 0, 0, 0.5),
            tx.global_position_int_encode(1, 473977420, 85455940, 488000, 5000, -12, 0, 3,
                                          65535),
            tx.sys_status_encode(1, 2, 3, 400, 12000, -1, -1, 0, 0, 0, 0, 0, 0),
            tx.extended_sys_state_encode(0, 2), tx.command_ack_encode(176, 0, 0, 0, 255, 190),
            tx.timesync_encode(0, 123456789012), tx.gps_global_origin_encode(1, 2, 3, 0),
            tx.local_position_ned_encode(7, 1.5, -2.5, 0.0, 0.0, 0.0, 0.0),  # truncated zeros
            tx.gps_raw_int_encode(1, 3, 2, 3, 4, 5, 6, 7, 8, 9)]
    assert {m.get_msgId() for m in msgs[:8]} == FIELD_IDS
    data = b"".join(bytes(m.pack(tx)) for m in msgs)
    fast = PeerCodec(255, 190).decode(data, datagram=True)
    slow = PeerCodec(255, 190)._decode_slow(data, True)
    assert [m.get_type() for m in fast] == [m.get_type() for m in slow]
    for f, s in zip(fast, slow, strict=True):
        assert f.get_msgbuf() == bytes(s.get_msgbuf())
        if s.get_type() == "GPS_RAW_INT":
            continue   # kept raw: the station reads none of its fields
        for name in s.get_fieldnames():
            assert getattr(f, name) == getattr(s, name), (s.get_type(), name)
    bad = bytearray(data)
    bad[12] ^= 0xFF                    # inside the first frame's payload: its CRC fails
    codec = PeerCodec(255, 190)
    got = codec.decode(bytes(bad), datagram=True)
    assert len(got) == len(msgs) - 1 and codec.stats.corrupt_frames == 1

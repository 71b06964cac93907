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
import time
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
               # vehicle 3 in POSCTL (main mode 3), the others in OFFBOARD (6)
               s.tx.heartbeat_encode(2, 12, 157, (3 if i == 2 else 6) << 16, 4),
               s.tx.sys_status_encode(1, 2, 3, 400, 12000, -1, -1 if i == 1 else 60 + i,
                                      0, 0, 0, 0, 0, 0),
               s.tx.local_position_ned_encode(1000 + i, *POS_NED[i], *VEL_NED[i]))
    for _ in range(100):
        if all(v.telemetry.local_position is not None for v in vehicles):
            break
        await asyncio.sleep(0.01)
    return cfg, socks, links, vehicles, members


async def _close(vehicles, links, socks) -> None:
    for v in vehicles:
        await v.__aexit__(None, None, None)
    for link in links:
        await link.__aexit__(None, None, None)
    for s in socks:
        s.sock.close()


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
            # What the supervisor reads every tick: the same from the status table.
            (ok_f, names_f), (ok_s, names_s) = fast._modes(), slow._modes()
            assert ok_f.tolist() == ok_s.tolist() == [True, True, False]
            assert names_f == names_s == ["OFFBOARD", "OFFBOARD", "POSCTL"]
            np.testing.assert_array_equal(fast._batteries(), slow._batteries())
            assert np.isnan(slow._batteries()[1]) and slow._batteries()[0] == 60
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
            await _close(vehicles, links, socks)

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
            await _close(vehicles, links, socks)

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
            tx.home_position_encode(473977420, 85455940, 488000, 0.5, -1.0, 0.25,
                                    [1.0, 0.0, 0.5, -0.5], 0.0, 0.0, 0.0, 123),  # an array
            tx.local_position_ned_encode(7, 1.5, -2.5, 0.0, 0.0, 0.0, 0.0),  # truncated zeros
            tx.gps_raw_int_encode(1, 3, 2, 3, 4, 5, 6, 7, 8, 9)]
    assert {m.get_msgId() for m in msgs[:9]} == FIELD_IDS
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


def _mixed_datagram(tx) -> tuple[bytes, list]:
    msgs = [tx.heartbeat_encode(2, 12, 157, 6 << 16, 4),
            tx.local_position_ned_encode(7, 1.5, -2.5, 0.0, 0.0, 0.0, 0.0),  # truncated zeros
            tx.sys_status_encode(1, 2, 3, 400, 12000, -1, -1, 0, 0, 0, 0, 0, 0),
            tx.local_position_ned_encode(9, 1.0, 2.0, -3.0, 0.25, -0.5, 0.75),
            tx.param_value_encode(b"MPC_XY_P", 0.95, 9, 100, 3),  # through pymavlink
            tx.gps_raw_int_encode(1, 3, 2, 3, 4, 5, 6, 7, 8, 9)]
    frames = []
    for m in msgs:
        frames.append(bytes(m.pack(tx)))
        tx.seq = (tx.seq + 1) % 256
    return b"".join(frames), frames


def test_datagram_decode_counts_and_matches_pymavlink_and_keeps_frames_around_damage() -> None:
    tx = mav.MAVLink(None, 3, 1)
    data, _ = _mixed_datagram(tx)
    codec = PeerCodec(255, 190)
    got = codec.decode_datagram(data)
    want = PeerCodec(255, 190)._decode_slow(data, True)
    assert got is not None and len(got) == len(want) == 6
    for g, w in zip(got, want, strict=True):
        if type(g) is tuple:    # a position sample: sysid, compid, start, end, fields
            assert w.get_type() == "LOCAL_POSITION_NED"
            assert data[g[2]:g[3]] == bytes(w.get_msgbuf())
            assert (g[0], g[1]) == (3, 1)
            assert g[5:] == pytest.approx((w.time_boot_ms, w.x, w.y, w.z, w.vx, w.vy, w.vz))
            assert len(g[4]) == 28     # the payload, stripped zeros restored
        else:
            assert g.get_type() == w.get_type()
            assert g.get_msgbuf() == bytes(w.get_msgbuf())
    assert codec.stats.packets_received == 6 and codec.stats.packets_lost == 0
    # A lost frame shows as a sequence gap; a corrupt one in the middle costs only itself;
    # a NaN position is counted invalid and is not a sample (nor counted as received, nor
    # as lost).
    _, frames2 = _mixed_datagram(tx)
    bad = bytearray(frames2[2])
    bad[12] ^= 0xFF
    after = tx.seq
    tx.seq = frames2[4][4]        # in the place (and sequence) of the frame it replaces
    nan = bytes(tx.local_position_ned_encode(11, math.nan, 0, 0, 0, 0, 0).pack(tx))
    tx.seq = after
    got2 = codec.decode_datagram(frames2[0] + frames2[1] + bytes(bad) + frames2[3]
                                 + nan + frames2[5])
    assert got2 is not None
    kinds = ["LOCAL_POSITION_NED" if type(g) is tuple else g.get_type() for g in got2]
    assert kinds == ["HEARTBEAT", "LOCAL_POSITION_NED", "LOCAL_POSITION_NED", "GPS_RAW_INT"]
    assert type(got2[1]) is tuple and type(got2[2]) is not tuple  # after the damage: pymavlink
    assert codec.stats.corrupt_frames == 1 and codec.stats.invalid_frames == 1
    assert codec.stats.packets_received == 10
    # The corrupt frame's sequence is a gap; the NaN arrived whole (refused, not lost).
    assert codec.stats.packets_lost == 1


@pytest.fixture(params=["c", "python"])
def walk(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Each test twice: through the C walk, and through the Python one (as on a machine where
    no C compiler built it)."""
    from gcs_formation.mavlink import codec as codec_mod

    if request.param == "c" and codec_mod._fastwalk is None:
        pytest.skip("the C walk is not built (no C compiler at install)")
    if request.param == "python":
        monkeypatch.setattr(codec_mod, "_fastwalk", None)
    return request.param


async def _one_vehicle() -> tuple[_FakeVehicleSocket, Link, Vehicle]:
    sock = _FakeVehicleSocket(1)
    link = Link(f"udpout://127.0.0.1:{sock.port}", heartbeat_hz=0)
    await link.__aenter__()
    v = Vehicle(link, 1, name="v1", autopilot="px4")
    await v.__aenter__()
    return sock, link, v


def test_one_peer_for_many_vehicles_fills_the_table_and_packs_setpoints(walk: str) -> None:
    """30 vehicles behind one UDP socket (a router): their positions reach the table in one
    write per datagram (by the C walk, and by the Python one where no C compiler built it),
    and their setpoints leave packed into datagrams of at most ``DATAGRAM_MAX_BYTES``, each
    frame for its vehicle, the peer's sequence running on."""
    from gcs_formation.mavlink.batch import DATAGRAM_MAX_BYTES, PositionTable, SetpointBatch


    async def run() -> None:
        n = 30
        router = _FakeVehicleSocket(1)
        txs = [mav.MAVLink(None, i + 1, 1) for i in range(n)]
        link = Link(f"udpout://127.0.0.1:{router.port}", heartbeat_hz=0)
        await link.__aenter__()
        vehicles = []
        try:
            for i in range(n):
                v = Vehicle(link, i + 1, name=f"v{i + 1}", autopilot="px4")
                await v.__aenter__()
                vehicles.append(v)
            table = PositionTable(n)
            for i, v in enumerate(vehicles):
                v.use_table(table, i)
            frames = []
            for i, t in enumerate(txs):
                for m in (t.heartbeat_encode(2, 12, 157, 6 << 16, 4),
                          t.local_position_ned_encode(100 + i, i, -i, -5.0, 0.5, 0.0, 0.1)):
                    frames.append(bytes(m.pack(t)))
                    t.seq = (t.seq + 1) % 256
            router.sock.sendto(b"".join(frames[: n]), link.local_address)
            router.sock.sendto(b"".join(frames[n:]), link.local_address)
            for _ in range(100):
                if np.isfinite(table.data).all():
                    break
                await asyncio.sleep(0.01)
            np.testing.assert_allclose(table.pos_ned_m, [[i, -i, -5.0] for i in range(n)],
                                       atol=1e-6)
            assert table.time_boot_ms.tolist() == [100 + i for i in range(n)]
            assert vehicles[7].telemetry.local_position.pos_ned_m == pytest.approx((7, -7, -5))
            assert table.count.tolist() == [1] * n
            peer = next(iter(link._peers.values()))
            walked = peer.plan is not None and peer.plan.data is not None
            assert walked == (walk == "c")
            assert [v.stats().messages for v in vehicles] == [2] * n  # a heartbeat, a position
            sender = SetpointBatch(vehicles)
            acc = np.array([[0.1 * i, 0.0, 0.0] for i in range(n)])
            for _ in range(2):
                assert sender.send(np.arange(n), pos_ned_m=None, vel_ned_mps=None,
                                   acc_ned_mps2=acc).all()
            await asyncio.sleep(0.05)
            datagrams = []
            while True:
                try:
                    datagrams.append(router.sock.recv(65536))
                except BlockingIOError:
                    break
            assert len(datagrams) == 4 and max(map(len, datagrams)) <= DATAGRAM_MAX_BYTES
            got = [m for d in datagrams for m in router.rx.parse_buffer(d) or []]
            assert [m.target_system for m in got] == list(range(1, n + 1)) * 2
            assert [m.afx for m in got] == pytest.approx(acc[:, 0].tolist() * 2, abs=1e-6)
            seqs = [m.get_seq() for m in got]
            assert seqs == [(seqs[0] + k) % 256 for k in range(2 * n)]
            assert sender.slow_sent == 0
        finally:
            await _close(vehicles, [link], [router])

    asyncio.run(run())


def test_a_repeated_heartbeat_only_restamps_and_a_changed_one_is_seen_at_once(
        walk: str) -> None:
    """HEARTBEATs equal to the last one take the short path (their time only; on the C walk
    not even decoded again); the first one that differs (the vehicle left OFFBOARD) reaches
    the status part and the status table."""
    from gcs_formation.mavlink.batch import PositionTable, StatusTable


    async def run() -> None:
        sock, link, v = await _one_vehicle()
        try:
            table = StatusTable(1)
            v.use_status_table(table, 0)
            v.use_table(PositionTable(1), 0)     # a position sink: the C walk's link

            async def send_heartbeat(main_mode: int) -> float:
                before = v.stats().messages
                t0 = time.monotonic()
                sock.send(link.local_address,
                          sock.tx.heartbeat_encode(2, 12, 157, main_mode << 16, 4))
                for _ in range(200):
                    if v.stats().messages > before:
                        return t0
                    await asyncio.sleep(0.005)
                raise AssertionError("the heartbeat did not arrive")

            await send_heartbeat(6)
            first = v.part("status")
            assert first.mode == "OFFBOARD" and table.setpoint_mode[0] == 1
            await asyncio.sleep(0.05)
            kept = dict(next(iter(link._peers.values())).codec._last_frames)
            assert len(kept) == (1 if walk == "c" else 0)   # the C walk keeps the first one
            t_repeat = await send_heartbeat(6)
            hb = mav.MAVLINK_MSG_ID_HEARTBEAT
            assert hb in v._pending                              # the short path was taken
            if walk == "c":     # ... with the message decoded the first time, not again
                assert v._pending[hb][1] is next(iter(kept.values()))
            again = v.part("status")
            assert again.mode == "OFFBOARD" and again.received_s >= t_repeat > first.received_s
            assert v.telemetry.status == again
            assert v.heartbeat_age_s() is not None and v.heartbeat_age_s() < 1.0
            await send_heartbeat(3)                              # POSCTL: left OFFBOARD
            assert table.setpoint_mode[0] == 0 and table.mode[0] == "POSCTL"
            assert v.part("status").mode == v.telemetry.mode == "POSCTL"
        finally:
            await _close([v], [link], [sock])

    asyncio.run(run())


def test_table_positions_reach_subscribers_waiters_and_readers(walk: str) -> None:
    """A vehicle whose positions go into the table: a subscriber gets each one, a waiter
    wakes on the one it waits for, and a reader with neither sees the latest (on the C walk
    only watched vehicles are called per position; the others read their row when asked)."""
    from gcs_formation.mavlink.batch import PositionTable


    async def run() -> None:
        sock, link, v = await _one_vehicle()
        try:
            table = PositionTable(1)
            v.use_table(table, 0)

            def position(k: int) -> object:
                return sock.tx.local_position_ned_encode(k, float(k), 0.0, -5.0, 0, 0, 0)

            sock.send(link.local_address, sock.tx.heartbeat_encode(2, 12, 157, 6 << 16, 4))
            got: list[float] = []

            async def subscriber() -> None:
                async for lp in v.stream("local_position"):
                    got.append(lp.pos_ned_m[0])
                    if len(got) == 3:
                        return

            task = asyncio.ensure_future(subscriber())
            await asyncio.sleep(0.02)
            assert link._watched == {1}                # the subscriber watches
            for k in (1, 2, 3):
                sock.send(link.local_address, position(k))
                await asyncio.sleep(0.02)
            await asyncio.wait_for(task, 2.0)
            assert got == [1.0, 2.0, 3.0]
            assert link._watched == set()              # the subscriber has gone
            for k in (4, 5):
                sock.send(link.local_address, position(k))
                await asyncio.sleep(0.02)
            assert v.telemetry.local_position.pos_ned_m[0] == 5.0   # read from the row
            assert v.part("local_position").time_boot_ms == 5
            waiter = asyncio.ensure_future(v.wait_for(
                lambda t: t.local_position is not None and t.local_position.pos_ned_m[0] >= 7,
                2.0, "position 7"))
            await asyncio.sleep(0.02)
            for k in (6, 7):
                sock.send(link.local_address, position(k))
                await asyncio.sleep(0.02)
            t = await asyncio.wait_for(waiter, 2.0)
            assert t.local_position.pos_ned_m[0] == 7.0
            assert v.stats().messages == 1 + 7 and int(table.count[0]) == 7
        finally:
            await _close([v], [link], [sock])

    asyncio.run(run())



def _refused_datagrams(tx) -> list[bytes]:
    """Seven kept frames among four of an id the dialect lacks and two NaNs, in six datagrams;
    no sequence gap."""

    def frame(m: object) -> bytes:
        b = bytes(m.pack(tx))  # type: ignore[attr-defined]
        tx.seq = (tx.seq + 1) % 256
        return b

    def unknown() -> bytes:
        b = bytearray(frame(tx.heartbeat_encode(2, 12, 157, 6 << 16, 4)))
        b[7:10] = (0xB4, 0x01, 0x00)       # id 436: not in this pymavlink's dialect
        return bytes(b)

    def position(t: int, x: float = 1.0) -> bytes:
        return frame(tx.local_position_ned_encode(t, x, 2.0, -5.0, 0.0, 0.0, 0.0))

    hb = tx.heartbeat_encode(2, 12, 157, 6 << 16, 4)
    return [
        frame(hb) + position(1),
        position(2) + unknown() + position(3),          # unknown in the middle
        unknown() + unknown(),                           # a datagram of unknowns
        position(4, math.nan) + frame(hb),               # a refused position
        frame(tx.attitude_encode(5, math.nan, 0, 0, 0, 0, 0)) + position(6),
        position(7) + unknown(),                         # unknown at the end
    ]


async def _stats_when(link: Link, ok):
    for _ in range(300):
        s = link.stats()
        if ok(s):
            return s
        await asyncio.sleep(0.01)
    raise AssertionError(f"the frames did not arrive: {link.stats()}")


@pytest.mark.parametrize("sink", [True, False], ids=["table", "no-table"])
def test_frames_refused_for_their_content_are_not_counted_lost(walk: str, sink: bool) -> None:
    """A frame of an id this dialect lacks (PX4 streams several: CURRENT_MODE, ESC_INFO, ...)
    or with a NaN where the station reads numbers is dropped and counted as such, but it did
    arrive: its sender's sequence moves on, so it is not also reported as lost. (Every PX4
    SITL flight reported ~460 "lost" packets per vehicle that were these.) A real gap still
    counts."""
    from gcs_formation.mavlink.batch import PositionTable

    async def run() -> None:
        sock, link, v = await _one_vehicle()
        try:
            if sink:
                v.use_table(PositionTable(1), 0)
            for d in _refused_datagrams(sock.tx):
                sock.sock.sendto(d, link.local_address)
                await asyncio.sleep(0.01)
            s = await _stats_when(link, lambda s: s.unknown_frames >= 4)
            assert (s.packets_received, s.unknown_frames, s.invalid_frames) == (7, 4, 2)
            assert s.packets_lost == 0
            sock.tx.seq = (sock.tx.seq + 3) % 256          # three frames lost on the way
            sock.send(link.local_address,
                      sock.tx.local_position_ned_encode(8, 1, 2, -5, 0, 0, 0))
            s = await _stats_when(link, lambda s: s.packets_received >= 8)
            assert s.packets_lost == 3
            assert v.telemetry.local_position.time_boot_ms == 8
            # Refused frames out of sequence (garbage, a forger) move nothing: the next real
            # frame is no gap, and 80 of them do not make the sender look interleaved.
            real = sock.tx.seq
            for k in range(80):
                sock.tx.seq = (real + 100 + k) & 0xFF
                junk = bytearray(bytes(sock.tx.heartbeat_encode(2, 12, 157, 0, 4).pack(
                    sock.tx)))
                junk[7:10] = (0xB4, 0x01, 0x00)
                nan = bytes(sock.tx.local_position_ned_encode(
                    9, math.nan, 0, 0, 0, 0, 0).pack(sock.tx))
                sock.tx.seq = real
                sock.sock.sendto(bytes(junk) + nan, link.local_address)
                sock.send(link.local_address,
                          sock.tx.local_position_ned_encode(10 + k, 1, 2, -5, 0, 0, 0))
                real = sock.tx.seq
            s = await _stats_when(link, lambda s: s.packets_received >= 88)
            assert s.packets_lost == 3 and s.unknown_frames == 84 and s.invalid_frames == 82
            assert not next(iter(link._peers.values())).codec.interleaved
        finally:
            await _close([v], [link], [sock])

    asyncio.run(run())


def test_frames_refused_for_their_content_are_not_counted_lost_on_a_stream() -> None:
    """The same over TCP (a byte stream, cut anywhere: pymavlink's parser, ``decode``)."""

    async def run() -> None:
        writers: list[asyncio.StreamWriter] = []

        async def accept(_r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
            writers.append(w)

        server = await asyncio.start_server(accept, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        tx = mav.MAVLink(None, 1, 1)
        async with Link(f"tcp://127.0.0.1:{port}", heartbeat_hz=0) as link, \
                Vehicle(link, 1, name="v1", autopilot="px4") as v:
            for _ in range(300):
                if writers:
                    break
                await asyncio.sleep(0.01)
            stream = b"".join(_refused_datagrams(tx))
            for k in range(0, len(stream), 37):          # cut through frames
                writers[0].write(stream[k:k + 37])
                await writers[0].drain()
                await asyncio.sleep(0.002)
            s = await _stats_when(link, lambda s: s.unknown_frames >= 4)
            assert (s.packets_received, s.unknown_frames, s.invalid_frames) == (7, 4, 2)
            assert s.packets_lost == 0
            tx.seq = (tx.seq + 3) % 256
            writers[0].write(bytes(tx.local_position_ned_encode(8, 1, 2, -5, 0, 0, 0).pack(tx)))
            await writers[0].drain()
            s = await _stats_when(link, lambda s: s.packets_received >= 8)
            assert s.packets_lost == 3 and v.telemetry.local_position.time_boot_ms == 8
        for w in writers:
            w.close()
        server.close()
        await server.wait_closed()

    asyncio.run(run())


def test_the_flight_log_gets_every_kept_frame_in_order_through_either_walk(walk: str) -> None:
    """A link with a tap (the .tlog) receives through the C walk too: the tap gets every
    frame the link kept, in order, byte for byte (positions written straight into the table,
    a repeated HEARTBEAT, frames past damage), and nothing it refused or echoed."""
    from gcs_formation.mavlink.batch import PositionTable

    async def run() -> None:
        sock = _FakeVehicleSocket(1)
        tapped: list[bytes] = []
        link = Link(f"udpout://127.0.0.1:{sock.port}", heartbeat_hz=0,
                    tap=lambda frame, outgoing: None if outgoing else tapped.append(bytes(frame)))
        await link.__aenter__()
        v = Vehicle(link, 1, name="v1", autopilot="px4")
        await v.__aenter__()
        try:
            v.use_table(PositionTable(1), 0)
            tx, own = sock.tx, mav.MAVLink(None, 255, 190)
            want: list[bytes] = []

            def frame(m: object, keep: bool = True, sender: object = None) -> bytes:
                t = sender or tx
                b = bytes(m.pack(t))  # type: ignore[attr-defined]
                t.seq = (t.seq + 1) % 256  # type: ignore[attr-defined]
                if keep:
                    want.append(b)
                return b

            hb = tx.heartbeat_encode(2, 12, 157, 6 << 16, 4)
            unknown = bytearray(frame(hb, keep=False))
            unknown[7:10] = (0xB4, 0x01, 0x00)
            damaged = bytearray(frame(tx.gps_raw_int_encode(1, 3, 1, 2, 3, 4, 5, 6, 7, 8),
                                      keep=False))
            damaged[12] ^= 0xFF
            datagrams = [
                frame(hb) + frame(tx.local_position_ned_encode(1, 1, 2, -5, 0, 0, 0)),
                frame(hb) + bytes(unknown)                                # repeated; unknown
                + frame(tx.local_position_ned_encode(2, math.nan, 0, 0, 0, 0, 0), keep=False)
                + frame(own.heartbeat_encode(6, 8, 0, 0, 4), keep=False, sender=own),  # echo
                frame(tx.attitude_encode(3, 0.1, 0, 0, 0, 0, 0)) + bytes(damaged)
                + frame(tx.local_position_ned_encode(4, 3, 2, -5, 0, 0, 0))   # past damage
                + frame(tx.sys_status_encode(0, 0, 0, 500, 12000, -1, -1, 0, 0, 0, 0, 0, 0)),
            ]
            for d in datagrams:
                sock.sock.sendto(d, link.local_address)
                await asyncio.sleep(0.02)
            for _ in range(200):
                if len(tapped) >= len(want):
                    break
                await asyncio.sleep(0.01)
            assert tapped == want
            peer = next(iter(link._peers.values()))
            assert (peer.plan is not None and peer.plan.data is not None) == (walk == "c")
            assert v.telemetry.local_position.time_boot_ms == 4
        finally:
            await _close([v], [link], [sock])

    asyncio.run(run())

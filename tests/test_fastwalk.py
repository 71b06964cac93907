"""The C walk (``PeerCodec.walk_into``, gcs_formation/mavlink/_fastwalk.c) against the Python
walk (``PeerCodec.decode_datagram``): the same datagrams through both must give the same
counters, the same sequence state, the same positions in the table and the same other frames
in the same order. The datagrams hold what a link meets: several senders, truncated payloads,
NaNs, sequence gaps, two senders interleaved on one sysid, the station's own echo, a message
pymavlink must decode, damage in the middle, a message id the dialect lacks."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from gcs_formation.mavlink import codec as codec_mod
from gcs_formation.mavlink.batch import PositionTable
from gcs_formation.mavlink.codec import PeerCodec, mav

pytestmark = pytest.mark.skipif(codec_mod._fastwalk is None,
                                reason="the C walk is not built (no C compiler at install)")

OWN = (255, 190)


def _frame(tx, msg) -> bytes:
    b = bytes(msg.pack(tx))
    tx.seq = (tx.seq + 1) % 256
    return b


def _tagged(tx, msg) -> tuple[int, bytes]:
    return id(tx), _frame(tx, msg)


def _merge(frames: list[tuple[int, bytes]], rng: random.Random) -> list[bytes]:
    """The frames mixed between senders, each sender's own order kept (as on a router)."""
    queues: dict[int, list[bytes]] = {}
    for key, f in frames:
        queues.setdefault(key, []).append(f)
    out = []
    while queues:
        key = rng.choice(list(queues))   # first-seen order: the same every run
        out.append(queues[key].pop(0))
        if not queues[key]:
            del queues[key]
    return out


def _datagrams(seed: int) -> list[bytes]:
    rng = random.Random(seed)
    txs = {s: mav.MAVLink(None, s, 1) for s in (3, 4, 5)}
    twin = mav.MAVLink(None, 4, 1)          # a second sender with sysid 4: interleaved
    twin.seq = 128
    own = mav.MAVLink(None, *OWN)
    out = []
    for k in range(120):
        frames = []
        for tx in txs.values():
            pos = (rng.uniform(-50, 50), rng.uniform(-50, 50), -rng.uniform(0, 20))
            vel = (rng.uniform(-3, 3), 0.0 if k % 3 == 0 else rng.uniform(-3, 3), 0.0)
            frames.append(_tagged(tx, tx.local_position_ned_encode(1000 + k, *pos, *vel)))
            if k % 5 == 0:
                frames.append(_tagged(tx, tx.heartbeat_encode(2, 12, 157, 6 << 16, 4)))
            if k % 7 == 0:
                frames.append(_tagged(tx, tx.attitude_encode(k, math.nan if k % 14 == 0 else 0.1,
                                                            0.0, 0.0, 0.0, 0.0, 0.0)))
            if k % 11 == 0:
                frames.append(_tagged(tx, tx.home_position_encode(
                    473977420, 85455940, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)))
            if k % 2 == 0:   # a second sample of this vehicle in the same datagram
                frames.append(_tagged(tx, tx.local_position_ned_encode(
                    2000 + k, *pos, 0.0, 0.0, 0.0)))
            if k % 13 == 0:
                frames.append(_tagged(tx, tx.local_position_ned_encode(
                    k, math.inf, 0.0, 0.0, 0.0, 0.0, 0.0)))
            if rng.random() < 0.1:
                tx.seq = (tx.seq + rng.randint(1, 5)) % 256     # frames lost on the way
        if 40 <= k < 110:
            frames.append(_tagged(twin, twin.local_position_ned_encode(k, 9, 9, 9, 0, 0, 0)))
        if k % 9 == 0:
            frames.append(_tagged(own, own.heartbeat_encode(6, 8, 0, 0, 0)))
        data = b"".join(_merge(frames, rng))
        if k % 17 == 5:    # damage in the middle: the rest is pymavlink's
            bad = bytearray(data)
            bad[len(data) // 2] ^= 0x5A
            data = bytes(bad)
        if k % 23 == 7:    # a message id the dialect lacks, then more frames
            tx = txs[3]
            unknown = bytearray(_frame(tx, tx.heartbeat_encode(2, 12, 157, 0, 4)))
            unknown[7:10] = (0xEE, 0xEE, 0x00)
            data += bytes(unknown) + _frame(tx, tx.local_position_ned_encode(
                5, 1, 2, 3, 0, 0, 0))
        out.append(data)
    return out


def _content(m) -> tuple:
    return _content_of(_describe(m))


def _content_of(described: tuple) -> tuple:
    """Type, sender and payload: what a repeated frame shares with the one it repeats."""
    kind, sysid, compid, _seq, buf = described
    return kind, sysid, compid, buf[10:10 + buf[1]]


def _describe(m) -> tuple:
    return (m.get_type(), m.get_srcSystem(), m.get_srcComponent(), m.get_seq(),
            bytes(m.get_msgbuf()))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_c_walk_matches_the_python_walk(seed: int) -> None:
    py = _compare(_datagrams(seed))
    assert py.interleaved == {(4, 1)}
    assert py.stats.packets_lost > 0 and py.stats.invalid_frames > 0
    assert py.stats.corrupt_frames > 0 and py.stats.unknown_frames > 0


def test_c_walk_matches_the_python_walk_on_mangled_datagrams() -> None:
    """Random bytes flipped, cut, doubled and inserted: the C walk never reads past a
    datagram, and where the two walks stop and what they keep stay the same."""
    rng = random.Random(7)
    mangled = []
    for data in _datagrams(4) * 3:
        b = bytearray(data)
        for _ in range(rng.randint(1, 4)):
            what = rng.random()
            at = rng.randrange(len(b))
            if what < 0.4:
                b[at] = rng.randrange(256)
            elif what < 0.6:
                del b[at:]
            elif what < 0.8:
                b[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 40)))
            else:
                b += b[at:at + rng.randint(1, 60)]
            if not b:
                b = bytearray(b"\xfd")
        mangled.append(bytes(b))
    py = _compare(mangled)
    assert py.stats.corrupt_frames > 50


def _compare(datagrams: list[bytes]) -> PeerCodec:
    """Both walks over ``datagrams``; asserts they agree; returns the Python one's codec."""
    py, c = PeerCodec(*OWN), PeerCodec(*OWN)
    sunk = {3: 0, 4: 1}   # sysid -> row; sysid 5 has no sink: its positions come back
    rows = np.full(256, -1, dtype="<i4")
    compids = np.zeros(256, dtype=np.uint8)
    for s, r in sunk.items():
        rows[s], compids[s] = r, 1
    table = PositionTable(2)
    n_same = 0
    seen_payloads: set[tuple] = set()
    want_rows = np.full((2, 8), np.nan)
    want_counts = np.zeros(2, dtype=np.int64)
    for k, data in enumerate(datagrams):
        now = 100.0 + k
        want = py.decode_datagram(data)
        got = c.walk_into(data, rows.tobytes(), compids.tobytes(), table.data, table.count,
                          OWN[0] << 8 | OWN[1], now)
        if want is None:
            # A partial frame left in the parser (a datagram cut short): both hand the
            # next datagram to decode(), as the link does, and count what it gives.
            assert got is None
            a, b = py.decode(data, datagram=True), c.decode(data, datagram=True)
            for codec, msgs in ((py, a), (c, b)):
                for m in msgs:
                    codec.account(m)
            assert [_describe(m) for m in a] == [_describe(m) for m in b], k
            continue
        assert got is not None
        others, same, written, repeats = got
        n_same += len(same)
        expect_others, expect_written, expect_repeats = [], [], []
        for f in want:
            if type(f) is tuple:
                if (f[0], f[1]) == OWN:
                    continue
                if f[0] in sunk and f[1] == 1:
                    r = sunk[f[0]]
                    (expect_repeats if f[0] in expect_written else expect_written).append(f[0])
                    want_rows[r] = (*f[6:12], f[5], now)
                    continue
                expect_others.append(_describe(codec_mod.position_frame(data, f)))
            elif (f.get_srcSystem(), f.get_srcComponent()) != OWN:
                expect_others.append(_describe(f))
        for s in set(expect_written):
            want_counts[sunk[s]] += 1
        # Each expected frame is the next of ``others`` or, a HEARTBEAT or
        # EXTENDED_SYS_STATE equal to an earlier one of its sender, the next of ``same``
        # (which is the message decoded then: same content, that frame's bytes).
        got_others = iter([_describe(m) for m in others])
        got_same = iter([_content(m) for m in same])
        nxt = next(got_others, None)
        for e in expect_others:
            if e == nxt:
                nxt = next(got_others, None)
                continue
            assert e[0] in ("HEARTBEAT", "EXTENDED_SYS_STATE"), (k, e[0])
            assert next(got_same) == _content_of(e), k
            assert _content_of(e) in seen_payloads, k
        assert nxt is None and next(got_same, None) is None, k
        for e in expect_others:
            seen_payloads.add(_content_of(e))
        assert written == expect_written and repeats == expect_repeats, k
        for f in others:
            if f.get_type() == "LOCAL_POSITION_NED":   # its fields are its bytes
                buf = bytes(f.get_msgbuf())
                assert (f.x, f.y, f.z, f.vx, f.vy, f.vz) == pytest.approx(
                    codec_mod._LPN_STRUCT.unpack((buf[10:10 + buf[1]] + bytes(28))[:28])[1:])
    np.testing.assert_array_equal(table.data, want_rows)
    np.testing.assert_array_equal(table.count, want_counts)
    assert c.stats == py.stats
    assert c._senders == py._senders
    assert c.interleaved == py.interleaved
    assert n_same > 0
    return py


def test_c_walk_refuses_tables_of_the_wrong_shape() -> None:
    c = PeerCodec(*OWN)
    rows = np.full(256, -1, dtype="<i4").tobytes()
    with pytest.raises(ValueError, match="wrong size"):
        c.walk_into(b"", rows[:-4], bytes(256), np.zeros((2, 8)), np.zeros(2, np.int64), 0, 0.0)
    with pytest.raises(ValueError, match="wrong size"):
        c.walk_into(b"", rows, bytes(256), np.zeros((2, 8)), np.zeros(3, np.int64), 0, 0.0)
    tx = mav.MAVLink(None, 3, 1)
    far = np.full(256, -1, dtype="<i4")
    far[3] = 5                                   # a row past the table
    data = _frame(tx, tx.local_position_ned_encode(1, 1, 2, 3, 0, 0, 0))
    comp = np.zeros(256, np.uint8)
    comp[3] = 1
    with pytest.raises(IndexError, match="past the table"):
        c.walk_into(data, far.tobytes(), comp.tobytes(), np.zeros((2, 8)),
                    np.zeros(2, np.int64), 0, 0.0)

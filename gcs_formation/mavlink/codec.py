"""pymavlink as a pure codec: bytes in, messages out; messages in, bytes out.

pymavlink has no asyncio, so we use only its generated ``MAVLink`` class, one per peer (its parser
keeps partial frames between calls and numbers outgoing packets). The dialect (and the
``MAVLINK20`` switch that must come before pymavlink's first import) is
:mod:`gcs_formation.mavlink.dialect`; the fast path's message objects are
:mod:`gcs_formation.mavlink.fastframes` (both re-exported here, where they were first).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from gcs_formation.mavlink.dialect import (
    _CRC_EXTRA,
    _MSG_CLASSES,
    command_name,
    enum_name,
    mav,
    mavlink,
    result_name,
)
from gcs_formation.mavlink.fastframes import (
    _LPN,
    _LPN_STRUCT,
    FIELD_IDS,
    FINITE_FIELDS,
    POSITION_PAYLOAD,
    RAW_IDS,
    REPEATABLE_IDS,
    FieldFrame,
    LocalPositionFrame,
    PositionSample,
    RawFrame,
    RefusedFrame,
    _position_payload,
    position_frame,
)

# What other modules take from here (some defined in dialect.py and fastframes.py).
__all__ = [
    "FIELD_IDS", "FINITE_FIELDS", "POSITION_PAYLOAD", "RAW_IDS", "REPEATABLE_IDS",
    "_CRC_EXTRA", "_LPN", "_LPN_STRUCT", "_MSG_CLASSES", "CodecStats", "FieldFrame",
    "LocalPositionFrame", "PeerCodec", "PositionSample", "RawFrame", "RefusedFrame",
    "_position_payload", "c_walk_built", "command_name", "enum_name", "mav", "mavlink",
    "position_frame", "result_name", "stamp_crcs",
]

#: Seconds between the Unix epoch and MAVLink's signing epoch (2015-01-01T00:00:00Z).
_SIGNING_EPOCH_S = 1420070400

# -- the fast path ---------------------------------------------------------------------------
# A many-vehicle station receives ~100 frames per vehicle per second, half of them
# LOCAL_POSITION_NED; pymavlink's byte-by-byte parser costs ~10 us a frame. Senders put whole
# frames in a datagram, so a datagram is split by its headers here, each frame's CRC checked
# (fastcrc, pymavlink's own dependency), the position decoded with one struct call and the
# frames the station never reads kept raw (the .tlog still gets their bytes). Anything else —
# or any datagram that does not split cleanly — goes through pymavlink as before.

try:  # pymavlink depends on fastcrc; its absence only makes the fast path slower
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover
    def _mcrf4xx(data: bytes, initial: int | None = None) -> int:
        c = mavlink.x25crc()
        if initial is not None:
            c.crc = initial
        c.accumulate(bytes(data))
        return c.crc


try:  # the C walk (setup.py builds it where a compiler is found); the Python one is the same
    from gcs_formation.mavlink import _fastwalk
except ImportError:  # pragma: no cover - exercised by machines without a compiler
    _fastwalk = None


def c_walk_built() -> bool:
    """Whether the C walk (``PeerCodec.walk_into``) is there (setup.py builds it)."""
    return _fastwalk is not None


def stamp_crcs(frames: np.ndarray, size: int, extra: int) -> None:
    """Write the CRC of every frame of ``frames`` (whole unsigned MAVLink 2 frames of
    ``size`` bytes, back to back, one message id whose CRC extra is ``extra``) in place, in
    its last two bytes: in C where built, else with fastcrc frame by frame."""
    if _fastwalk is not None:
        _fastwalk.stamp_crcs(frames, size, extra)
        return
    raw = frames.view(np.uint8).reshape(-1, size)
    buf = raw.tobytes()
    ex = bytes((extra,))
    crcs = np.array([_mcrf4xx(ex, _mcrf4xx(buf[o + 1:o + size - 2]))
                     for o in range(0, len(buf), size)], dtype="<u2")
    raw[:, size - 2:] = crcs.view(np.uint8).reshape(-1, 2)


#: The C walk's CRC-extra table: CRC extra + 1 per message id below 65536 (0: unknown).
_EXTRA_TABLE = np.zeros(65536, dtype="<u2")
for _i, _c in _MSG_CLASSES.items():
    if _i < 65536:
        _EXTRA_TABLE[_i] = _c.crc_extra + 1
_EXTRA_BYTES = _EXTRA_TABLE.tobytes()
del _i, _c
#: REPEATABLE_IDS as the C walk reads them: one byte per message id below 256.
_REPEATABLE = bytes(1 if i in REPEATABLE_IDS else 0 for i in range(256))


@dataclass
class CodecStats:
    """Counters of one peer's codec (mutable, owned by the link)."""

    packets_received: int = 0
    bytes_received: int = 0
    corrupt_frames: int = 0
    invalid_frames: int = 0
    unknown_frames: int = 0
    packets_sent: int = 0
    bytes_sent: int = 0
    packets_lost: int = 0


class PeerCodec:
    """Encoder + decoder for one peer.

    Two pymavlink objects: the decoder never has a signing key (pymavlink's check records a
    stream's timestamp before verifying the HMAC, so a forged packet could block a stream; the
    link checks signatures itself, ``gcs_formation.mavlink.signing``); the encoder signs
    outgoing packets when a key is given (per call: one peer may carry vehicles with different
    keys). Corrupt frames become ``MAVLink_bad_data`` (robust parsing) and are counted, never
    raised.
    """

    def __init__(self, src_system: int, src_component: int, signing_key: bytes | None = None,
                 link_id: int = 0):
        self._rx = mavlink.MAVLink(None, src_system, src_component)
        self._rx.robust_parsing = True
        self._tx = mavlink.MAVLink(None, src_system, src_component)
        self._tx.signing.link_id = link_id & 0xFF
        self._tx.signing.timestamp = int((time.time() - _SIGNING_EPOCH_S) * 100_000)
        self.signing_key = signing_key
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError("a MAVLink 2 signing key is 32 bytes")
        self.stats = CodecStats()
        self._senders: dict[int, list[int]] = {}  # sysid << 8 | compid -> see _account
        #: (sysid, compid) whose packets look like two interleaved senders (see decode).
        self.interleaved: set[tuple[int, int]] = set()
        # The C walk's last payload and the message decoded from it, per sender and
        # REPEATABLE_IDS message (sysid << 16 | compid << 8 | msgid).
        self._last_payloads: dict[int, bytes] = {}
        self._last_frames: dict[int, Any] = {}

    @property
    def encoder(self) -> Any:
        """The pymavlink object whose ``*_encode`` methods build messages for this peer."""
        return self._tx

    def _reset_parser(self) -> None:
        self._rx.buf = bytearray()
        self._rx.buf_index = 0
        self._rx.expected_length = mavlink.HEADER_LEN_V1 + 2

    def _parse(self, data: bytes) -> list[Any]:
        try:
            return self._rx.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed headers even when robust
            self.stats.corrupt_frames += 1
            self._reset_parser()
            return []

    def decode(self, data: bytes, *, datagram: bool = False, refused: bool = False
               ) -> list[Any]:
        """Feed received bytes; return the complete, valid messages they finish (maybe none).

        ``datagram``: ``data`` is one whole UDP datagram. Senders put whole frames in a
        datagram (PX4, ArduPilot, MAVSDK); a partial frame left over from the previous one is
        either the head of a frame split by some bridge, or junk (a corrupt length byte) that
        would swallow this datagram's real frames. So when the left-over head does not make
        a valid frame with this datagram, it is dropped and the datagram parsed alone (a
        frame split over three or more datagrams is lost).

        ``refused``: each whole frame dropped for its content is in the list too, in its
        place, as a :class:`RefusedFrame` (the caller decides whether its sequence counts:
        :meth:`follow`).
        """
        self.stats.bytes_received += len(data)
        rx = self._rx
        if datagram and len(rx.buf) == rx.buf_index:
            # The fast path (see ``RAW_IDS``), as message objects: not counted here (the
            # link counts what it keeps, after the signature check).
            return [position_frame(data, m) if type(m) is tuple else m
                    for m in self._walk(data, count=False, mark=refused)]
        return self._decode_slow(data, datagram, mark=refused)

    def _decode_slow(self, data: bytes, datagram: bool, count: bool = False,
                     mark: bool = False) -> list[Any]:
        """pymavlink's parse of ``data``, the damaged, unknown and non-finite frames dropped
        and counted. ``count``: each kept message is also counted (:meth:`account`) and each
        whole frame dropped for its content (an id this dialect lacks, a NaN) still moves its
        sender's sequence on, in order, so that it is not reported as lost; ``mark``: those
        are returned in their place as :class:`RefusedFrame` instead."""
        rx = self._rx
        if datagram and len(rx.buf) - rx.buf_index > 0:
            head = bytes(rx.buf[rx.buf_index:])
            self._reset_parser()
            msgs = self._parse(head + data)
            # pymavlink returns an unknown message id unchecked (no CRC extra to check it
            # with): no evidence that the head was real either.
            if not msgs or isinstance(msgs[0], mavlink.MAVLink_bad_data | mavlink.MAVLink_unknown):
                self.stats.corrupt_frames += 1
                self._reset_parser()
                msgs = self._parse(data)
        else:
            msgs = self._parse(data)
        good = []
        for m in msgs:
            if isinstance(m, mavlink.MAVLink_bad_data):
                self.stats.corrupt_frames += 1
                continue
            if isinstance(m, mavlink.MAVLink_unknown):
                # A message id this dialect lacks: its CRC cannot be checked, so its content
                # cannot be trusted (and a garbled frame looks just like it). It did arrive:
                # when it is the next of a known sender's sequence, the sequence moves on to
                # it (PX4 streams several such ids; ``follow``).
                self.stats.unknown_frames += 1
                head = m.get_msgbuf()
                if len(head) >= 7 and head[0] == 0xFD:
                    self._refuse(good, count, mark, head[5], head[6], head[4])
                continue
            names = FINITE_FIELDS.get(m.get_msgId())
            if names is not None and not all(math.isfinite(getattr(m, f)) for f in names):
                self.stats.invalid_frames += 1
                self._refuse(good, count, mark, m.get_srcSystem(), m.get_srcComponent(),
                             m.get_seq())
                continue
            if count:
                self.account(m)
            good.append(m)
        return good

    def _refuse(self, out: list[Any], count: bool, mark: bool, sysid: int, compid: int,
                seq: int) -> None:
        """A whole frame dropped for its content: with ``count`` its sequence is followed
        (:meth:`follow`), with ``mark`` it goes into ``out`` as a :class:`RefusedFrame`."""
        if count:
            self.follow(sysid, compid, seq)
        elif mark:
            out.append(RefusedFrame(sysid, compid, seq))

    def decode_datagram(self, data: bytes) -> list[Any] | None:
        """:meth:`decode` + :meth:`account` of one whole UDP datagram, for a link that checks
        no signatures: its frames in order, each counted; a LOCAL_POSITION_NED as a
        :data:`PositionSample` tuple (no object), every other frame as :meth:`decode` gives
        it. None when the parser holds a partial frame from an earlier datagram: then call
        :meth:`decode` (and :meth:`account` what it returns)."""
        rx = self._rx
        if len(rx.buf) != rx.buf_index:
            return None
        self.stats.bytes_received += len(data)
        return self._walk(data, count=True)

    def _walk(self, data: bytes, *, count: bool, mark: bool = False) -> list[Any]:
        """The datagram's frames, split by their MAVLink 2 headers and CRC-checked, in order
        (``count``: each kept frame counted as it is met). From the first byte that does not
        start a whole, good frame on, the rest of the datagram goes to pymavlink's parser,
        which resynchronises and counts the damage (what it would have done with the whole
        datagram: the frames before are the same)."""
        out: list[Any] = []
        n = len(data)
        o = 0
        crc_extra = _CRC_EXTRA
        crc16 = _mcrf4xx
        unpack = _LPN_STRUCT.unpack
        account = self._account if count else None
        invalid = 0
        while o < n:
            if n - o < 12 or data[o] != 0xFD or data[o + 2] & 0xFE:
                break
            plen = data[o + 1]
            end = o + 12 + plen + (13 if data[o + 2] & 1 else 0)
            msgid = data[o + 7] | data[o + 8] << 8 | data[o + 9] << 16
            extra = crc_extra.get(msgid)
            crc_at = o + 10 + plen
            if end > n or extra is None or (crc16(extra, crc16(data[o + 1:crc_at]))
                                            != data[crc_at] | data[crc_at + 1] << 8):
                break
            if msgid == _LPN:
                payload = _position_payload(data, o, plen)
                t, x, y, z, vx, vy, vz = unpack(payload)
                f = x + y + z + vx + vy + vz
                if f - f != 0.0:        # a NaN or an infinity among them
                    invalid += 1
                    self._refuse(out, count, mark, data[o + 5], data[o + 6], data[o + 4])
                else:
                    if account is not None:
                        account(data[o + 5], data[o + 6], data[o + 4])
                    out.append((data[o + 5], data[o + 6], o, end, payload,
                                t, x, y, z, vx, vy, vz))
            else:
                m = self._frame(data, o, end)
                if type(m) is bytes:
                    out.extend(self._decode_slow(m, False, count, mark))
                elif m is not None:
                    if account is not None:
                        account(data[o + 5], data[o + 6], data[o + 4])
                    out.append(m)
                else:   # a NaN where the station reads numbers
                    self._refuse(out, count, mark, data[o + 5], data[o + 6], data[o + 4])
            o = end
        self.stats.invalid_frames += invalid
        if o < n:
            out.extend(self._decode_slow(data[o:] if o else data, True, count, mark))
        return out

    def walk_into(self, data: bytes, rows: bytes, compids: bytes, table: Any, counts: Any,
                  own: int, now: float, kept: list[Any] | None = None
                  ) -> tuple[list[Any], list[Any], list[int], list[int]] | None:
        """:meth:`decode_datagram` with the positions of some systems written straight into
        a ``batch.PositionTable`` (``table``: its ``data``, ``counts``: its ``count``), by the
        C walk: ``rows`` (256 int32) gives each sysid's row (−1: none), ``compids`` (256
        bytes) the component it must come from; ``own`` (sysid << 8 | compid) is the
        station's, whose echoes are counted and dropped. Returns the other frames as
        :meth:`decode` gives them (in order, counted), the frames of :data:`REPEATABLE_IDS`
        equal to their sender's last (the message decoded then; counted), the sysids whose
        rows were written and those whose earlier sample of this datagram a later one
        replaced; None when the C walk is not built or the parser holds a partial frame (then
        use :meth:`decode_datagram`). ``kept``: every accepted frame not the station's own is
        appended to it in order, as its (start, end) in ``data`` or (past damage) its bytes:
        what a flight log records."""
        rx = self._rx
        if _fastwalk is None or len(rx.buf) != rx.buf_index:
            return None
        stats = self.stats
        stats.bytes_received += len(data)
        stop, spans, written, repeats, same, received, lost, invalid = _fastwalk.walk(
            data, _EXTRA_BYTES, self._senders, self.interleaved, rows, compids, table, counts,
            own, now, _REPEATABLE, self._last_payloads, kept)
        stats.packets_received += received
        stats.packets_lost += lost
        stats.invalid_frames += invalid
        out: list[Any] = []
        for o, end in spans:
            if data[o + 7] == _LPN and not data[o + 8] and not data[o + 9]:
                payload = _position_payload(data, o, data[o + 1])
                out.append(position_frame(data, (data[o + 5], data[o + 6], o, end, payload,
                                                 *_LPN_STRUCT.unpack(payload))))
                continue
            m = self._frame(data, o, end)   # the C walk checked ATTITUDE's numbers already
            if type(m) is bytes:
                out.extend(self._decode_slow(m, False))
            elif m is not None:
                out.append(m)
                if m._msgid in REPEATABLE_IDS:
                    self._last_frames[m._sysid << 16 | m._compid << 8 | m._msgid] = m
        if stop < len(data):
            for msg in self._decode_slow(data[stop:] if stop else data, True, True):
                if msg.get_srcSystem() << 8 | msg.get_srcComponent() != own:
                    out.append(msg)
                    if kept is not None:
                        kept.append(msg.get_msgbuf())
        last = self._last_frames
        return out, [last[k] for k in same if k in last], written, repeats

    def _frame(self, data: bytes, o: int, end: int) -> Any:
        """One checked frame of a datagram, not a position, as the fast path's object
        (``bytes`` for pymavlink to decode; None: a NaN/inf where the station reads numbers,
        counted)."""
        msgid = data[o + 7] | data[o + 8] << 8 | data[o + 9] << 16
        plen = data[o + 1]
        frame = data[o:end] if (o or end != len(data)) else data
        if msgid in RAW_IDS:
            return RawFrame(frame, msgid)
        if msgid in FIELD_IDS:
            m = FieldFrame(frame, msgid, frame[10:10 + plen])
            names = FINITE_FIELDS.get(msgid)
            if names is not None and not all(math.isfinite(getattr(m, k)) for k in names):
                self.stats.invalid_frames += 1
                return None
            return m
        return frame   # pymavlink's, once the whole datagram is known to be sound

    def account(self, m: Any) -> None:
        """Count one accepted message and follow its sender's sequence (loss, interleaving).

        Separate from :meth:`decode` because the link calls it only for what it keeps: a
        replayed or forged frame dropped by the signing check must not look like a second
        sender's sequence, nor hide a loss.
        """
        self._account(m.get_srcSystem(), m.get_srcComponent(), m.get_seq())

    def _account(self, sysid: int, compid: int, seq: int) -> None:
        self.stats.packets_received += 1
        key = sysid << 8 | compid
        # Per sender: [last sequence, packets in the window, backward jumps in the window].
        st = self._senders.get(key)
        if st is None:
            self._senders[key] = [seq, 1, 0]
            return
        gap = (seq - st[0] - 1) & 0xFF
        if gap < 128:  # a larger "gap" is a reordering or a restart, not loss
            self.stats.packets_lost += gap
        else:
            st[2] += 1
        st[0] = seq
        st[1] += 1
        if st[1] >= 64:
            # One sender's sequence only goes back on a reboot (and on UDP reordering,
            # rare); two senders with one sysid on one peer (a radio carrying two
            # vehicles) go back on about every other packet.
            if st[2] >= 16:
                self.interleaved.add((sysid, compid))
            st[1] = st[2] = 0

    def follow(self, sysid: int, compid: int, seq: int) -> None:
        """A whole frame refused for its content (not counted as received): when it is the
        next of a known sender's sequence, the sequence moves on to it, so the frame is not
        counted as lost either. Any other sequence number is ignored: such a frame may be
        garbage (an unknown id's CRC cannot be checked), which must neither hide a loss nor
        look like a second sender."""
        st = self._senders.get(sysid << 8 | compid)
        if st is not None and seq == (st[0] + 1) & 0xFF:
            st[0] = seq

    def next_seqs(self, count: int, nbytes_each: int) -> int:
        """The sequence numbers for ``count`` frames built outside pymavlink (``batch``),
        counted as sent like :meth:`encode`'s (one sequence per peer, whoever builds the
        frame): returns the first; the others follow it (mod 256)."""
        tx = self._tx
        seq = tx.seq
        tx.seq = (seq + count) % 256
        self.stats.packets_sent += count
        self.stats.bytes_sent += count * nbytes_each
        return seq

    def encode(self, msg: Any, key: bytes | bool | None = True) -> bytes:
        """Serialise one message built with :attr:`encoder`; advances the sequence number.

        ``key``: the 32-byte signing key for this packet, ``None`` for unsigned, ``True``
        (default) for the codec's own ``signing_key``.
        """
        tx = self._tx
        if key is True:
            key = self.signing_key
        if key is None or key is False:
            tx.signing.sign_outgoing = False
        else:
            tx.signing.secret_key = key
            tx.signing.sign_outgoing = True
            # Never behind the wall clock (pymavlink only adds 1 per packet): a station that
            # restarts must not reuse the timestamps of its previous run.
            now = int((time.time() - _SIGNING_EPOCH_S) * 100_000)
            if tx.signing.timestamp < now:
                tx.signing.timestamp = now
        buf = msg.pack(tx)
        tx.seq = (tx.seq + 1) % 256
        self.stats.packets_sent += 1
        self.stats.bytes_sent += len(buf)
        return bytes(buf)

"""Incoming setpoint streams without pymavlink's byte-by-byte parser.

A station flying hundreds of vehicles sends each one SET_POSITION_TARGET_LOCAL_NED at 50 Hz;
pymavlink's parser walks every byte through a Python state machine (~20 µs a frame here). A
datagram made only of whole, unsigned MAVLink 2 frames of the messages in :data:`FAST_IDS`
with good CRCs is split by its headers and each frame decoded with one ``struct`` call into
the same pymavlink message object (fields, header, ``get_msgbuf``, CRC) pymavlink's parser
builds (tests/test_emulator_telemetry.py compares them). Anything else in the datagram
(another message, a signed frame, a bad CRC, garbage, a frame cut short) sends the whole
datagram through the parser as before, so every odd case keeps its one implementation.
"""

from __future__ import annotations

import struct
from typing import Any

from sim_bridge.codec import _crc16, mavlink

_SPT = mavlink.MAVLink_set_position_target_local_ned_message
FAST_IDS = {_SPT.id: _SPT}
_CRC_EXTRA = {k: bytes((c.crc_extra,)) for k, c in FAST_IDS.items()}
_ORDER = {k: c.orders for k, c in FAST_IDS.items()}
_HEADER = mavlink.MAVLink_header
_u16 = struct.Struct("<H").unpack_from


def split(data: bytes) -> list[Any] | None:
    """The messages of ``data`` if it is made only of fast frames (see the module docstring),
    else None (the caller hands the datagram to the parser)."""
    out = []
    i, n = 0, len(data)
    while i < n:
        if n - i < 12 or data[i] != 0xFD or data[i + 2] != 0:
            return None   # not MAVLink 2, or signed / unknown incompat flags
        mlen = data[i + 1]
        msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
        cls = FAST_IDS.get(msgid)
        end = i + 12 + mlen
        if cls is None or end > n:
            return None
        frame = data[i:end]
        crc = _u16(frame, 10 + mlen)[0]
        if crc != _crc16(frame[1:10 + mlen] + _CRC_EXTRA[msgid]):
            return None
        size = cls.unpacker.size
        payload = frame[10:10 + mlen]
        if mlen > size:
            return None   # longer than the message: the parser decides what it is
        t = cls.unpacker.unpack(payload + bytes(size - mlen) if mlen < size else payload)
        m = cls(*[t[j] for j in _ORDER[msgid]])
        m._msgbuf = bytearray(frame)
        m._payload = bytearray(frame[6:10 + mlen])   # pymavlink's slice, header tail included
        m._crc = crc
        m._header = _HEADER(msgid, 0, data[i + 3], mlen, data[i + 4], data[i + 5], data[i + 6])
        out.append(m)
        i = end
    return out

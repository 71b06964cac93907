"""The MAVLink 2 codec: pymavlink's generated ``MAVLink`` class, one instance per peer.

Dialect: ardupilotmega (a superset of common).

``MAVLINK20=1`` must be set before pymavlink is imported, or the dialect is MAVLink 1 (no
signing, no extensions); this module is the one place that imports pymavlink's dialect.
"""

from __future__ import annotations

import functools
import hashlib
import os
import struct

os.environ["MAVLINK20"] = "1"

# ardupilotmega includes common; ArduPilot clients (MAVSDK, MAVProxy) also ask for its messages
# (EKF_STATUS_REPORT), and PX4 clients never mind the extra definitions.
from pymavlink.dialects.v20 import ardupilotmega as mavlink

MAVLink = mavlink.MAVLink
MAVError = mavlink.MAVError
BadData = mavlink.MAVLink_bad_data
Unknown = mavlink.MAVLink_unknown


def make_parser() -> mavlink.MAVLink:
    """A codec used only to parse one peer's byte stream (keeps partial frames between calls).

    robust_parsing turns bad prefixes, CRC errors and malformed frames into MAVLink_bad_data
    messages (counted) instead of exceptions. No signing key: signatures are checked by
    sim_bridge.signing on the raw frame, HMAC first.
    """
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    return mav


def make_sender(sysid: int, compid: int = 1) -> mavlink.MAVLink:
    """A codec that encodes this vehicle's outgoing messages (its own sequence numbers)."""
    return mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)


_HEADER_V2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_SIGN_TAIL = struct.Struct("<BQ")
_mcrf4xx = getattr(mavlink, "mcrf4xx", None)


def _crc16(data: bytes) -> int:
    if _mcrf4xx is not None:
        return _mcrf4xx(data, 0xFFFF)
    return mavlink.x25crc(data).crc


def pack_frame(mav: mavlink.MAVLink, msgid: int, crc_extra: int, payload: bytes) -> bytes:
    """MAVLink 2 frame of ``payload`` (the message's wire-order struct) with ``mav``'s ids,
    current sequence number and, if signing is on, signature: byte-identical to pymavlink's
    ``MAVLink_message._pack``. Does not advance ``mav.seq`` (see :func:`encode_payload`)."""
    body = payload.rstrip(b"\x00") or payload[:1]
    signed = bool(mav.signing.sign_outgoing)
    frame = _HEADER_V2.pack(253, len(body), 1 if signed else 0, 0, mav.seq, mav.srcSystem,
                            mav.srcComponent, msgid & 0xFFFF, msgid >> 16) + body
    frame += _CRC.pack(_crc16(frame[1:] + bytes((crc_extra,))))
    if signed:
        sg = mav.signing
        frame += _SIGN_TAIL.pack(sg.link_id, sg.timestamp)[:7]
        frame += hashlib.sha256(sg.secret_key + frame).digest()[:6]
        sg.timestamp += 1
    return frame


def encode_payload(mav: mavlink.MAVLink, msgid: int, crc_extra: int, payload: bytes) -> bytes:
    """:func:`encode` without a pymavlink message object: the frame of a payload packed by the
    caller (``sim_bridge.telemetry``), then the sequence number advanced."""
    buf = pack_frame(mav, msgid, crc_extra, payload)
    mav.seq = (mav.seq + 1) % 256
    return buf


def _fast_pack(msg: mavlink.MAVLink_message, mav: mavlink.MAVLink, crc_extra: int,
               payload: bytes, force_mavlink1: bool = False) -> bytes:
    """pymavlink's ``_pack`` replaced by :func:`pack_frame`, byte-identical.

    pymavlink's version strips trailing zeros in a Python loop and rebuilds a header object per
    message; at PX4's stream rates this was the emulator's biggest cost.
    """
    return pack_frame(mav, msg._header.msgId, crc_extra, payload)


def encode(mav: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> bytes:
    """Pack ``msg`` with ``mav``'s ids, sequence and (if enabled) signature (MAVLink 2)."""
    msg._pack = functools.partial(_fast_pack, msg)  # instance attribute: only this message
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return buf


def reject_reason(msg: mavlink.MAVLink_message) -> str | None:
    """Why a parsed item is not a usable message, or None when it is."""
    if isinstance(msg, BadData):
        reason = str(getattr(msg, "reason", ""))
        if "prefix" in reason:
            return "garbage"
        if "CRC" in reason:
            return "bad_crc"
        return "malformed"
    if isinstance(msg, Unknown):
        return "unknown_msg"
    return None

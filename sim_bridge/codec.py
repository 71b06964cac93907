"""The MAVLink 2 codec: pymavlink's generated ``MAVLink`` class, one instance per peer.

``MAVLINK20=1`` must be set before pymavlink is imported, or the dialect is MAVLink 1 (no
signing, no extensions); this module is the one place that imports pymavlink's dialect.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import common as mavlink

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


def encode(mav: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> bytes:
    """Pack ``msg`` with ``mav``'s ids, sequence and (if enabled) signature."""
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return bytes(buf)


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

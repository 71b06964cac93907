"""MAVLink 2 message signing, checked here rather than by pymavlink.

pymavlink's ``check_signature`` records the stream timestamp before it verifies the HMAC, so a
forged packet with a far-future timestamp blocks the real stream. Here the HMAC is verified
first, and only an authentic packet advances the stream timestamp.

Timestamps are in units of 10 µs since 2015-01-01 00:00 UTC (MAVLink signing spec).
"""

from __future__ import annotations

import hashlib
import struct
import time

from sim_bridge.errors import FleetError

EPOCH_2015_S = 1420070400
SIGNED_FLAG = 0x01
# A new stream is accepted if its timestamp is at most one minute behind ours (spec).
NEW_STREAM_WINDOW = 60 * 100_000


def parse_key(text: str) -> bytes:
    """A 32-byte key from 64 hex digits (``--signing-key``)."""
    try:
        key = bytes.fromhex(text.strip())
    except ValueError:
        raise FleetError(f"signing key must be 64 hex digits (got {len(text)} characters)") \
            from None
    if len(key) != 32:
        raise FleetError(f"signing key must be 32 bytes = 64 hex digits (got {len(key)} bytes)")
    return key


def now_timestamp() -> int:
    """The current signing timestamp (10 µs units since 2015)."""
    return int((time.time() - EPOCH_2015_S) * 100_000)


class Verifier:
    """Incoming signature check for one vehicle: HMAC first, then the per-stream timestamp."""

    def __init__(self, key: bytes) -> None:
        self.key = key
        self.timestamp = now_timestamp()
        self._streams: dict[tuple[int, int, int], int] = {}

    def check(self, frame: bytes | bytearray) -> str | None:
        """None if ``frame`` (a whole MAVLink frame) is authentic and fresh, else the reason."""
        if len(frame) < 13 or frame[0] != 0xFD or not (frame[2] & SIGNED_FLAG):
            return "unsigned"
        sig = bytes(frame[-6:])
        digest = hashlib.sha256(self.key + bytes(frame[:-6])).digest()[:6]
        if digest != sig:
            return "bad_signature"
        link_id = frame[-13]
        tlow, thigh = struct.unpack("<IH", bytes(frame[-12:-6]))
        ts = tlow | (thigh << 32)
        stream = (link_id, frame[5], frame[6])
        last = self._streams.get(stream)
        if last is not None:
            if ts <= last:
                return "replay"
        elif ts + NEW_STREAM_WINDOW < self.timestamp:
            return "replay"
        self._streams[stream] = ts
        self.timestamp = max(self.timestamp, ts)
        return None


def enable_outgoing(mav: object, key: bytes, link_id: int = 0) -> None:
    """Make ``mav`` (a pymavlink MAVLink codec) sign everything it packs."""
    signing = mav.signing  # type: ignore[attr-defined]
    signing.secret_key = key
    signing.sign_outgoing = True
    signing.link_id = link_id
    signing.timestamp = now_timestamp()


def refresh_outgoing(mav: object) -> None:
    """Keep the outgoing timestamp at or after the wall clock (it must never go backwards)."""
    signing = mav.signing  # type: ignore[attr-defined]
    if signing.sign_outgoing:
        signing.timestamp = max(signing.timestamp, now_timestamp())

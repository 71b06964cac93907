"""MAVLink 2 signing: key files, and the incoming check the station does itself.

Why not pymavlink's check: it records a stream's timestamp *before* it verifies the HMAC, so one
forged packet with a far-future timestamp would block the real stream for good (DESIGN.md).
Here the HMAC is verified first and only an authentic packet advances its stream.

The rules are the MAVLink 2 signing spec's: the signature is the first 6 bytes of
SHA-256(key + frame without its signature); a *stream* is (link id, sysid, compid) and its
timestamps (10 µs units since 2015-01-01) must strictly increase; a new stream is accepted
only if its timestamp is at most one minute behind the newest timestamp we know.

Keys live in files (64 hex digits, or 32 raw bytes) that only their owner may read. A key is
never logged: :class:`SigningKey` hides its bytes from ``repr``/``str``.
"""

from __future__ import annotations

import hashlib
import os
import stat
import struct
import time
from pathlib import Path

#: Seconds between the Unix epoch and MAVLink's signing epoch (2015-01-01T00:00:00Z).
SIGNING_EPOCH_S = 1420070400
SIGNED_FLAG = 0x01
#: A new stream may start at most one minute behind the newest timestamp known (spec).
NEW_STREAM_WINDOW = 60 * 100_000
#: Why an incoming packet was dropped under ``require``.
REJECT_REASONS = ("unsigned", "bad_signature", "replay")


class KeyFileError(ValueError):
    """A key file cannot be used (missing, unsafe permissions, wrong size); one line."""


class SigningKey:
    """A 32-byte MAVLink 2 signing key that never prints itself."""

    __slots__ = ("_key", "source")

    def __init__(self, key: bytes, source: str = "<key>"):
        if len(key) != 32:
            raise KeyFileError(f"{source}: a MAVLink 2 signing key is 32 bytes (got {len(key)})")
        self._key = bytes(key)
        self.source = source

    @property
    def secret(self) -> bytes:
        return self._key

    def __repr__(self) -> str:
        return f"SigningKey(from {self.source})"

    __str__ = __repr__

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SigningKey) and other._key == self._key

    def __hash__(self) -> int:
        return hash(self._key)


def load_key_file(path: str | Path) -> SigningKey:
    """Read a key file: 64 hex digits (surrounding whitespace ignored) or exactly 32 bytes.

    Refused (``KeyFileError``, one line naming the file): missing or unreadable, not a regular
    file, readable or writable by group or others (a shared key is no key), any other size.
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except OSError as exc:
        raise KeyFileError(f"key file {p}: cannot read it ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"key file {p}: not a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(f"key file {p}: readable or writable by group or others (mode "
                           f"{stat.S_IMODE(st.st_mode):04o}); run chmod 600 {p}")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"key file {p}: cannot read it ({exc.strerror or exc})") from None
    text = data.strip()
    if len(text) == 64:
        try:
            return SigningKey(bytes.fromhex(text.decode("ascii")), str(p))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) == 32:
        return SigningKey(data, str(p))
    raise KeyFileError(f"key file {p}: expected 64 hex digits or 32 raw bytes "
                       f"(got {len(data)} bytes)")


def write_key_file(path: str | Path, key: bytes | None = None) -> SigningKey:
    """Create (or replace) a key file readable by its owner only; a random key by default."""
    key = os.urandom(32) if key is None else key
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, key.hex().encode("ascii") + b"\n")
    finally:
        os.close(fd)
    return SigningKey(key, str(p))


def now_timestamp() -> int:
    """The signing timestamp of the wall clock now (10 µs units since 2015)."""
    return int((time.time() - SIGNING_EPOCH_S) * 100_000)


class Verifier:
    """The incoming check for one key: HMAC first, then the stream's timestamp.

    One per (link, vehicle): streams are told apart by (link id, sysid, compid) as the spec
    says, so a frame replayed from another peer of the same link is still a replay.
    """

    def __init__(self, key: SigningKey):
        self._key = key.secret
        self.newest = now_timestamp()
        self._streams: dict[tuple[int, int, int], int] = {}

    def check(self, frame: bytes | bytearray) -> str | None:
        """None if ``frame`` (one whole MAVLink frame) is authentic and fresh, else a reason
        from :data:`REJECT_REASONS`."""
        if len(frame) < 13 + 12 or frame[0] != 0xFD or not (frame[2] & SIGNED_FLAG):
            return "unsigned"
        body = bytes(frame[:-6])
        if hashlib.sha256(self._key + body).digest()[:6] != bytes(frame[-6:]):
            return "bad_signature"
        tlow, thigh = struct.unpack_from("<IH", frame, len(frame) - 12)
        ts = tlow | (thigh << 32)
        stream = (frame[-13], frame[5], frame[6])
        last = self._streams.get(stream)
        if last is not None:
            if ts <= last:
                return "replay"
        elif ts + NEW_STREAM_WINDOW < max(self.newest, now_timestamp()):
            return "replay"
        self._streams[stream] = ts
        if ts > self.newest:
            self.newest = ts
        return None

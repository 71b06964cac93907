"""The flight log as a standard telemetry log (``.tlog``): every MAVLink frame in and out.

The format is pymavlink's / MAVProxy's / QGC's: each record is an 8-byte big-endian
timestamp (microseconds since the Unix epoch) followed by one raw MAVLink frame, exactly as it
went over the wire (signature included). ``mavlogdump.py``, ``mavutil.mavlink_connection(path)``
and MAVExplorer read it.

The station's own records go into the same file as MAVLink messages from the station's
sysid/compid that are *never sent* (a reader tells them apart by that source):

- events: ``STATUSTEXT`` (severity INFO; a text longer than 50 characters is split into
  chunks with one ``id`` and increasing ``chunk_seq``, the MAVLink 2 way);
- numbers per tick: ``DEBUG_VECT`` (a name of at most 10 characters, ``time_usec`` and x, y, z);
  ``NAMED_VALUE_INT`` for flags;
- a blob (the flight file and the station's settings): ``ENCAPSULATED_DATA`` packets, the
  first starting with ``GCSF`` + the blob's length (uint32 LE), the bytes zlib-compressed.

Crash safety: records are buffered in memory and written with one ``write`` at most every
``flush_s`` (0.5 s) — by a task and on the next record after that time — so a SIGKILL loses at
most the last half second (the kernel keeps what was written; ``fsync`` would only matter for a
power cut, and costs milliseconds).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import struct
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gcs_formation.mavlink.dialect import mav

_TS = struct.Struct(">Q")
BLOB_MAGIC = b"GCSF"
_CHUNK = 253  # ENCAPSULATED_DATA payload
_TEXT = 50    # STATUSTEXT text


class TlogWriter:
    """Appends records to ``path`` (created or truncated). Not thread-safe (asyncio only).

    Use as ``async with TlogWriter(path) as w`` (starts the flush task) or call
    :meth:`flush` / :meth:`close` yourself. ``sysid``/``compid``: the source of the station's
    own records.
    """

    def __init__(self, path: str | Path, *, sysid: int = 255, compid: int = 190,
                 flush_s: float = 0.5):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._buf = bytearray()
        self.flush_s = float(flush_s)
        self._last_flush = time.monotonic()
        self._own = mav.MAVLink(None, sysid, compid)
        self.sysid = sysid
        self.compid = compid
        self.records = 0
        self.bytes_written = 0
        self._text_id = 0
        self._task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> TlogWriter:
        self._task = asyncio.get_running_loop().create_task(self._flush_loop(),
                                                            name=f"tlog flush {self.path}")
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        self.close()

    async def _flush_loop(self) -> None:
        while True:
            await asyncio.sleep(self.flush_s)
            self.flush()

    # -- recording ---------------------------------------------------------------------------

    def record(self, frame: bytes | bytearray, outgoing: bool = False) -> None:
        """One raw frame as it went over the wire (a ``Link`` tap: ``outgoing`` is unused,
        the tlog format does not say)."""
        if self._fd is None:
            return
        self._buf += _TS.pack(int(time.time() * 1e6))
        self._buf += frame
        self.records += 1
        now = time.monotonic()
        if now - self._last_flush >= self.flush_s:
            self.flush(now)

    def _own_msg(self, msg: Any) -> None:
        buf = msg.pack(self._own)
        self._own.seq = (self._own.seq + 1) % 256
        self.record(buf)

    def event(self, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        """A station event as STATUSTEXT (chunked past 50 characters)."""
        data = text.encode("utf-8", "replace")
        if len(data) <= _TEXT:
            self._own_msg(mav.MAVLink_statustext_message(severity, data, 0, 0))
            return
        self._text_id = self._text_id % 65535 + 1
        chunks = [data[i:i + _TEXT] for i in range(0, len(data), _TEXT)][:255]
        for seq, chunk in enumerate(chunks):
            self._own_msg(mav.MAVLink_statustext_message(severity, chunk, self._text_id, seq))
        if len(chunks[-1]) == _TEXT:  # a chunk shorter than 50 ends the text (spec)
            self._own_msg(mav.MAVLink_statustext_message(severity, b"", self._text_id,
                                                         len(chunks)))

    def vector(self, name: str, time_usec: int, x: float, y: float, z: float) -> None:
        """A named 3-vector (DEBUG_VECT); ``name`` at most 10 characters."""
        self._own_msg(mav.MAVLink_debug_vect_message(name.encode()[:10], int(time_usec),
                                                     float(x), float(y), float(z)))

    def named_int(self, name: str, value: int, time_boot_ms: int = 0) -> None:
        """A named integer (NAMED_VALUE_INT); ``name`` at most 10 characters."""
        self._own_msg(mav.MAVLink_named_value_int_message(int(time_boot_ms) & 0xFFFFFFFF,
                                                          name.encode()[:10], int(value)))

    def blob(self, data: bytes) -> None:
        """Embed ``data`` (compressed) as ENCAPSULATED_DATA packets."""
        packed = zlib.compress(data, 9)
        body = BLOB_MAGIC + struct.pack("<I", len(packed)) + packed
        for seq, i in enumerate(range(0, len(body), _CHUNK)):
            chunk = body[i:i + _CHUNK].ljust(_CHUNK, b"\0")
            self._own_msg(mav.MAVLink_encapsulated_data_message(seq & 0xFFFF, list(chunk)))
        self.flush()

    # -- output ------------------------------------------------------------------------------

    def flush(self, now: float | None = None) -> None:
        self._last_flush = time.monotonic() if now is None else now
        if self._fd is None or not self._buf:
            return
        data = bytes(self._buf)
        self._buf.clear()
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self.bytes_written += len(data)

    def close(self) -> None:
        if self._fd is None:
            return
        self.flush()
        os.close(self._fd)
        self._fd = None


# ---------------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class TlogMessage:
    """One record: ``t_s`` (Unix seconds), the source ids, the message type name and the
    decoded fields (plain Python values; the flight log's own records come from the station's
    sysid/compid)."""

    t_s: float
    sysid: int
    compid: int
    type: str
    fields: dict[str, Any]
    signed: bool


@dataclass
class TlogScan:
    """What :func:`read_tlog` found besides the messages."""

    records: int = 0
    truncated_tail: bool = False
    undecodable: int = 0


#: Only these are decoded into fields (a flight has tens of thousands of records).
WANTED = frozenset({
    "HEARTBEAT", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "GPS_GLOBAL_ORIGIN",
    "HOME_POSITION", "SET_POSITION_TARGET_LOCAL_NED", "DEBUG_VECT", "NAMED_VALUE_INT",
    "STATUSTEXT", "ENCAPSULATED_DATA", "EXTENDED_SYS_STATE",
})


def _frame_length(buf: bytes, i: int) -> int | None:
    if i + 3 > len(buf):
        return None
    magic = buf[i]
    if magic == 0xFD:
        return buf[i + 1] + 12 + (13 if buf[i + 2] & 0x01 else 0)
    if magic == 0xFE:
        return buf[i + 1] + 8
    return -1


def read_tlog(path: str | Path, *, wanted: frozenset[str] | None = WANTED,
              scan: TlogScan | None = None) -> Iterator[TlogMessage]:
    """Every record of a tlog in file order (``wanted``: the types to decode; None: all).

    A file cut short by a crash ends with a partial record: it is skipped
    (``scan.truncated_tail``). A record that does not decode is counted and skipped.
    """
    data = Path(path).read_bytes()
    scan = scan if scan is not None else TlogScan()
    codec = mav.MAVLink(None, 0, 0)
    i = 0
    n = len(data)
    while i + 8 < n:
        (t_us,) = _TS.unpack_from(data, i)
        length = _frame_length(data, i + 8)
        if length is None or (length > 0 and i + 8 + length > n):
            scan.truncated_tail = True
            return
        if length < 0:
            scan.undecodable += 1
            # Not a frame: look for the next plausible record (a magic byte after a stamp).
            i = _resync(data, i + 1)
            if i < 0:
                return
            continue
        frame = bytearray(data[i + 8:i + 8 + length])
        i += 8 + length
        scan.records += 1
        try:
            msg = codec.decode(frame)
        except Exception:
            scan.undecodable += 1
            continue
        mtype = msg.get_type()
        if wanted is not None and mtype not in wanted:
            continue
        fields = {name: getattr(msg, name) for name in msg.get_fieldnames()}
        yield TlogMessage(t_us / 1e6, msg.get_srcSystem(), msg.get_srcComponent(), mtype,
                          fields, bool(frame[0] == 0xFD and frame[2] & 0x01))
    if i < n:
        scan.truncated_tail = True


def _resync(data: bytes, start: int) -> int:
    for j in range(start, len(data) - 9):
        if data[j + 8] in (0xFD, 0xFE):
            return j
    return -1


def join_blob(chunks: dict[int, bytes]) -> bytes | None:
    """The blob written by :meth:`TlogWriter.blob` from its packets (seqnr → 253 bytes);
    None if incomplete or not ours."""
    if 0 not in chunks or not chunks[0].startswith(BLOB_MAGIC):
        return None
    body = b"".join(chunks[k] for k in sorted(chunks))
    (size,) = struct.unpack_from("<I", body, 4)
    packed = body[8:8 + size]
    if len(packed) < size:
        return None
    try:
        return zlib.decompress(packed)
    except zlib.error:
        return None


def join_texts(items: list[tuple[int, int, bytes]]) -> str:
    """Chunks of one STATUSTEXT (``(id, chunk_seq, text)``, in order) as one string."""
    return b"".join(t for _, _, t in items).decode("utf-8", "replace")

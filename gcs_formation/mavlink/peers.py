"""The records a :class:`~gcs_formation.mavlink.link.Link` keeps: a peer (one remote
endpoint, its codec and its write function), a system heard on the link, what a link calls for
the system attached to a sysid, and the link's counters.

Below both the link and its transports (which make the peers), so that neither needs the other
to name them.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from gcs_formation.mavlink.codec import PeerCodec
from gcs_formation.mavlink.sinks import SinkPlan


class LinkListener(Protocol):
    """What a link calls for the system attached to a sysid (a :class:`Vehicle`)."""

    def on_message(self, msg: Any, received_s: float) -> None: ...
    def on_link_error(self, exc: BaseException) -> None: ...


@dataclass(frozen=True)
class LinkStats:
    """Counters of a link, summed over every peer it has had."""

    url: str
    peers: int
    packets_received: int
    bytes_received: int
    corrupt_frames: int
    packets_lost: int
    packets_sent: int
    bytes_sent: int
    send_dropped: int
    reconnects: int
    #: Well-formed frames with NaN/inf where the station reads numbers (dropped).
    invalid_frames: int = 0
    #: Frames of a message id the dialect lacks (their CRC cannot be checked; dropped).
    unknown_frames: int = 0


@dataclass(frozen=True)
class SystemInfo:
    """A sysid heard on the link (from its HEARTBEATs)."""

    sysid: int
    compid: int
    peer: str
    mav_type: int
    autopilot: int
    first_seen_s: float
    last_heartbeat_s: float


class Peer:
    """One remote endpoint with its codec and a way to write bytes to it."""

    def __init__(self, label: str, codec: PeerCodec, write: Callable[[bytes], bool]):
        self.label = label
        self.codec = codec
        self._write = write
        self.last_rx_s = time.monotonic()
        self.closed = False
        self.plan: SinkPlan | None = None   # the C walk's sinks for this peer

    def write(self, data: bytes) -> bool:
        if self.closed:
            return False
        return self._write(data)

"""Links: one transport (UDP, TCP, serial) carrying MAVLink to and from one or more systems.

A :class:`Link` is an async context manager. On enter it opens its transport (``LinkError`` if
it cannot: port in use, no such device), and starts its background tasks (GCS HEARTBEAT at
1 Hz to every peer; for ``tcp://`` a reconnecting client). On exit it closes everything and
tells every attached listener that the link is gone.

A *peer* is one remote endpoint (a UDP source address, one TCP connection, the serial line);
each has its own codec, so partial frames from one never mix with another's. A *system* is a
MAVLink sysid: it appears when its first message arrives, and outgoing messages for it go to
the peer it was last heard on. One peer may carry several systems (a router, a radio); two
peers both sending HEARTBEATs as the same sysid is a conflict that is reported to that sysid's
listener as a ``VehicleError`` (two vehicles cannot share a sysid on one link).

A link is built from three parts: the transports (UDP, TCP, serial: bytes on the wire to
``_receive`` calls) in :mod:`gcs_formation.mavlink.transports`; the receive path (what the
bytes mean: decoding, the signature check, dispatch by sysid, routes and conflicts) in
:mod:`gcs_formation.mavlink.receive`; and this module, which holds the state and opens, routes,
signs, sends and counts. The records they share (peers, systems, counters) are in
:mod:`gcs_formation.mavlink.peers`.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

from gcs_formation.errors import LinkError, VehicleError
from gcs_formation.mavlink.codec import PeerCodec, mav
from gcs_formation.mavlink.peers import LinkListener, LinkStats, Peer, SystemInfo
from gcs_formation.mavlink.receive import CONFLICT_WINDOW_S, Receiver
from gcs_formation.mavlink.signing import REJECT_REASONS, SigningKey, Verifier
from gcs_formation.mavlink.sinks import PositionSink
from gcs_formation.mavlink.tasks import TaskSet
from gcs_formation.mavlink.transports import Transports
from gcs_formation.mavlink.url import LinkSpec, parse_url

# The records and the conflict window were defined here first: still importable from here.
__all__ = ["CONFLICT_WINDOW_S", "UDP_PEER_IDLE_S", "Link", "LinkListener", "LinkStats",
           "SystemInfo"]

#: A UDP peer not heard for this long stops receiving our heartbeats.
UDP_PEER_IDLE_S = 10.0


class Link(Receiver, Transports):
    """A MAVLink transport by URL. See the module docstring; not re-entrant.

    ``sysid``/``compid`` are the station's own ids (default 255/190, what ArduPilot's GCS
    failsafe listens to). ``signing_key`` (32 bytes) signs every outgoing packet (MAVLink 2);
    :meth:`set_signing` gives one system its own key and, with ``require``, drops whatever
    that system sends unsigned, wrongly signed or replayed. ``tap(frame, outgoing)`` is
    called with every raw frame sent and every valid frame received (the flight log).
    """

    def __init__(self, url: str | LinkSpec, *, sysid: int = 255, compid: int = 190,
                 heartbeat_hz: float = 1.0, signing_key: bytes | None = None,
                 reconnect_max_s: float = 5.0,
                 tap: Callable[[bytes, bool], None] | None = None):
        self.spec = url if isinstance(url, LinkSpec) else parse_url(url)
        if not 1 <= sysid <= 255 or not 0 <= compid <= 255:
            raise LinkError(f"{self.spec.url}: station sysid/compid must be 1..255 / 0..255 "
                            f"(got {sysid}/{compid})")
        if signing_key is not None and len(signing_key) != 32:
            raise LinkError(f"{self.spec.url}: a MAVLink 2 signing key is 32 bytes "
                            f"(got {len(signing_key)})")
        self.sysid = sysid
        self.compid = compid
        self.heartbeat_hz = heartbeat_hz
        self.signing_key = signing_key
        self.reconnect_max_s = reconnect_max_s
        self._peers: dict[Any, Peer] = {}
        self._retired = PeerCodec(sysid, compid).stats  # counters of peers that went away
        self._retired_peers = 0
        self._send_dropped = 0
        self._reconnects = 0
        self._routes: dict[int, Peer] = {}
        #: Changes whenever where a message for some sysid would go may have changed (a route,
        #: a peer, a signing key, the link closing): a sender may cache routes meanwhile.
        self.route_epoch = 0
        self._systems: dict[int, SystemInfo] = {}
        self._hb_peers: dict[int, dict[str, float]] = {}  # sysid -> peer label -> last HB
        self._listeners: dict[int, tuple[str, LinkListener]] = {}
        self._system_event = asyncio.Event()  # set (and replaced) when a new sysid appears
        self._entered = False
        self._closed = False
        self._error: BaseException | None = None
        self._tasks = TaskSet(f"link {self.spec.url}", self._fail)
        self._transport: Any = None
        self._server: asyncio.AbstractServer | None = None
        self._serial_fd: int | None = None
        self._serial_out = bytearray()
        self._local_address: tuple[str, int] | None = None
        self._connect_error: str | None = None
        self.tap = tap
        self._keys: dict[int, bytes] = {}              # sysid -> its signing key
        self._verifiers: dict[int, Verifier] = {}      # sysid -> check (require mode)
        self._position_sinks: dict[int, PositionSink] = {}
        self._sinks_epoch = 0   # moves whenever a sink is added or removed
        self._watched: set[int] = set()   # sysids whose sink wants a call per position
        self._rejected: dict[int, dict[str, int]] = {}
        self._reject_logged: dict[tuple[int, str], int] = {}

    # ----------------------------------------------------------------- lifecycle
    async def __aenter__(self) -> Link:
        if self._entered:
            raise RuntimeError(f"link {self.spec.url} is not re-entrant")
        self._entered = True
        try:
            await self._open()
        except OSError as exc:
            await self._close_transport()
            raise LinkError(f"{self.spec.url}: cannot open: {exc.strerror or exc}") from exc
        if self.heartbeat_hz > 0:
            self._tasks.start(self._heartbeat_loop(), "heartbeat")
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Close the transport and end background tasks; listeners get a ``LinkError``."""
        if self._closed:
            return
        self._closed = True
        self.route_epoch += 1
        await self._tasks.aclose()
        await self._close_transport()
        err = self._error or LinkError(f"{self.spec.url}: link closed")
        self._wake()
        for _, listener in list(self._listeners.values()):
            listener.on_link_error(err)

    def _fail(self, exc: BaseException) -> None:
        """A transport broke for good: remember why and tell every listener."""
        if self._error is not None:
            return
        if not isinstance(exc, LinkError):
            exc = LinkError(f"{self.spec.url}: {exc}")
        self._error = exc
        self.route_epoch += 1
        self._wake()
        for _, listener in list(self._listeners.values()):
            listener.on_link_error(exc)

    @property
    def closed(self) -> bool:
        """True once the link was closed or failed for good."""
        return self._closed or self._error is not None

    @property
    def error(self) -> BaseException | None:
        """Why the link failed, if it did."""
        return self._error

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound (host, port) of a ``udpin``/``tcpin``/``udpout`` link (port 0 resolved)."""
        return self._local_address

    def _new_peer(self, key: Any, label: str, write: Callable[[bytes], bool]) -> Peer:
        link_id = len(self._peers) + self._retired_peers
        peer = Peer(label, PeerCodec(self.sysid, self.compid, self.signing_key, link_id), write)
        self._peers[key] = peer
        self.route_epoch += 1
        return peer

    def _retire(self, peer: Peer) -> None:
        peer.closed = True
        self.route_epoch += 1
        for key, p in list(self._peers.items()):
            if p is peer:
                del self._peers[key]
        for sysid, p in list(self._routes.items()):
            if p is peer:
                del self._routes[sysid]
        s, r = peer.codec.stats, self._retired
        r.packets_received += s.packets_received
        r.bytes_received += s.bytes_received
        r.corrupt_frames += s.corrupt_frames
        r.invalid_frames += s.invalid_frames
        r.unknown_frames += s.unknown_frames
        r.packets_lost += s.packets_lost
        r.packets_sent += s.packets_sent
        r.bytes_sent += s.bytes_sent
        self._retired_peers += 1

    # ----------------------------------------------------------------- public API
    def attach(self, sysid: int, name: str, listener: LinkListener) -> None:
        """Route every message from ``sysid`` to ``listener``; one listener per sysid.

        Raises ``VehicleError`` when another vehicle already claimed this sysid on this link.
        """
        if not 1 <= sysid <= 254:
            raise VehicleError(f"sysid {sysid} is not a vehicle sysid (1..254)", vehicle=name)
        if sysid == self.sysid:
            raise VehicleError(f"sysid {sysid} is the station's own sysid", vehicle=name)
        other = self._listeners.get(sysid)
        if other is not None and other[1] is not listener:
            raise VehicleError(
                f"sysid {sysid} on {self.spec.url} is already taken by vehicle {other[0]!r}; "
                "two vehicles cannot share one sysid on one link", vehicle=name)
        self._listeners[sysid] = (name, listener)
        if self.closed:
            listener.on_link_error(self._error or LinkError(f"{self.spec.url}: link closed"))

    def detach(self, sysid: int, listener: LinkListener) -> None:
        """Undo :meth:`attach` (and :meth:`add_position_sink`)."""
        entry = self._listeners.get(sysid)
        if entry is not None and entry[1] is listener:
            del self._listeners[sysid]
            self._position_sinks.pop(sysid, None)
            self._sinks_epoch += 1

    def add_position_sink(self, sysid: int, sink: PositionSink) -> None:
        """Write ``sysid``'s LOCAL_POSITION_NED into ``sink``'s table instead of handing it
        to the listener as a message (on the fast path: unsigned datagrams; otherwise the
        listener still gets the message)."""
        self._position_sinks[sysid] = sink
        self._sinks_epoch += 1

    def watch_positions(self, sysid: int, on: bool) -> None:
        """Whether ``sysid``'s position sink is called (``written``) for every position the C
        walk writes into its table (subscribers, waiters), or not (the vehicle reads its row
        when asked). The Python walk calls every sink."""
        if on:
            self._watched.add(sysid)
        else:
            self._watched.discard(sysid)

    def set_signing(self, sysid: int, key: SigningKey | bytes | None, *,
                    require: bool = False) -> None:
        """Sign what goes to ``sysid`` with ``key`` (None: the link's default); with
        ``require``, drop what ``sysid`` sends unless it is signed with ``key`` and fresh
        (counted per reason in :meth:`signing_rejected`, logged)."""
        secret = key.secret if isinstance(key, SigningKey) else key
        self.route_epoch += 1
        if secret is None:
            self._keys.pop(sysid, None)
        else:
            self._keys[sysid] = secret
        if require:
            if secret is None:
                raise LinkError(f"{self.spec.url}: sysid {sysid}: require signing needs a key")
            self._verifiers[sysid] = Verifier(SigningKey(secret, f"sysid {sysid}"))
        else:
            self._verifiers.pop(sysid, None)
        self._rejected.setdefault(sysid, dict.fromkeys(REJECT_REASONS, 0))

    def signing_rejected(self, sysid: int) -> dict[str, int]:
        """Packets from ``sysid`` dropped by the signing check, per reason."""
        return dict(self._rejected.get(sysid) or dict.fromkeys(REJECT_REASONS, 0))

    def _key_for(self, sysid: int | None) -> bytes | None:
        if sysid is not None and sysid in self._keys:
            return self._keys[sysid]
        return self.signing_key

    def _write(self, peer: Peer, msg: Any, key: bytes | None) -> bool:
        data = peer.codec.encode(msg, key)
        ok = peer.write(data)
        if ok and self.tap is not None:
            self.tap(data, True)
        return ok

    def describe_silence(self) -> str:
        """Why a system may be missing, for a timeout message: what the link did hear."""
        if self._connect_error is not None:
            return f"cannot connect: {self._connect_error}"
        dropped = {k: sum(c[k] for c in self._rejected.values()) for k in REJECT_REASONS}
        if any(dropped.values()):
            what = ", ".join(f"{n} {k}" for k, n in dropped.items() if n)
            hint = " (a wrong key?)" if dropped["bad_signature"] else ""
            return f"dropped by the signing check: {what}{hint}"
        if self._systems:
            return f"heard on this link: sysid {', '.join(map(str, sorted(self._systems)))}"
        if self.stats().packets_received:
            return "MAVLink received on this link, but no vehicle HEARTBEAT"
        return "nothing received on this link"

    def systems(self) -> dict[int, SystemInfo]:
        """Every non-GCS sysid that sent a HEARTBEAT on this link so far."""
        return {k: self._system_info(v) for k, v in self._systems.items()}

    async def wait_system(self, sysid: int | None = None, timeout_s: float = 10.0) -> SystemInfo:
        """Wait until ``sysid`` (or any system) has sent a HEARTBEAT; ``TimeoutError`` if not."""
        def found() -> SystemInfo | None:
            if sysid is None:
                return next(iter(self._systems.values()), None)
            return self._systems.get(sysid)

        async with asyncio.timeout(timeout_s):
            while (info := found()) is None:
                if self.closed:
                    raise self._error or LinkError(f"{self.spec.url}: link closed")
                await self._system_event.wait()
            return self._system_info(info)

    def send(self, sysid: int | None, msg: Any) -> bool:
        """Send one message towards ``sysid`` (``None``: every peer). False if it was dropped.

        A message for a system goes to the peer it was last heard on; before it has been heard
        it can only go where the link has a single fixed peer (udpout, tcp, serial).
        """
        if self.closed:
            self._send_dropped += 1
            return False
        if sysid is None:
            ok = False
            for peer in list(self._peers.values()):
                # Once per key the systems behind the peer expect, like the HEARTBEAT.
                for key in self._heartbeat_keys(peer):
                    ok = self._write(peer, msg, key) or ok
            return ok
        peer = self.route(sysid)
        if peer is None or not self._write(peer, msg, self._key_for(sysid)):
            self._send_dropped += 1
            return False
        return True

    def route(self, sysid: int) -> Peer | None:
        """The peer a message for ``sysid`` goes to now (None: nowhere yet, or closed)."""
        if self.closed:
            return None
        peer = self._routes.get(sysid)
        if peer is None and self.spec.kind in ("udpout", "tcp", "serial") and self._peers:
            peer = next(iter(self._peers.values()))
        return peer

    def count_dropped(self) -> None:
        """One message the caller could not write (counted in ``send_dropped``)."""
        self._send_dropped += 1

    def stats(self) -> LinkStats:
        """Counters so far (received, corrupt, lost by sequence gaps, sent, dropped)."""
        s = [p.codec.stats for p in self._peers.values()] + [self._retired]
        return LinkStats(
            url=self.spec.url, peers=len(self._peers) + self._retired_peers,
            packets_received=sum(x.packets_received for x in s),
            bytes_received=sum(x.bytes_received for x in s),
            corrupt_frames=sum(x.corrupt_frames for x in s),
            packets_lost=sum(x.packets_lost for x in s),
            packets_sent=sum(x.packets_sent for x in s),
            bytes_sent=sum(x.bytes_sent for x in s),
            send_dropped=self._send_dropped, reconnects=self._reconnects,
            invalid_frames=sum(x.invalid_frames for x in s),
            unknown_frames=sum(x.unknown_frames for x in s))

    # ----------------------------------------------------------------- heartbeat
    def heartbeat_message(self) -> Any:
        """The station's HEARTBEAT: MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, state ACTIVE."""
        return mav.MAVLink_heartbeat_message(
            mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE, 3)

    def _heartbeat_keys(self, peer: Peer) -> list[bytes | None]:
        """One HEARTBEAT per key the systems behind ``peer`` expect (a signed vehicle drops
        one signed with another vehicle's key); all the link's keys before any is routed."""
        routed = [s for s, p in self._routes.items() if p is peer]
        keys = ({self._key_for(s) for s in routed} if routed
                else {*self._keys.values(), self.signing_key} if self._keys
                else {self.signing_key})
        if len(keys) > 1:
            keys.discard(None)
        return sorted(keys, key=lambda k: k or b"")

    async def _heartbeat_loop(self) -> None:
        period = 1.0 / self.heartbeat_hz
        start = time.monotonic()
        n = 0
        while True:
            now = time.monotonic()
            for peer in list(self._peers.values()):
                if self.spec.kind == "udpin" and now - peer.last_rx_s > UDP_PEER_IDLE_S:
                    continue
                for key in self._heartbeat_keys(peer):
                    self._write(peer, self.heartbeat_message(), key)
            n += 1
            # Scheduled against the start so that the rate does not drift.
            await asyncio.sleep(max(0.0, start + n * period - time.monotonic()))

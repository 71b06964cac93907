"""The receive path of a :class:`~gcs_formation.mavlink.link.Link`: what a peer's bytes
mean. Frames are decoded by the peer's codec (the C walk, the Python walk or pymavlink),
checked against a required signature, counted, recorded (``tap``), and handed to the listener
of their sysid; a HEARTBEAT keeps the route to its system and the table of systems, and two
peers sending as one sysid are reported to its listener as a conflict.

A mixin the link is built from (as :class:`~gcs_formation.mavlink.transports.Transports` is):
the link holds the state, these methods read bytes into it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from gcs_formation.errors import VehicleError
from gcs_formation.mavlink.codec import RawFrame, RefusedFrame, c_walk_built, mav, position_frame
from gcs_formation.mavlink.peers import LinkListener, Peer, SystemInfo
from gcs_formation.mavlink.signing import REJECT_REASONS
from gcs_formation.mavlink.sinks import PositionSink, SinkPlan

if TYPE_CHECKING:
    from gcs_formation.mavlink.signing import Verifier
    from gcs_formation.mavlink.url import LinkSpec

# The link's logger: a failing handler or a dropped frame reads as the link's, as it did.
log = logging.getLogger("gcs_formation.mavlink.link")

#: Two peers claiming one sysid within this many seconds of each other is a conflict.
CONFLICT_WINDOW_S = 3.0


class Receiver:
    """The receive half of :class:`~gcs_formation.mavlink.link.Link` (see the module
    docstring)."""

    if TYPE_CHECKING:   # provided by the link
        spec: LinkSpec
        sysid: int
        compid: int
        tap: Callable[[bytes, bool], None] | None
        route_epoch: int
        _routes: dict[int, Peer]
        _systems: dict[int, SystemInfo]
        _hb_peers: dict[int, dict[str, float]]
        _listeners: dict[int, tuple[str, LinkListener]]
        _system_event: asyncio.Event
        _verifiers: dict[int, Verifier]
        _position_sinks: dict[int, PositionSink]
        _sinks_epoch: int
        _watched: set[int]
        _rejected: dict[int, dict[str, int]]

    def _receive(self, peer: Peer, data: bytes, datagram: bool = False) -> None:
        now = time.monotonic()
        peer.last_rx_s = now
        codec = peer.codec
        if datagram and not self._verifiers:
            if self._position_sinks and c_walk_built():
                plan = peer.plan
                key = (self.route_epoch, self._sinks_epoch)
                if plan is None or plan.key != key:
                    plan = peer.plan = SinkPlan(key, self._position_sinks, self._routes, peer)
                if plan.data is not None:
                    tap = self.tap
                    kept: list[Any] | None = [] if tap is not None else None
                    got = codec.walk_into(data, plan.rows, plan.compids, plan.data,
                                          plan.counts, self.sysid << 8 | self.compid, now,
                                          kept)
                    if got is not None:
                        if kept:   # the flight log: every kept frame, in order
                            for k in kept:
                                tap(data[k[0]:k[1]] if type(k) is tuple else k, False)
                        self._receive_walked(peer, plan, *got, now)
                        return
            frames = codec.decode_datagram(data)
            if frames is not None:
                self._receive_counted(peer, data, frames, now)
                return
        tap = self.tap
        for msg in codec.decode(data, datagram=datagram, refused=True):
            if type(msg) is RefusedFrame:
                # Arrived whole, dropped for its content: not lost. A signed sender's
                # cannot be checked, so it must not move that sender's sequence.
                if msg.sysid not in self._verifiers:
                    codec.follow(*msg)
                continue
            sysid = msg.get_srcSystem()
            verifier = self._verifiers.get(sysid)
            if verifier is not None:
                # Before anything else looks at it: an unsigned HEARTBEAT must not even
                # count as a second peer claiming the sysid, a replay not as a second sender.
                reason = verifier.check(msg.get_msgbuf())
                if reason is not None:
                    self._reject(sysid, reason, peer, msg)
                    continue
            codec.account(msg)
            if codec.interleaved:
                self._interleaved(peer)
            if sysid == self.sysid and msg.get_srcComponent() == self.compid:
                continue  # our own packets echoed by a broadcast or a router
            if tap is not None:
                tap(msg.get_msgbuf(), False)
            self._dispatch(peer, msg, sysid, now)

    def _receive_counted(self, peer: Peer, data: bytes, frames: list[Any],
                         now: float) -> None:
        """What :meth:`_receive` does with a datagram ``PeerCodec.decode_datagram`` took
        apart (every frame already counted): a position for a vehicle with a position sink
        (``add_position_sink``) goes into its table, one write per table and datagram, with
        no message object; everything else as one by one."""
        codec = peer.codec
        if codec.interleaved:
            self._interleaved(peer)
        tap = self.tap
        own_sysid, own_compid = self.sysid, self.compid
        routes = self._routes
        sinks = self._position_sinks
        batches: dict[int, tuple[Any, dict[int, Any], dict[int, PositionSink]]] = {}
        repeats: list[Any] = []
        for f in frames:
            if type(f) is not tuple:
                sysid = f.get_srcSystem()
                if sysid == own_sysid and f.get_srcComponent() == own_compid:
                    continue  # our own packets echoed by a broadcast or a router
                if tap is not None:
                    tap(f.get_msgbuf(), False)
                self._dispatch(peer, f, sysid, now)
                continue
            sysid, compid = f[0], f[1]
            if sysid == own_sysid and compid == own_compid:
                continue
            if tap is not None:
                tap(data[f[2]:f[3]], False)
            route = routes.get(sysid)
            if route is None:
                routes[sysid] = route = peer
                self.route_epoch += 1
            sink = sinks.get(sysid)
            if sink is None or sink.compid != compid:
                if sysid in self._listeners:
                    self._dispatch(peer, position_frame(data, f), sysid, now)
                continue
            if route is not peer:
                continue  # a conflicting duplicate: never mix two vehicles' data
            batch = batches.get(id(sink.table))
            if batch is None:
                batches[id(sink.table)] = batch = (sink.table, {}, {})
            if sink.row in batch[1]:
                repeats.append(sink)   # an older sample of this datagram: superseded
            batch[1][sink.row] = f
            batch[2][sink.row] = sink
        for table, samples, _ in batches.values():
            table.write_samples(samples, now)
        for _, _, by_row in batches.values():
            for sink in by_row.values():
                sink.written(now)
        for sink in repeats:
            sink.superseded()

    def _receive_walked(self, peer: Peer, plan: SinkPlan, frames: list[Any],
                        same: list[Any], written: list[int], repeats: list[int],
                        now: float) -> None:
        """What :meth:`_receive` does after the C walk (``PeerCodec.walk_into``) wrote the
        positions of ``plan``'s systems into their table: tell those systems, dispatch the
        other frames (counted already) one by one, and the repeated ones (equal to their
        sender's last) as that last message, received now."""
        if peer.codec.interleaved:
            self._interleaved(peer)
        for f in (*frames, *same):   # our own echoes are not among them
            self._dispatch(peer, f, f.get_srcSystem(), now)
        sinks = plan.by_sysid
        watched = self._watched
        if watched:   # the others read their row when asked (``Vehicle._materialise``)
            for sysid in written:
                if sysid in watched:
                    sinks[sysid].written(now)
        for sysid in repeats:
            sinks[sysid].superseded()

    def _dispatch(self, peer: Peer, msg: Any, sysid: int, now: float) -> None:
        if msg.get_msgId() == mav.MAVLINK_MSG_ID_HEARTBEAT:
            self._heartbeat_seen(peer, msg, now)
        elif sysid not in self._routes:
            self._routes[sysid] = peer
            self.route_epoch += 1
        if type(msg) is RawFrame:
            return  # recorded and counted; no listener reads a field of it
        entry = self._listeners.get(sysid)
        if entry is None:
            return
        if self._routes.get(sysid) is not peer:
            return  # a conflicting duplicate: never mix two vehicles' data
        try:
            entry[1].on_message(msg, now)
        except Exception:
            log.exception("%s: handler for sysid %d failed on %s", self.spec.url, sysid,
                          msg.get_type())

    def _interleaved(self, peer: Peer) -> None:
        codec = peer.codec
        for sid, _ in list(codec.interleaved):
            self._conflict(sid, [f"{peer.label} (two interleaved packet sequences)"])
        codec.interleaved.clear()

    def _reject(self, sysid: int, reason: str, peer: Peer, msg: Any) -> None:
        counts = self._rejected.setdefault(sysid, dict.fromkeys(REJECT_REASONS, 0))
        counts[reason] += 1
        n = counts[reason]
        # The first few, then every power of ten: a flood must not flood the log too.
        if n <= 3 or (n >= 10 and 10 ** (len(str(n)) - 1) == n):
            name = self._listeners.get(sysid, (f"sysid {sysid}", None))[0]
            log.warning("%s: dropped %s %s from %s on %s (%d so far)", name, reason,
                        msg.get_type(), peer.label, self.spec.url, n)

    def _heartbeat_seen(self, peer: Peer, msg: Any, now: float) -> None:
        if msg.type == mav.MAV_TYPE_GCS:
            return  # another ground station, not a vehicle
        sysid = msg.get_srcSystem()
        label = peer.label
        seen = self._hb_peers.get(sysid)
        if seen is None:
            self._hb_peers[sysid] = seen = {}
        seen[label] = now
        if len(seen) > 1:
            recent = [lb for lb, t in seen.items() if now - t <= CONFLICT_WINDOW_S]
            if len(recent) > 1:
                self._conflict(sysid, recent)
        else:
            recent = [label]
        route = self._routes.get(sysid)
        if route is not peer and (route is None or route.closed or route.label not in recent):
            self._routes[sysid] = peer
            self.route_epoch += 1
        info = self._systems.get(sysid)
        compid = msg.get_srcComponent()
        if (info is None or info.peer != label or info.compid != compid
                or info.mav_type != msg.type or info.autopilot != msg.autopilot):
            self._systems[sysid] = SystemInfo(
                sysid=sysid, compid=compid, peer=label, mav_type=msg.type,
                autopilot=msg.autopilot, first_seen_s=info.first_seen_s if info else now,
                last_heartbeat_s=now)
            if info is None:
                self._wake()

    def _system_info(self, info: SystemInfo) -> SystemInfo:
        """``info`` with the time of its last HEARTBEAT (kept apart: rebuilding the record
        for every HEARTBEAT of hundreds of vehicles costs more than reading it)."""
        last = max(self._hb_peers.get(info.sysid, {}).values(), default=info.last_heartbeat_s)
        return dataclasses.replace(info, last_heartbeat_s=last)

    def _wake(self) -> None:
        self._system_event.set()
        self._system_event = asyncio.Event()

    def _conflict(self, sysid: int, labels: list[str]) -> None:
        entry = self._listeners.get(sysid)
        if entry is None:
            return
        name, listener = entry
        listener.on_link_error(VehicleError(
            f"two vehicles send as sysid {sysid} on {self.spec.url} "
            f"(from {' and '.join(sorted(labels))}); give each vehicle its own sysid",
            vehicle=name))

"""The state stream: what the station is doing, as plain JSON-able dicts with units in the keys.

One source for every watcher (the MQTT bridge today, a live web view tomorrow), so they all
show the same thing. No transport here: a consumer calls :meth:`StateStream.vehicles` /
:meth:`StateStream.formation` at its own rate and drains its own :class:`EventQueue`.

Frames: every ``*_enu_m`` is the common (flight) frame: ENU metres from the formation origin
(``origin``), with the scenario moved up by the start altitude (``scenario_shift_m``: the
flight file's coordinates are ``enu - scenario_shift_m``). ``t_s`` is station time (the
station clock, scaled by ``--speedup``), ``t_unix_s`` the wall clock. Payload layouts and
their JSON schemas: docs/mqtt.md, ``gcs_formation/mqtt/schema.json``.
"""

from __future__ import annotations

import asyncio
import collections
import math
import time
from typing import Any

import numpy as np

from gcs_formation.station.core import Station

SCHEMA_PREFIX = "gcs-formation"
SEVERITIES = {0: "emergency", 1: "alert", 2: "critical", 3: "error", 4: "warning", 5: "notice",
              6: "info", 7: "debug"}
WATCH_PERIOD_S = 0.1
"""How often (station s) modes and armed flags are compared for change events."""


def _vec(a: Any, nd: int = 4) -> list[float] | None:
    if a is None:
        return None
    arr = np.asarray(a, dtype=float).reshape(-1)
    if not np.isfinite(arr).all():
        return None
    return [round(float(x), nd) + 0.0 for x in arr]   # + 0.0: no "-0.0" in the JSON


def _num(x: Any, nd: int = 4) -> float | None:
    if x is None:
        return None
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


class EventQueue:
    """A bounded queue of event dicts: when full the oldest is dropped and counted
    (``dropped``), so a slow consumer never grows memory nor blocks the station."""

    def __init__(self, maxlen: int = 1000, *, wake: asyncio.Event | None = None):
        self._q: collections.deque[dict[str, Any]] = collections.deque(maxlen=maxlen)
        self._ready = asyncio.Event()
        self._wake = wake   # also set on every put: one consumer waiting on several queues
        self.dropped = 0

    def put(self, ev: dict[str, Any]) -> None:
        if len(self._q) == self._q.maxlen:
            self.dropped += 1
        self._q.append(ev)
        self._ready.set()
        if self._wake is not None:
            self._wake.set()

    def put_front(self, ev: dict[str, Any]) -> None:
        """Give an event back (a publish that failed) so it goes out first next time."""
        if len(self._q) == self._q.maxlen:
            self.dropped += 1
            return
        self._q.appendleft(ev)
        self._ready.set()

    async def get(self) -> dict[str, Any]:
        while not self._q:
            self._ready.clear()
            await self._ready.wait()
        return self._q.popleft()

    def drain(self) -> list[dict[str, Any]]:
        """Every queued event at once, oldest first (a consumer that polls)."""
        out = list(self._q)
        self._q.clear()
        return out

    def __len__(self) -> int:
        return len(self._q)


class StateStream:
    """The station's state as dicts; one per station (:meth:`of`), shared by its consumers.

    It also turns what it watches into events: a vehicle's mode or armed flag changing
    (``mode`` / ``armed``) when a consumer calls :meth:`check_changes` (every
    ``WATCH_PERIOD_S``; several consumers calling it is harmless: a change is reported once).
    The stream owns no task, so it never outlives its consumers or keeps the station up.
    """

    def __init__(self, st: Station):
        self.st = st
        self.flight = st.config.name
        self._queues: list[EventQueue] = []
        self._last: dict[str, tuple[Any, Any]] = {}
        self._last_text: dict[str, float] = {}
        st.event_sinks.append(self._fan_out)

    @classmethod
    def of(cls, st: Station) -> StateStream:
        """The station's stream (made on first use)."""
        stream = getattr(st, "state_stream", None)
        if stream is None:
            stream = cls(st)
            st.state_stream = stream  # type: ignore[attr-defined]
        return stream

    # -- events ----------------------------------------------------------------------------

    def subscribe(self, maxlen: int = 1000, *, wake: asyncio.Event | None = None
                  ) -> EventQueue:
        q = EventQueue(maxlen, wake=wake)
        self._queues.append(q)
        return q

    def unsubscribe(self, q: EventQueue) -> None:
        if q in self._queues:
            self._queues.remove(q)

    def _fan_out(self, ev: dict[str, Any]) -> None:
        ev = {"schema": f"{SCHEMA_PREFIX}/event/1", "flight": self.flight, **ev}
        for q in self._queues:
            q.put(ev)

    def check_changes(self) -> None:
        for m in self.st.members:
            tel = m.telemetry
            if tel.status is None:
                continue   # no HEARTBEAT yet: nothing to compare (a view watching from the
                           # start would report "mode None -> ..." for every vehicle)
            now = (tel.mode, tel.armed)
            before = self._last.get(m.name)
            self._last[m.name] = now
            if before is None:
                if tel.status_text is not None:
                    self._last_text[m.name] = tel.status_text.received_s  # old news
                continue
            if before[0] != now[0]:
                self.st.event("mode", f"{m.name}: mode {before[0]} -> {now[0]}",
                              vehicle=m.name, mode=now[0], previous=before[0])
            if before[1] != now[1]:
                self.st.event("armed", f"{m.name}: {'armed' if now[1] else 'disarmed'}",
                              vehicle=m.name, armed=bool(now[1]))
            text = tel.status_text
            if text is not None and self._last_text.get(m.name) != text.received_s:
                # The autopilot's own words: its failsafes and refusals arrive as STATUSTEXT.
                # Only the latest is kept per vehicle, so a burst within one watch period
                # shows its last line.
                self._last_text[m.name] = text.received_s
                self.st.event("vehicle_text", f"{m.name} says: {text.text}", vehicle=m.name,
                              severity=int(text.severity),
                              severity_name=SEVERITIES.get(int(text.severity), "?"))

    # -- state -----------------------------------------------------------------------------

    def vehicles(self) -> list[dict[str, Any]]:
        """One dict per vehicle (``vehicle-state/1``)."""
        st = self.st
        t_s, t_unix = st.clock.now_s(), time.time()
        slots = st.slots_m() if st.controller is not None else None
        loop = st.loop
        out = []
        for i, m in enumerate(st.members):
            tel = m.telemetry
            state = m.latest_state()
            pos = None if state is None else np.asarray(state.pos_m, dtype=float)
            vel = None if state is None else np.asarray(state.vel_mps, dtype=float)
            lat = lon = alt = None
            frame = getattr(st, "frame", None)
            if pos is not None and frame is not None and np.isfinite(pos).all():
                lat, lon, alt = frame.enu_to_geodetic(pos)
            age = st.age_s(m)
            hb_age = (None if tel.status is None else
                      t_s - st.clock.from_monotonic(tel.status.received_s))
            err = None
            if pos is not None and slots is not None:
                err = float(np.linalg.norm(pos - slots[i]))
            batt = tel.battery
            out.append({
                "schema": f"{SCHEMA_PREFIX}/vehicle-state/1", "flight": self.flight,
                "vehicle": m.name, "t_s": _num(t_s), "t_unix_s": round(t_unix, 4),
                "pos_enu_m": _vec(pos), "vel_enu_mps": _vec(vel),
                "lat_deg": _num(lat, 8), "lon_deg": _num(lon, 8), "alt_amsl_m": _num(alt, 3),
                "slot_enu_m": _vec(None if slots is None else slots[i]),
                "formation_error_m": _num(err),
                "mode": tel.mode, "armed": tel.armed,
                "battery_pct": _num(None if batt is None else batt.remaining_pct, 1),
                "battery_v": _num(None if batt is None else batt.voltage_v, 3),
                "link_age_s": _num(age), "heartbeat_age_s": _num(hb_age),
                "in_formation": None if loop is None else bool(loop.active[i]),
                "state": m.state,
                "landed": tel.landed.state if tel.landed is not None else None,
            })
        return out

    def formation(self) -> dict[str, Any]:
        """The formation as a whole (``formation-state/1``)."""
        st = self.st
        t_s, t_unix = st.clock.now_s(), time.time()
        ctl = st.controller
        loop = st.loop
        pos = st.positions_m()
        active = (np.asarray(loop.active, dtype=bool) if loop is not None
                  else np.ones(len(st.members), dtype=bool))
        known = active & np.isfinite(pos).all(axis=1)
        p = pos[known]
        min_sep = None
        if len(p) > 1:
            d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
            min_sep = float(d[np.triu_indices(len(p), 1)].min())
        clearance = None
        err_max = None
        obstacles = []
        if ctl is not None:
            obs = ctl.law.obstacles
            centers = np.asarray(obs.centers_m, dtype=float).reshape(-1, 3)
            radii = np.asarray(obs.radii_m, dtype=float).reshape(-1)
            obstacles = [{"center_enu_m": _vec(c), "radius_m": _num(r)}
                         for c, r in zip(centers, radii, strict=True)]
            if len(radii) and len(p):
                clearance = float((np.linalg.norm(p[:, None, :] - centers[None], axis=2)
                                   - radii[None]).min())
            if len(p):
                err_max = float(np.linalg.norm(p - st.slots_m()[known], axis=1).max())
        sp = loop.last_setpoints if loop is not None else None
        origin = getattr(st, "frame", None)
        lla = origin.origin_lla if origin is not None else None
        stats = loop.scheduler.stats.summary() if loop is not None and st.loop_running else {}
        return {
            "schema": f"{SCHEMA_PREFIX}/formation-state/1", "flight": self.flight,
            "t_s": _num(t_s), "t_unix_s": round(t_unix, 4), "phase": st.state,
            "leader_pos_enu_m": _vec(st.controller_leader_pos() if ctl is not None else None),
            "leader_vel_enu_mps": _vec(None if sp is None else sp.leader_vel_mps),
            "target_enu_m": _vec(st.target_m()),
            "scenario_shift_m": _vec(st.shift_m),
            "origin": None if lla is None else {"lat_deg": _num(lla[0], 8),
                                                "lon_deg": _num(lla[1], 8),
                                                "alt_amsl_m": _num(lla[2], 3)},
            "offsets_m": {n: _vec(o) for n, o in zip(st.names, st.offsets_m(), strict=True)},
            "reshaping": bool(getattr(ctl, "reshaping", False)),
            "held": bool(loop.held) if loop is not None else True,
            "vehicles": len(st.members), "in_formation": int(active.sum()),
            "min_separation_m": _num(min_sep), "min_clearance_m": _num(clearance),
            "formation_error_max_m": _num(err_max), "obstacles": obstacles,
            "loop_rate_hz": _num(stats.get("achieved_rate_hz"), 2),
            "loop_overruns": stats.get("overruns"),
        }

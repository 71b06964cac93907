"""The fixed-rate formation loop: snapshot → common frame → controller → safety → send.

One tick (DESIGN.md "The station's loop"):

1. take every member's latest state (position and velocity already in the common ENU frame,
   with the monotonic time it was received) — a snapshot, never waiting for a packet;
2. compute each state's age on the station clock; a member whose state is older than
   ``stale_after_s`` (or never arrived) is taken **out of the formation** (the controller's
   ``active`` mask), commanded to hold (``on_stale``) and the whole formation holds (the leader
   reference stops, ``controller.hold()``); it does not come back by itself;
3. the safety supervisor (``safety.supervisor.Supervisor``, once ``supervising`` is set: from the
   moment the vehicles were switched to OFFBOARD/GUIDED) checks the measurements against the
   limits — separation, obstacles, speed, formation error, the position setpoints sent on the
   previous tick, the vehicles' modes — and applies the action it decides: ``hold`` takes the
   offending vehicles out of the formation (``on_safety`` commands them to hover) and holds
   the formation; ``land`` holds it and the station lands everything; a vehicle that left its
   setpoint mode or stopped following its setpoints is taken out like a stale one;
4. ``FormationController.tick`` (prediction by age, the law, clamps);
5. safety: NaN refusal and the acceleration / speed clamps again, the geofence on every
   position setpoint (a second line of defence: nothing non-finite or over-limit leaves);
6. send to every active member that is streaming, in the setpoint form of its autopilot.

The loop knows nothing of MAVLink: a member is anything with :class:`LoopMember`'s methods
(defined beside ``gcs_formation.station.fleet.Member``, which wraps a MAVLink
``Vehicle``), so the benchmark and the tests
exercise the very same tick.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gcs_formation.errors import GcsError, SafetyError
from gcs_formation.station.clock import AgeStats, FixedRate, StationClock
from gcs_formation.station.fleet import FORM_FIELDS, LoopMember, MemberState, SetpointForm


@dataclass
class LoopEvent:
    """Something the loop did that the operator and the report must know about."""

    t_s: float
    vehicle: str
    # "stale" (taken out of the formation), "refused" (non-finite setpoint held), a safety
    # supervisor kind ("separation", "obstacle", "speed", "formation_error": breaches;
    # "tracking", "mode": taken out of the formation), "tick_error"
    kind: str
    detail: str
    age_s: float | None = None  # for "stale": the telemetry's age when the vehicle was taken out


class FormationLoop:
    """Runs ``controller`` against ``members`` at ``period_s`` on ``clock``.

    ``controller`` is a ``gcs_formation.control.controller.FormationController`` (anything with
    its ``tick/hold/resume``). ``streaming`` (per member) gates what is sent: ArduPilot must not
    receive a setpoint while its takeoff climbs. ``recorder(now_s, pos, vel, active, sp,
    sample_s=...)`` is called after each tick (the flight log); ``sample_s`` (n,) is each
    state's ``sample_time_s`` (NaN where unknown). ``on_stale(index)`` is called once when a member
    is taken out (the station commands it to hold, without blocking the loop).
    ``safety_fn(i, pos, vel, acc) -> (pos, vel, acc)`` checks one member's setpoint (raises
    ``SafetyError`` on a non-finite value) — the station passes ``safety.limit_setpoint``.
    ``supervisor``: a ``safety.supervisor.Supervisor`` (checks run once ``supervising`` is set);
    ``on_safety(breach, action)`` is called for each breach or out-of-formation event it
    reports, before the loop applies the action (``action``: ``hold``, ``land``, ``none`` for a
    breach; ``out`` for a tracking / mode event), so that the station logs it and commands
    the vehicles.
    """

    def __init__(
        self,
        members: Sequence[LoopMember],
        controller: Any,
        *,
        clock: StationClock,
        period_s: float,
        stale_after_s: float = 0.5,
        safety_fn: Callable[[int, Any, Any, Any], tuple[Any, Any, Any]] | None = None,
        recorder: Callable[..., None] | None = None,
        on_stale: Callable[[int], None] | None = None,
        on_hold: Callable[[str], None] | None = None,
        supervisor: Any = None,
        on_safety: Callable[[Any, str], None] | None = None,
        on_escape: Callable[[str, str], None] | None = None,
        on_filter: Callable[[str], None] | None = None,
        batch: Any = None,
        safety_batch: Callable[..., tuple[Any, Any, Any, np.ndarray]] | None = None,
    ):
        self.members = list(members)
        #: Every member at once (``fleet.FleetBatch``: ``states()``, ``send(rows, ...)``) and
        #: its safety check (``safety_batch(pos, vel, acc) -> (pos, vel, acc, refused)`` on
        #: (k, 3) arrays): the many-vehicle path; None: one member at a time.
        self.batch = batch
        self.safety_batch = safety_batch
        n = len(self.members)
        self.controller = controller
        self.clock = clock
        self.scheduler = FixedRate(clock, period_s)
        self.stale_after_s = float(stale_after_s)
        self.safety_fn = safety_fn
        self.recorder = recorder
        self.on_stale = on_stale
        self.on_hold = on_hold
        self.supervisor = supervisor
        self.on_safety = on_safety
        self.on_escape = on_escape
        self.on_filter = on_filter
        #: When the safety filter last made each vehicle brake (station s): one event per
        #: episode, a new one only after FILTER_CLEAR_S without braking.
        self._braked_at: dict[int, float] = {}
        self._escape: Any = None
        self._escape_seen = 0
        self.supervising = False
        #: Seconds since the operator's last heartbeat (None: not watched); set by the station.
        self.operator_age: Callable[[], float | None] | None = None
        self.last_sent_pos = np.full((n, 3), np.nan)
        self.last_sent_s = np.nan
        self.active = np.ones(n, dtype=bool)
        self.streaming = np.zeros(n, dtype=bool)
        self.events: list[LoopEvent] = []
        self.ages = AgeStats()
        self.last_pos = np.zeros((n, 3))
        self.last_vel = np.zeros((n, 3))
        self.last_age = np.full(n, np.inf)
        self.last_sample_s = np.full(n, np.nan)
        self._seen = np.zeros(n, dtype=bool)
        self.held = False
        self.last_setpoints: Any = None
        self.ticks = 0
        self.tick_errors = 0

    # -- one tick --------------------------------------------------------------------------

    def snapshot(self, now_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Latest positions, velocities (n, 3) and ages (n,) in station seconds."""
        if self.batch is not None:
            return self._snapshot_batch(now_s)
        for i, m in enumerate(self.members):
            st = m.latest_state()
            if st is None:
                continue
            p = np.asarray(st.pos_m, dtype=float)
            v = np.asarray(st.vel_mps, dtype=float)
            if np.isfinite(p).all() and np.isfinite(v).all():
                self.last_pos[i] = p
                self.last_vel[i] = v
                # A packet read after ``now_s`` was taken is "fresh", not from the future; the
                # link's one-way latency (measured at connect) is part of the sample's age.
                self.last_age[i] = (max(0.0, now_s - self.clock.from_monotonic(st.stamp_mono))
                                    + getattr(m, "latency_s", 0.0))
                self.last_sample_s[i] = (np.nan if st.sample_time_s is None
                                         else float(st.sample_time_s))
                self._seen[i] = True
            # A non-finite report keeps the previous one: it ages and goes stale if it persists.
        age = np.where(self._seen, self.last_age, np.inf)
        return self.last_pos.copy(), self.last_vel.copy(), age

    def _snapshot_batch(self, now_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pos, vel, stamp, sample = self.batch.states()
        ok = np.isfinite(stamp) & np.isfinite(pos).all(axis=1) & np.isfinite(vel).all(axis=1)
        self.last_pos[ok] = pos[ok]
        self.last_vel[ok] = vel[ok]
        age = np.maximum(0.0, now_s - self.clock.from_monotonic(stamp[ok]))
        self.last_age[ok] = age + self.batch.latency_s[ok]
        self.last_sample_s[ok] = sample[ok]
        self._seen |= ok
        return self.last_pos.copy(), self.last_vel.copy(), np.where(self._seen, self.last_age,
                                                                     np.inf)

    def take_out(self, i: int, now_s: float, why: str, age_s: float | None = None,
                 kind: str = "stale") -> None:
        """Remove member ``i`` from the formation, hold the formation, tell the station
        (``on_stale`` for a stale member; the supervisor's events go through ``on_safety``)."""
        if not self.active[i]:
            return
        self.active[i] = False
        self.streaming[i] = False
        if self.supervisor is not None:
            self.supervisor.forget(i)
        if kind == "stale":
            self.events.append(LoopEvent(now_s, self.members[i].name, "stale", why, age_s))
        self.hold_formation(f"{self.members[i].name} out of the formation: {why}")
        if kind == "stale" and self.on_stale is not None:
            self.on_stale(i)

    def expect_mode_change(self, i: int) -> None:
        """The station is about to change member ``i``'s mode (land, RTL, hold): the
        supervisor must not take that for the vehicle leaving OFFBOARD/GUIDED."""
        if self.supervisor is not None:
            self.supervisor.expect_mode_change(i)

    def supervise(self, now_s: float, pos: np.ndarray, vel: np.ndarray, age: np.ndarray
                  ) -> list[Any]:
        """Run the supervisor on this tick's measurements and apply what it decides."""
        sup = self.supervisor
        if sup is None or not self.supervising:
            return []
        flown = self.active & self.streaming
        known = np.isfinite(age) & (age <= self.stale_after_s)
        slots = None
        offsets = getattr(self.controller, "offsets_m", None)
        if offsets is not None:
            # An operator's reshape moves the slots the supervisor measures against.
            sup.offsets_m = np.asarray(offsets, dtype=float)
        if self.last_setpoints is not None:
            slots = np.asarray(self.last_setpoints.leader_pos_m, dtype=float) + sup.offsets_m
        mode_ok, modes = self._modes()
        # The setpoints were sent at the previous tick; each measurement is ``age`` old now.
        dt = np.where(np.isfinite(age), self.last_sent_s - now_s + age, 0.0)
        leader = (None if self.last_setpoints is None
                  else np.asarray(self.last_setpoints.leader_pos_m, dtype=float))
        breaches = sup.check(now_s, pos, vel, flown, known=known, slots_m=slots,
                             setpoint_pos_m=self.last_sent_pos, setpoint_dt_s=dt,
                             mode_ok=mode_ok, modes=modes, sample_s=self.last_sample_s,
                             battery_pct=self._batteries(), leader_pos_m=leader,
                             released=not self.held,
                             operator_age_s=(self.operator_age() if self.operator_age
                                             is not None else None))
        if not breaches:
            return breaches
        action = sup.decide(breaches)
        for b in breaches:
            self.events.append(LoopEvent(now_s, ",".join(b.vehicles) or "*", b.kind, b.text))
            if self.on_safety is not None:
                self.on_safety(b, action if b.escalates else b.response)
        for b in breaches:
            if not b.escalates:
                if b.response in ("out", "land_vehicle"):
                    self.take_out(b.indices[0], now_s, b.text, kind=b.kind)
                else:
                    self.hold_formation(f"{b.kind}: {b.text}")
            elif action == "hold":
                for i in b.indices:
                    self.take_out(i, now_s, b.text, kind=b.kind)
            elif action == "land":
                self.hold_formation(f"{b.kind}: {b.text}; landing")
        return breaches

    def _batteries(self) -> np.ndarray | None:
        """Each member's reported charge, percent (NaN: not reported; None: no member can)."""
        if self.batch is not None:
            b = self.batch.status.battery_pct
            return None if np.isnan(b).all() else b.copy()
        out = np.full(len(self.members), np.nan)
        any_known = False
        for i, m in enumerate(self.members):
            fn = getattr(m, "battery_pct", None)
            pct = fn() if fn is not None else None
            if pct is not None:
                out[i] = pct
                any_known = True
        return out if any_known else None

    def _modes(self) -> tuple[np.ndarray | None, list[str | None] | None]:
        """Which members' last HEARTBEAT shows their setpoint mode (None if none can say)."""
        if self.batch is not None:
            st = self.batch.status
            if not (st.setpoint_mode >= 0).any():
                return None, None
            return st.setpoint_mode == 1, list(st.mode)
        ok = np.zeros(len(self.members), dtype=bool)
        names: list[str | None] = []
        any_known = False
        for i, m in enumerate(self.members):
            fn = getattr(m, "setpoint_mode", None)
            state, name = fn() if fn is not None else (None, None)
            names.append(name)
            if state is not None:
                any_known = True
                ok[i] = bool(state)
        if not any_known:
            return None, None
        # A member that cannot say is never armed (ok stays False until it reports True).
        return ok, names

    def _escape_events(self, now_s: float) -> None:
        """Report what the leader reference's escape of local minima did since the last tick
        (a stall, the path it flies, arrival, an unreachable target: then the formation
        holds)."""
        esc = getattr(self.controller, "escape", None)
        if esc is not self._escape:
            self._escape, self._escape_seen = esc, 0
        if esc is None or len(esc.events) == self._escape_seen:
            return
        for ev in esc.events[self._escape_seen:]:
            self.events.append(LoopEvent(now_s, "leader reference", f"escape_{ev.kind}",
                                         ev.detail))
            if self.on_escape is not None:
                self.on_escape(ev.kind, ev.detail)
            if ev.kind == "unreachable":
                self.hold_formation(f"target unreachable: {ev.detail}")
        self._escape_seen = len(esc.events)

    def _filter_events(self, now_s: float, report: Any) -> None:
        """One event per vehicle when the safety filter starts making it brake (it could not
        keep every separation and clearance with the acceleration it has), with the figures."""
        braked = {} if report is None else {e.vehicle: e for e in report.braked}
        names = [m.name for m in self.members]
        for i in sorted(braked):
            last = self._braked_at.get(i)
            self._braked_at[i] = now_s
            if last is not None and now_s - last < FILTER_CLEAR_S:
                continue    # the same episode: braking on and off from tick to tick
            e = braked[i]
            what = (f"{names[e.other]} {e.distance_m:.2f} m away" if e.other is not None
                    else f"obstacle {e.obstacle} {e.distance_m:.2f} m from its surface")
            text = (f"{names[i]} braking: {what}, closing at {e.closing_mps:.2f} m/s, "
                    f"{e.deficit_mps2:.2f} m/s^2 short of what the limit needs")
            self.events.append(LoopEvent(now_s, names[i], "filter_brake", text))
            if self.on_filter is not None:
                self.on_filter(text)

    def hold_formation(self, reason: str) -> None:
        if not self.held:
            self.held = True
            self.controller.hold()
            if self.on_hold is not None:
                self.on_hold(reason)

    def resume_formation(self) -> None:
        self.held = False
        self.controller.resume()

    def tick(self, now_s: float) -> Any:
        pos, vel, age = self.snapshot(now_s)
        stale = self.active & (age > self.stale_after_s)
        for i in np.flatnonzero(stale):
            a = age[i]
            why = ("no telemetry yet" if not np.isfinite(a)
                   else f"telemetry {a:.3f} s old > {self.stale_after_s:g} s")
            self.take_out(int(i), now_s, why, float(a) if np.isfinite(a) else None)
        self.supervise(now_s, pos, vel, age)
        if not self.active.any():
            return None
        # Inactive members' ages may be inf; the controller ignores them but wants finite input.
        use_age = np.where(self.active, age, 0.0)
        sp = self.controller.tick(now_s, pos, vel, use_age, self.active.copy())
        self._escape_events(now_s)
        self._filter_events(now_s, getattr(sp, "barrier", None))
        self.ages.add(age[self.active])
        self.last_setpoints = sp
        sent_pos = np.full((len(self.members), 3), np.nan)
        if self.batch is not None and self.safety_batch is not None:
            self._send_batch(now_s, sp, sent_pos)
        for i, m in enumerate(self.members if self.batch is None or self.safety_batch is None
                              else ()):
            if not (self.active[i] and self.streaming[i]):
                continue
            has_pos, has_vel = FORM_FIELDS[m.setpoint_form]
            p = sp.pos_m[i] if (has_pos and sp.pos_m is not None) else None
            v = sp.vel_mps[i] if (has_vel and sp.vel_mps is not None) else None
            a = sp.accel_mps2[i]
            try:
                if self.safety_fn is not None:
                    p, v, a = self.safety_fn(i, p, v, a)
                _refuse_nan(m.name, p, v, a)
            except SafetyError as exc:
                # Never send it; hold the formation and this vehicle stays where it is.
                self.events.append(LoopEvent(now_s, m.name, "refused", str(exc)))
                self.hold_formation(f"{m.name}: setpoint refused: {exc}")
                continue
            m.send_setpoint_enu(pos_m=p, vel_mps=v, accel_mps2=a)
            if p is not None:
                sent_pos[i] = p
        self.last_sent_pos = sent_pos
        self.last_sent_s = now_s
        if self.recorder is not None:
            self.recorder(now_s, pos, vel, self.active.copy(), sp,
                          sample_s=self.last_sample_s.copy(), age_s=age.copy())
        self.last_age = age
        self.ticks += 1
        return sp

    def _send_batch(self, now_s: float, sp: Any, sent_pos: np.ndarray) -> None:
        """Step 5 and 6 for every member at once (the one-by-one loop below, vectorised)."""
        rows = np.flatnonzero(self.active & self.streaming)
        if not rows.size:
            return
        has_pos, has_vel = FORM_FIELDS[self.members[rows[0]].setpoint_form]
        p = sp.pos_m[rows] if (has_pos and sp.pos_m is not None) else None
        v = sp.vel_mps[rows] if (has_vel and sp.vel_mps is not None) else None
        a = sp.accel_mps2[rows]
        assert self.safety_batch is not None
        p, v, a, refused = self.safety_batch(p, v, a)
        refused = refused | ~np.isfinite(a).all(axis=1)
        for arr in (p, v):
            if arr is not None:
                refused |= ~np.isfinite(arr).all(axis=1)
        for j in np.flatnonzero(refused):
            name = self.members[rows[j]].name
            exc = SafetyError(f"{name}: non-finite setpoint refused")
            self.events.append(LoopEvent(now_s, name, "refused", str(exc)))
            self.hold_formation(f"{name}: setpoint refused: {exc}")
        keep = ~refused
        rows = rows[keep]
        p = None if p is None else p[keep]
        v = None if v is None else v[keep]
        self.batch.send(rows, pos_m=p, vel_mps=v, accel_mps2=a[keep])
        if p is not None:
            sent_pos[rows] = p

    # -- the fixed-rate task ---------------------------------------------------------------

    async def run(self, stop: asyncio.Event | None = None) -> None:
        """Tick until ``stop`` is set or the task is cancelled."""
        stats = self.scheduler.stats
        async for _tk in self.scheduler.ticks():
            if stop is not None and stop.is_set():
                return
            if self._any_newly_stale(self.clock.now_s()):
                # After a stall of this process, datagrams wait in the socket buffer and
                # asyncio reads one per loop iteration: let the readers catch up before
                # calling a vehicle stale (a vehicle that really went silent stays stale).
                for _ in range(20):
                    await asyncio.sleep(0)
            c0 = time.perf_counter()
            try:
                self.tick(self.clock.now_s())
            except GcsError as exc:
                # Nothing is sent this tick. The formation holds; the loop goes on so that the
                # other vehicles keep their stream (PX4 leaves OFFBOARD after 1 s without one).
                self.tick_errors += 1
                now = self.clock.now_s()
                if self.tick_errors <= 10 or self.tick_errors % 100 == 0:
                    self.events.append(LoopEvent(now, "*", "tick_error", str(exc)))
                self.hold_formation(f"tick failed: {exc}")
            stats.record_busy((time.perf_counter() - c0) * self.clock.speedup)
            # Let readers run even when a tick overran (sleep_until returns at once then).
            await asyncio.sleep(0)

    def _any_newly_stale(self, now_s: float) -> bool:
        if self.batch is not None:
            stamp = self.batch.stamps()
            with np.errstate(invalid="ignore"):
                late = ~(now_s - self.clock.from_monotonic(stamp) + self.batch.latency_s
                         <= self.stale_after_s)
            return bool((self.active & late).any())
        for i, m in enumerate(self.members):
            if not self.active[i]:
                continue
            st = m.latest_state()
            if st is None or (now_s - self.clock.from_monotonic(st.stamp_mono)
                              + getattr(m, "latency_s", 0.0)) > self.stale_after_s:
                return True
        return False

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = dict(self.scheduler.stats.summary())
        out.update(self.ages.summary())
        out["stale_events"] = [e.__dict__ for e in self.events if e.kind == "stale"]
        out["refused_setpoints"] = sum(1 for e in self.events if e.kind == "refused")
        out["safety_events"] = [e.__dict__ for e in self.events
                                if e.kind not in ("stale", "refused", "tick_error",
                                                  "filter_brake")
                                and not e.kind.startswith("escape_")]
        out["filter_events"] = [e.__dict__ for e in self.events if e.kind == "filter_brake"]
        out["escape_events"] = [e.__dict__ for e in self.events
                                if e.kind.startswith("escape_")]
        out["tick_errors"] = self.tick_errors
        return out


#: A vehicle the safety filter has not made brake for this long (station s) starts a new
#: braking episode, with its own event.
FILTER_CLEAR_S = 1.0


def _refuse_nan(name: str, *arrays: np.ndarray | None) -> None:
    for a in arrays:
        if a is not None and not np.isfinite(np.asarray(a, dtype=float)).all():
            raise SafetyError(f"{name}: non-finite setpoint refused")


__all__ = ["FORM_FIELDS", "AgeStats", "FormationLoop", "LoopEvent", "LoopMember", "MemberState",
           "SetpointForm"]

"""The station: links, vehicles, the common frame, the formation loop and the operator's steps.

``Station`` is an async context manager. On enter it opens one ``Link`` per distinct URL,
one ``Vehicle`` per configured vehicle (the whole set in one ``asyncio.TaskGroup`` owned by an
``AsyncExitStack``), waits until every vehicle is heard and placed in the common frame (a live
status table meanwhile; a vehicle not heard within ``station.connect_timeout_s`` raises a
``VehicleTimeout`` naming it), and builds the ``FormationController``. The formation loop task
starts with ``start()`` and runs until ``land()``/``abort()`` or exit.

Operator steps (``arm``, ``takeoff``, ``start``, ``stop``, ``land``, ``rtl``, ``abort``) each
return one :class:`Result` per vehicle; a refusal carries its reason (``str`` of the
``CommandRejected`` / ``CommandTimeout``). They are what both ``fly`` (in sequence) and ``run``
(on request over the control socket) call. The per-autopilot sequencing lives in
``mission.py``; this module owns the state.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import sys
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from gcs_formation.config import FlightConfig
from gcs_formation.errors import GcsError, SafetyError, VehicleError, VehicleTimeout
from gcs_formation.station.clock import StationClock
from gcs_formation.station.fleet import Member
from gcs_formation.station.flightlog import FlightLog
from gcs_formation.station.loop import FormationLoop
from gcs_formation.station.policy import GCS_HEARTBEAT_HZ, OperatorWatch
from gcs_formation.station.settings import (  # noqa: F401  (their historical home)
    build_supervisor,
    check_fleet,
    fleet_autopilots,
    flight_config,
    loop_profile,
    loop_settings,
    richest_form,
    setpoint_forms,
    shifted_law,
    station_settings,
)
from gcs_formation.station.signing import signing_keys
from gcs_formation.station.status import LiveTable


@dataclass
class Result:
    """One vehicle's outcome of an operator step."""

    vehicle: str
    ok: bool
    detail: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"vehicle": self.vehicle, "ok": self.ok, "detail": self.detail}


def results_ok(results: Sequence[Result]) -> bool:
    return all(r.ok for r in results)


#: Retries of every command the station sends (0.5 s each; see ``_open``).
COMMAND_RETRIES = 8

DEFAULT_START_ALT_M = 5.0
"""Start altitude: how far above the ground the scenario is flown (see ``scenario_shift``)."""


def scenario_shift(start_alt_m: float) -> np.ndarray:
    """The ENU vector the whole scenario is moved by for flight: ``(0, 0, start_alt_m)``.

    The paper's scenario starts on the ground (z = 0). Vehicles, leader reference, target and
    obstacles all move up by the same vector, so the relative geometry — and every metric —
    is unchanged (the law is translation invariant); the report shifts back down.
    """
    return np.array([0.0, 0.0, float(start_alt_m)])


class Station:
    """See the module docstring. Not re-entrant.

    ``config``: the validated flight file. ``clock``: the station clock (speedup for the
    emulator). ``start_alt_m``: the start altitude. ``out``: where the live table and the
    progress lines go (stderr by default). ``tlog``: write every MAVLink frame in and out, the
    events and the formation's reference to this ``.tlog`` (``gcs_formation.station.tlog``).
    """

    def __init__(self, config: FlightConfig, *, clock: StationClock | None = None,
                 start_alt_m: float = DEFAULT_START_ALT_M, out: TextIO | None = None,
                 live_table: bool = True, tlog: str | Path | None = None,
                 fast_path: bool = True):
        self.config = config
        #: The loop reads and sends for every vehicle at once (``fleet.FleetBatch``); False:
        #: one vehicle at a time through ``Member`` (the reference the batch is tested
        #: against). The setpoints are the same either way.
        self.fast_path = bool(fast_path)
        self.batch: Any = None
        self.clock = clock or StationClock()
        self.start_alt_m = float(start_alt_m)
        self.shift_m = scenario_shift(start_alt_m)
        self.out = out if out is not None else sys.stderr
        self.live_table = live_table
        self.names = config.names
        self.members: list[Member] = []
        self.links: dict[str, Any] = {}
        self.state = "idle"
        self.loop: FormationLoop | None = None
        self.controller: Any = None
        self.log = FlightLog(self.names, shift_m=self.shift_m)
        self.events: list[str] = []
        self.formation_started = asyncio.Event()
        self.lost = asyncio.Event()
        #: Set by the first safety-supervisor event (a breach, or a vehicle out of the formation
        #: for leaving its setpoint mode / not following): ``fly`` then holds and lands.
        self.safety_event = asyncio.Event()
        self.supervisor: Any = None
        #: The operator's heartbeat (control socket), for ``safety.operator_timeout_s``.
        self.operator = OperatorWatch()
        self.safety_land_task: asyncio.Task[Any] | None = None
        self._stack: contextlib.AsyncExitStack | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._loop_task: asyncio.Task[None] | None = None
        self._loop_stop = asyncio.Event()
        self._frame: Any = None
        self.tlog_path = Path(tlog) if tlog is not None else None
        self.tlog: Any = None
        self.keys: list[Any] = []
        self._recorder: Any = None
        self._signing_task: asyncio.Task[None] | None = None
        #: Who hears every event as a dict (``station.state.event_dict``): the MQTT bridge,
        #: a live view. Called synchronously; a sink must not block (queue and return).
        self.event_sinks: list[Callable[[dict[str, Any]], None]] = []

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> Station:
        if self._stack is not None:
            raise RuntimeError("Station is not re-entrant")
        check_fleet(self.config)
        self.keys = signing_keys(self.config)
        self._stack = contextlib.AsyncExitStack()
        try:
            await self._open()
        except BaseException:
            await self._stack.aclose()
            raise
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.stop_loop()
        if self._signing_task is not None:
            self._signing_task.cancel()  # the TaskGroup would wait for it for ever
        if self._stack is not None:
            await self._stack.aclose()

    async def _open(self) -> None:
        from gcs_formation.mavlink import Link, Vehicle

        assert self._stack is not None
        st = self.config.station
        self.state = "connecting"
        tap = None
        if self.tlog_path is not None:
            from gcs_formation.station.tlog import FlightRecorder

            self._recorder = FlightRecorder(self, self.tlog_path)
            self.tlog = await self._stack.enter_async_context(self._recorder.writer)
            self._recorder.write_header()
            print(f"gcs-formation: flight log: {self.tlog_path}", file=self.out, flush=True)
            tap = self.tlog.record
        for v in self.config.vehicles:
            assert v.url is not None
            if v.url not in self.links:
                self.links[v.url] = await self._stack.enter_async_context(
                    Link(v.url, sysid=st.sysid, compid=st.compid, tap=tap,
                         heartbeat_hz=GCS_HEARTBEAT_HZ))
        require = st.signing.mode == "require"
        for v, key in zip(self.config.vehicles, self.keys, strict=True):
            if key is not None:
                assert v.url is not None and v.sysid is not None
                self.links[v.url].set_signing(v.sysid, key, require=require)
        self._tg = await self._stack.enter_async_context(asyncio.TaskGroup())
        if st.signing.mode == "require":
            self._signing_task = self._tg.create_task(self._watch_signing(),
                                                      name="signing watch")
        forms = setpoint_forms(self.config)
        for i, v in enumerate(self.config.vehicles):
            assert v.url is not None and v.sysid is not None
            autopilot = v.autopilot or "px4"
            vehicle = await self._stack.enter_async_context(
                Vehicle(self.links[v.url], v.sysid, name=v.name, compid=v.compid,
                        autopilot=autopilot, telemetry_rate_hz=st.rate_hz))
            # A lossy link (20 % each way) loses a third of the command/ack exchanges: 9
            # attempts fail 1e-4 of the time where the layer's 4 fail 2 %.
            vehicle.commands.retries = max(vehicle.commands.retries, COMMAND_RETRIES)
            self.members.append(Member(i, v.name, vehicle, autopilot, forms[autopilot]))
        await self._wait_connected(st.connect_timeout_s)
        await self._after_connect()

    async def _after_connect(self) -> None:
        """Every member heard from: its mode watch and failsafes, its place in the frame, its
        limits and latency, then the controller (the agent runs the same)."""
        from gcs_formation.station.policy import set_lost_link_failsafes, watch_modes

        # From now on: a mode change shows within 0.1 s, and a lossy link never goes 3 s
        # without a HEARTBEAT (the MAVLink layer's "lost"; 20 % loss at 1 Hz does, often).
        await watch_modes(self, self.members)
        self._place_in_frame()
        await self._read_guidance_limits()
        await set_lost_link_failsafes(self)
        await self._measure_latencies()
        self._build_controller()
        self.state = "connected"

    async def _wait_connected(self, timeout_s: float) -> None:
        """Connect every vehicle at once (HEARTBEAT, streams, EKF origin, first position),
        showing the live status table meanwhile. ``timeout_s`` is real (wall) seconds."""
        table = LiveTable(self.out) if self.live_table else None

        async def one(m: Member) -> None:
            url = self.config.vehicles[m.index].url
            v = m.vehicle
            await v.connect(timeout_s)
            m.state = "streams"
            try:
                await v.wait_for(lambda t: t.local_position is not None, timeout_s,
                                 "LOCAL_POSITION_NED")
                await v.wait_origin(timeout_s)
            except VehicleTimeout as exc:
                raise VehicleTimeout(f"{str(exc).removeprefix(m.name + ': ')} on {url}",
                                     vehicle=m.name) from None
            m.state = "ready"

        tasks = [asyncio.ensure_future(one(m)) for m in self.members]
        try:
            while True:
                if table is not None:
                    table.update(self.status_rows())
                done = [t for t in tasks if t.done()]
                for t in done:
                    if t.exception() is not None:
                        raise t.exception()  # type: ignore[misc]
                if len(done) == len(tasks):
                    break
                await asyncio.wait(tasks, timeout=0.25, return_when=asyncio.FIRST_EXCEPTION)
            if table is not None:
                table.update(self.status_rows())
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            if table is not None:
                table.finish()

    @staticmethod
    def _ready(m: Member) -> bool:
        tel = m.telemetry
        return (tel.status is not None and tel.local_position is not None
                and tel.origin is not None)

    def _place_in_frame(self) -> None:
        """The common frame: the config's origin, else the first vehicle's EKF origin."""
        from gcs_formation.frames import CommonFrame

        origin = self.config.origin or self.members[0].telemetry.origin
        self.frame = CommonFrame(origin)
        for m in self.members:
            m.placement = self.frame.place(m.telemetry.origin)
            m.origin_offset_m = np.asarray(m.placement.offset_m, dtype=float)
            m.state = "connected"

    async def _read_guidance_limits(self) -> None:
        """Each ArduPilot vehicle's WPNAV_ACCEL (its GUIDED shaper's acceleration limit): its
        model is capped below it (``tuning.LOOP_PROFILES``, docs/sitl.md). Read, not assumed:
        a vehicle tuned softer than the default would otherwise be asked for more than it
        follows. A failed read keeps the default, and says so."""
        async def one(m: Member) -> None:
            if m.autopilot != "ardupilot":
                return
            try:
                value = float(await m.vehicle.get_param("WPNAV_ACCEL", timeout_s=1.0,
                                                        retries=2))
            except GcsError as exc:
                self.note(f"{m.name}: WPNAV_ACCEL not read ({exc}); assuming ArduPilot's "
                          "default 250 cm/s^2")
                return
            if not (value > 0 and value < 1e4):
                self.note(f"{m.name}: WPNAV_ACCEL = {value:g} cm/s^2 is not usable; assuming "
                          "ArduPilot's default 250 cm/s^2")
                return
            m.guidance_accel_mps2 = value / 100.0

        await asyncio.gather(*(one(m) for m in self.members))

    async def _measure_latencies(self) -> None:
        """The links' one-way latency (TIMESYNC): a late setpoint is followed late, and a late
        sample is older than its receive time says (docs/station.md, "Latency")."""
        from gcs_formation.station.fleet import measure_latencies

        lat = await measure_latencies(self.members, self.clock.speedup)
        known = [x for x in lat if x is not None]
        missing = [m.name for m, x in zip(self.members, lat, strict=True) if x is None]
        if known:
            self.note("link latency (half the TIMESYNC round trip): " + ", ".join(
                f"{m.name} {1000 * x:.0f} ms" for m, x in zip(self.members, lat, strict=True)
                if x is not None) + (f"; {', '.join(missing)} did not answer" if missing
                                     else ""))

    def _build_controller(self) -> None:
        from gcs_formation.control.controller import FormationController

        cfg = self.config
        self.settings = station_settings(cfg, [m.guidance_accel_mps2 for m in self.members])
        lead = float(np.median([m.latency_s for m in self.members]))
        if lead > 0:
            # The setpoint for t arrives at t + latency: send the model's state that far on.
            self.settings = self.settings.replace(
                setpoint_lead_s=self.settings.setpoint_lead_s + lead)
            self.note(f"setpoints lead by {1000 * lead:.0f} ms (the links' latency)")
        for m in self.members:
            m.setpoint_form = self.settings.setpoint_form
        law = shifted_law(cfg, self.shift_m, self.settings)
        self.controller = FormationController(law, leader_start_m=cfg.leader_start_m
                                              + self.shift_m, settings=self.settings,
                                              seed=cfg.control.seed)
        self.controller.hold()  # the reference waits at the start until `start`
        self.supervisor = build_supervisor(cfg, law)
        period = 1.0 / cfg.station.rate_hz
        recorder = self.log if self._recorder is None else self._recorder.tick
        if self.fast_path:
            from gcs_formation.station.fleet import FleetBatch

            self.batch = FleetBatch(self.members)
        self.loop = FormationLoop(
            self.members, self.controller, clock=self.clock, period_s=period,
            stale_after_s=cfg.station.stale_after_s, safety_fn=self._safety,
            recorder=recorder, on_stale=self._on_stale, on_hold=self._on_hold,
            supervisor=self.supervisor, on_safety=self._on_safety,
            on_escape=self._on_escape, batch=self.batch,
            safety_batch=self._safety_batch if self.batch is not None else None)

    # ------------------------------------------------------------------ safety hooks

    def _safety(self, i: int, p: Any, v: Any, a: Any) -> tuple[Any, Any, Any]:
        from gcs_formation import safety

        cfg = self.config
        safety.refuse_non_finite(f"{self.names[i]} acceleration", a)
        safety.refuse_non_finite(f"{self.names[i]} velocity", v)
        safety.refuse_non_finite(f"{self.names[i]} position", p)
        a = safety.clamp_accel_norm(np.asarray(a)[None, :], cfg.limits.accel_mps2)[0]
        if v is not None and cfg.limits.speed_mps is not None:
            sp = float(np.linalg.norm(v))
            if sp > cfg.limits.speed_mps:
                v = np.asarray(v) * (cfg.limits.speed_mps / sp)
        if p is not None and cfg.geofence is not None:
            p = safety.clip_to_fence(np.asarray(p)[None, :], cfg.geofence)[0]
        return p, v, a

    def _safety_batch(self, p: Any, v: Any, a: np.ndarray
                      ) -> tuple[Any, Any, np.ndarray, np.ndarray]:
        """:meth:`_safety` on (k, 3) arrays: clamped copies and the rows refused (non-finite;
        those rows are left as they came and must not be sent)."""
        from gcs_formation import safety

        cfg = self.config
        refused = ~np.isfinite(a).all(axis=1)
        for arr in (v, p):
            if arr is not None:
                refused |= ~np.isfinite(arr).all(axis=1)
        ok = ~refused
        a = np.array(a, dtype=float)
        a[ok] = safety.clamp_accel_norm(a[ok], cfg.limits.accel_mps2)
        if v is not None and cfg.limits.speed_mps is not None:
            v = np.array(v, dtype=float)
            sp = np.linalg.norm(v, axis=1)
            over = ok & (sp > cfg.limits.speed_mps)
            v[over] *= (cfg.limits.speed_mps / sp[over])[:, None]
        if p is not None and cfg.geofence is not None:
            p = np.array(p, dtype=float)
            p[ok] = safety.clip_to_fence(p[ok], cfg.geofence)
        return p, v, a, refused

    def _on_stale(self, i: int) -> None:
        m = self.members[i]
        m.state = "lost"
        self.note(f"{m.name}: out of the formation (telemetry older than "
                  f"{self.config.station.stale_after_s:g} s); commanding hold",
                  kind="vehicle_lost", vehicle=m.name)
        self.lost.set()
        if self._tg is not None:
            self._tg.create_task(self._quiet(m, "hold", m.vehicle.hold()), name=f"hold {m.name}")

    def _on_safety(self, breach: Any, action: str) -> None:
        """The supervisor's event: log it (names, figures, action) and command the vehicles
        without blocking the loop (the loop itself takes them out and holds the formation)."""
        self.safety_event.set()
        who = ",".join(breach.vehicles)
        safety_kw: dict[str, Any] = {"kind": "safety", "vehicle": who, "breach": breach.kind,
                                     "action": action}
        if action == "land_vehicle":
            m = self.members[breach.indices[0]]
            m.state = "landing"
            self.note(f"safety: {breach.kind}: {breach.text}; out of the formation, landing it",
                      **safety_kw)
            if self._tg is not None:
                self.expect_mode_change(m)
                self._tg.create_task(self._quiet(m, "land", m.vehicle.land()),
                                     name=f"land {m.name}")
            return
        if action == "hold_formation":
            self.note(f"safety: {breach.kind}: {breach.text}; the formation holds", **safety_kw)
            return
        if action == "out":
            m = self.members[breach.indices[0]]
            m.state = "out"
            if breach.kind == "mode":
                # Someone (a pilot, another GCS, its own failsafe) put it in another mode:
                # that mode is in charge now; commanding hold would override it.
                self.note(f"safety: {breach.text}; out of the formation, no longer streamed",
                          **safety_kw)
            else:
                self.note(f"safety: {breach.text}; out of the formation, commanding hold",
                          **safety_kw)
                self._command_hold(m)
            return
        if action == "hold":
            who = ", ".join(breach.vehicles)
            self.note(f"safety: {breach.kind}: {breach.text}; the formation holds, {who} out "
                      "of it, commanding hold", **safety_kw)
            for i in breach.indices:
                m = self.members[i]
                if self.loop is None or self.loop.active[i]:
                    m.state = "held"
                    self._command_hold(m)
        elif action == "land":
            self.note(f"safety: {breach.kind}: {breach.text}; landing every vehicle",
                      **safety_kw)
            self._land_all()
        else:
            self.note(f"safety: {breach.kind}: {breach.text}; no action (safety.action none)",
                      **safety_kw)

    def watch_operator(self) -> None:
        """Watch the operator's heartbeat (``run``: the control socket carries it) when
        ``safety.operator_timeout_s`` is set."""
        if self.config.safety.operator_timeout_s is not None and self.loop is not None:
            self.loop.operator_age = lambda: self.operator.age_s(self.clock.now_s())

    def _command_hold(self, m: Member) -> None:
        if self._tg is not None:
            self.expect_mode_change(m)
            self._tg.create_task(self._quiet(m, "hold", m.vehicle.hold()), name=f"hold {m.name}")

    def _land_all(self) -> None:
        if self.safety_land_task is not None or self._tg is None:
            return
        from gcs_formation.station import mission

        async def land_all() -> None:
            try:
                await mission.land(self)
            except GcsError as exc:
                self.note(f"safety: landing failed: {exc}")

        self.safety_land_task = self._tg.create_task(land_all(), name="safety land")

    def expect_mode_change(self, m: Member) -> None:
        """Call before the station changes ``m``'s mode itself: not a safety breach."""
        if self.loop is not None:
            self.loop.expect_mode_change(m.index)

    def safety_summary(self) -> dict[str, Any]:
        """The report's ``safety`` key: the supervisor's settings and every event."""
        cfg = self.config.safety
        sup = self.supervisor
        return {"action": cfg.action, "second_action": cfg.second_action,
                "debounce_s": cfg.debounce_s, "clear_s": cfg.clear_s,
                "speed_margin": cfg.speed_margin,
                "speed_bound_mps": sup.speed_bound_mps if sup is not None else None,
                "formation_error_max_m": cfg.formation_error_max_m,
                "tracking_error_max_m": cfg.tracking_error_max_m,
                "tracking_timeout_s": cfg.tracking_timeout_s,
                "incidents": sup.incidents if sup is not None else 0,
                "events": [b.as_dict() for b in sup.history] if sup is not None else []}

    def _on_escape(self, kind: str, detail: str) -> None:
        self.note(f"leader reference: {detail}")

    def _on_hold(self, reason: str) -> None:
        self.note(f"formation holding: {reason}", kind="formation_hold")
        if self.state == "formation":
            self.state = "holding"

    async def _quiet(self, m: Member, what: str, aw: Awaitable[Any]) -> None:
        try:
            await asyncio.wait_for(aw, timeout=self.clock.to_wall_s(5.0) + 5.0)
        except (GcsError, TimeoutError) as exc:
            self.note(f"{m.name}: {what} failed: {exc}", kind="refused", vehicle=m.name)

    def note(self, text: str, *, kind: str = "note", vehicle: str | None = None,
             **data: Any) -> None:
        """A progress line for the operator (and the report's event list), also handed to
        every event sink with its ``kind`` (``note``, ``mode``, ``armed``, ``vehicle_text``,
        ``vehicle_lost``,
        ``safety``, ``formation_hold``, ``refused``, ``command``, ``retarget``, ``reshape``,
        ``landing``, ``broker``: docs/mqtt.md#events)."""
        now = self.clock.now_s()
        self.events.append(f"t={now:.2f}s {text}")
        if self.tlog is not None:
            self.tlog.event(text)
        print(f"gcs-formation: {text}", file=self.out, flush=True)
        if self.event_sinks:
            import time as _time

            ev: dict[str, Any] = {"t_s": now, "t_unix_s": _time.time(), "kind": kind,
                                  "vehicle": vehicle, "text": text}
            if data:
                ev["data"] = data
            for sink in list(self.event_sinks):
                try:
                    sink(ev)
                except Exception as exc:  # a consumer's bug must not stop the station
                    print(f"gcs-formation: event sink failed: {type(exc).__name__}: {exc}",
                          file=self.out, flush=True)

    def event(self, kind: str, text: str, *, vehicle: str | None = None, **data: Any) -> None:
        """A note of a given kind (see :meth:`note`)."""
        self.note(text, kind=kind, vehicle=vehicle, **data)

    # ------------------------------------------------------------------ signing

    def signing_rejected(self) -> dict[str, dict[str, int]]:
        """Per vehicle: telemetry dropped by the signing check, per reason (require mode)."""
        from gcs_formation.station.signing import rejected

        return rejected(self)

    async def _watch_signing(self) -> None:
        from gcs_formation.station.signing import watch

        await watch(self)

    # ------------------------------------------------------------------ the loop task

    def start_loop(self) -> None:
        if self._loop_task is not None and not self._loop_task.done():
            return
        assert self._tg is not None and self.loop is not None
        self._loop_stop = asyncio.Event()
        self._loop_task = self._tg.create_task(self.loop.run(self._loop_stop),
                                               name="formation loop")

    async def stop_loop(self) -> None:
        if self._loop_task is None:
            return
        self._loop_stop.set()
        self._loop_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._loop_task
        self._loop_task = None

    @property
    def loop_running(self) -> bool:
        return self._loop_task is not None and not self._loop_task.done()

    # ------------------------------------------------------------------ helpers for steps

    def select(self, vehicle: str | None) -> list[Member]:
        if vehicle is None:
            return list(self.members)
        for m in self.members:
            if m.name == vehicle:
                return [m]
        raise GcsError(f"no vehicle named {vehicle!r} (vehicles: {', '.join(self.names)})")

    async def each(self, members: Sequence[Member],
                   fn: Callable[[Member], Awaitable[str | None]]) -> list[Result]:
        """Run ``fn`` on every member at once; a ``GcsError`` becomes that member's refusal."""
        async def one(m: Member) -> Result:
            try:
                detail = await fn(m)
                return Result(m.name, True, detail or "")
            except GcsError as exc:
                text = str(exc)
                prefix = f"{m.name}: "
                return Result(m.name, False, text[len(prefix):] if text.startswith(prefix)
                              else text)
        return list(await asyncio.gather(*(one(m) for m in members)))

    def slots_m(self) -> np.ndarray:
        """(n, 3) where every vehicle should be now: leader reference + offsets (flight frame)."""
        xd = self.controller_leader_pos()
        return xd + self.offsets_m()

    def offsets_m(self) -> np.ndarray:
        """(n, 3) the formation offsets in use now (the file's, or an operator's reshape)."""
        if self.controller is not None:
            return np.asarray(self.controller.offsets_m, dtype=float)
        return np.asarray(self.config.offsets_m, dtype=float)

    def target_m(self) -> np.ndarray:
        """(3,) the leader reference's target now, flight frame (the file's, or a retarget)."""
        if self.controller is not None:
            return np.asarray(self.controller.law.target_m, dtype=float)
        return self.config.leader_target_m + self.shift_m

    def controller_leader_pos(self) -> np.ndarray:
        sp = self.loop.last_setpoints if self.loop is not None else None
        if sp is not None:
            return np.asarray(sp.leader_pos_m, dtype=float)
        return self.config.leader_start_m + self.shift_m

    def positions_m(self) -> np.ndarray:
        """(n, 3) latest common-frame positions (NaN where unknown)."""
        out = np.full((len(self.members), 3), np.nan)
        for i, m in enumerate(self.members):
            s = m.latest_state()
            if s is not None:
                out[i] = s.pos_m
        return out

    def age_s(self, m: Member) -> float | None:
        lp = m.telemetry.local_position
        if lp is None:
            return None
        return self.clock.now_s() - self.clock.from_monotonic(lp.received_s)

    async def wait_for(self, what: str, cond: Callable[[], bool], timeout_s: float,
                       members: Sequence[Member] | None = None) -> None:
        """Poll ``cond`` every 50 ms (station time) until true or ``timeout_s`` station s."""
        deadline = self.clock.now_s() + timeout_s
        while not cond():
            if self.clock.now_s() > deadline:
                who = ", ".join(m.name for m in members) if members else "the fleet"
                raise VehicleTimeout(f"{what}: not done after {timeout_s:g} s",
                                     vehicle=who)
            await self.clock.sleep(0.05)

    # ------------------------------------------------------------------ status

    def status_rows(self) -> list[dict[str, Any]]:
        rows = []
        for i, m in enumerate(self.members):
            tel = m.telemetry
            age = self.age_s(m)
            hb_age = (None if tel.status is None else
                      self.clock.now_s() - self.clock.from_monotonic(tel.status.received_s))
            link = ("waiting" if tel.status is None else
                    "lost" if hb_age is not None and hb_age > 3.0 else "ok")
            gps = None
            if tel.health is not None and tel.health.gps_ok is not None:
                gps = "ok" if tel.health.gps_ok else "bad"
            ekf = "origin" if tel.origin is not None else ("no-origin" if tel.status else None)
            batt = tel.battery.remaining_pct if tel.battery is not None else None
            active = bool(self.loop.active[i]) if self.loop is not None else None
            row = {"vehicle": m.name, "link": link, "mode": tel.mode, "armed": tel.armed,
                   "gps": gps, "ekf": ekf, "battery": batt, "age_s": age,
                   "in_formation": active, "state": m.state,
                   "landed": tel.landed.state if tel.landed is not None else None}
            if self.config.station.signing.mode == "require":
                v = self.config.vehicles[m.index]
                lk = self.links.get(v.url)
                row["signing_rejected"] = (sum(lk.signing_rejected(v.sysid).values())
                                           if lk is not None else 0)
            rows.append(row)
        return rows

    def status(self) -> dict[str, Any]:
        out: dict[str, Any] = {"state": self.state, "vehicles": self.status_rows(),
                               "events": self.events[-20:]}
        if self.loop is not None and self.loop_running:
            out["loop"] = self.loop.scheduler.stats.summary()
        return out

    def link_stats(self) -> dict[str, Any]:
        """Packets received / lost / dropped per link, for the report."""
        out = {}
        for url, link in self.links.items():
            s = link.stats()
            out[url] = dataclasses.asdict(s) if dataclasses.is_dataclass(s) else dict(s)
        return out


__all__ = ["DEFAULT_START_ALT_M", "Result", "SafetyError", "Station", "VehicleError",
           "check_fleet", "results_ok", "scenario_shift", "signing_keys"]

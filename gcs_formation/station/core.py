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
``mission.py`` and ``landing.py``, the connection steps in ``connect.py``, the answer to a
safety event in ``gcs_formation.safety.policy``; this module owns the state.
"""

from __future__ import annotations

import asyncio
import contextlib
import sys
from collections.abc import Awaitable, Callable, Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from gcs_formation.config import FlightConfig
from gcs_formation.errors import GcsError, SafetyError, VehicleError, VehicleTimeout
from gcs_formation.flightlog.trajectories import FlightLog
from gcs_formation.safety.policy import OperatorWatch
from gcs_formation.station import connect
from gcs_formation.station.clock import StationClock
from gcs_formation.station.connect import COMMAND_RETRIES
from gcs_formation.station.fleet import Member, Result, results_ok
from gcs_formation.station.loop import FormationLoop
from gcs_formation.station.settings import (  # noqa: F401  (their historical home)
    DEFAULT_START_ALT_M,
    build_supervisor,
    check_fleet,
    fleet_autopilots,
    flight_config,
    loop_profile,
    loop_settings,
    richest_form,
    scenario_shift,
    setpoint_forms,
    shifted_law,
    signing_keys,
    signing_rejected,
    station_settings,
    watch_signing,
)
from gcs_formation.station.status import LiveTable, link_stats, status_rows


class Station:
    """See the module docstring. Not re-entrant.

    ``config``: the validated flight file. ``clock``: the station clock (speedup for the
    emulator). ``start_alt_m``: the start altitude. ``out``: where the live table and the
    progress lines go (stderr by default). ``tlog``: write every MAVLink frame in and out, the
    events and the formation's reference to this ``.tlog`` (``gcs_formation.flightlog.tlog``).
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
        #: The slot assignment chosen at the formation's start (``station.assembly``;
        #: ``control.assign.Assembly``), None before.
        self.assembly: Any = None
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
        assert self._stack is not None
        st = self.config.station
        self.state = "connecting"
        tap = None
        if self.tlog_path is not None:
            from gcs_formation.flightlog.tlog import FlightRecorder

            self._recorder = FlightRecorder(self, self.tlog_path)
            self.tlog = await self._stack.enter_async_context(self._recorder.writer)
            self._recorder.write_header()
            print(f"gcs-formation: flight log: {self.tlog_path}", file=self.out, flush=True)
            tap = self.tlog.record
        self.links.update(await connect.open_links(self._stack, self.config, self.keys, tap=tap))
        self._tg = await self._stack.enter_async_context(asyncio.TaskGroup())
        if st.signing.mode == "require":
            self._signing_task = self._tg.create_task(self._watch_signing(),
                                                      name="signing watch")
        self.members += await connect.open_vehicles(self._stack, self.config, self.links,
                                                    setpoint_forms(self.config))
        await self._wait_connected(st.connect_timeout_s)
        await self._after_connect()

    async def _after_connect(self) -> None:
        """Every member heard from: its mode watch and failsafes, its place in the frame, its
        limits and latency, then the controller (the agent runs the same)."""
        from gcs_formation.safety.policy import set_lost_link_failsafes, watch_modes

        # From now on: a mode change shows within 0.1 s, and a lossy link never goes 3 s
        # without a HEARTBEAT (the MAVLink layer's "lost"; 20 % loss at 1 Hz does, often).
        await watch_modes(self, self.members)
        self.frame = connect.place_in_frame(self.members, self.config.origin)
        await connect.read_guidance_limits(self.members, self.note)
        await set_lost_link_failsafes(self)
        await connect.read_latencies(self.members, self.clock.speedup, self.note)
        self._build_controller()
        self.state = "connected"

    async def _wait_connected(self, timeout_s: float) -> None:
        """Connect every vehicle at once, the live status table meanwhile (``connect``);
        ``timeout_s`` is real (wall) seconds."""
        await connect.wait_connected(
            self.members, [v.url for v in self.config.vehicles], timeout_s,
            table=LiveTable(self.out) if self.live_table else None, rows=self.status_rows)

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
            on_filter=lambda text: self.note(f"safety filter: {text}", kind="filter_brake"),
            safety_batch=self._safety_batch if self.batch is not None else None)

    # ------------------------------------------------------------------ safety hooks

    def _safety(self, i: int, p: Any, v: Any, a: Any) -> tuple[Any, Any, Any]:
        """One vehicle's setpoint through the safety clamps (``safety.limit_setpoint``)."""
        from gcs_formation import safety

        return safety.limit_setpoint(self.names[i], p, v, a, limits=self.config.limits,
                                     fence=self.config.geofence)

    def _safety_batch(self, p: Any, v: Any, a: np.ndarray
                      ) -> tuple[Any, Any, np.ndarray, np.ndarray]:
        """:meth:`_safety` on (k, 3) arrays: clamped copies and the rows refused (non-finite;
        those rows are left as they came and must not be sent)."""
        from gcs_formation import safety

        return safety.limit_setpoints(p, v, a, limits=self.config.limits,
                                      fence=self.config.geofence)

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
        """The supervisor's event: logged and answered by ``safety.policy.respond``, without
        blocking the loop (the loop itself takes the vehicles out and holds the formation)."""
        from gcs_formation.safety.policy import respond

        respond(self, breach, action)

    def watch_operator(self) -> None:
        """Watch the operator's heartbeat (``run``: the control socket carries it) when
        ``safety.operator_timeout_s`` is set."""
        if self.config.safety.operator_timeout_s is not None and self.loop is not None:
            self.loop.operator_age = lambda: self.operator.age_s(self.clock.now_s())

    def command_hold(self, m: Member) -> None:
        """Command ``m`` to hold, in the background (a failure is a progress line)."""
        if self._tg is not None:
            self.expect_mode_change(m)
            self._tg.create_task(self._quiet(m, "hold", m.vehicle.hold()), name=f"hold {m.name}")

    def command_land(self, m: Member) -> None:
        """Command ``m`` to land, in the background (a failure is a progress line)."""
        if self._tg is not None:
            self.expect_mode_change(m)
            self._tg.create_task(self._quiet(m, "land", m.vehicle.land()), name=f"land {m.name}")

    def land_all(self) -> None:
        """Land every vehicle in the background (the supervisor's ``land``), once."""
        if self.safety_land_task is not None or self._tg is None:
            return
        async def land_all() -> None:
            try:
                await self.leave(None, "land")
            except GcsError as exc:
                self.note(f"safety: landing failed: {exc}")

        self.safety_land_task = self._tg.create_task(land_all(), name="safety land")

    def expect_mode_change(self, m: Member) -> None:
        """Call before the station changes ``m``'s mode itself: not a safety breach."""
        if self.loop is not None:
            self.loop.expect_mode_change(m.index)

    def safety_summary(self) -> dict[str, Any]:
        """The report's ``safety`` key: the supervisor's settings and every event."""
        from gcs_formation.safety.supervisor import safety_summary

        return safety_summary(self.config.safety, self.supervisor)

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
        ``vehicle_lost``, ``safety``, ``formation_hold``, ``filter_brake``, ``refused``,
        ``command``, ``retarget``, ``reshape``, ``assignment``,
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
        return signing_rejected(self)

    async def _watch_signing(self) -> None:
        await watch_signing(self)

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

    async def leave(self, vehicle: str | None, what: str) -> list[Result]:
        """``land`` or ``rtl`` (``what``) the selected vehicles: the mode command first, then
        each leaves the formation and stops receiving setpoints (stopping the stream first
        would trigger PX4's offboard-loss failsafe); the mission's ``land``/``rtl`` steps and
        the supervisor's ``land`` both come here."""
        members = self.select(vehicle)
        loop = self.loop

        async def one(m: Member) -> str:
            self.expect_mode_change(m)
            try:
                await (m.vehicle.land() if what == "land" else m.vehicle.rtl())
            except GcsError:
                if loop is not None and loop.supervisor is not None:
                    loop.supervisor.mode_change_done(m.index)   # still ours: watch it again
                raise
            # Only once the vehicle is out of OFFBOARD/GUIDED may its stream stop.
            if loop is not None:
                loop.streaming[m.index] = False
                loop.active[m.index] = False
            m.state = "landing" if what == "land" else "returning"
            return "landing" if what == "land" else "returning to launch"
        results = await self.each(members, one)
        if loop is not None and not loop.active.any():
            await self.stop_loop()
        elif loop is not None and self.loop_running and any(r.ok for r in results):
            loop.hold_formation(f"{what}: {', '.join(r.vehicle for r in results if r.ok)}")
        if all(m.state in ("landing", "returning", "landed") for m in self.members):
            self.state = "landing"
        return results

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
        """One row per vehicle for the status table (``status.status_rows``)."""
        return status_rows(self.members, config=self.config, clock=self.clock, loop=self.loop,
                           links=self.links, age_s=self.age_s)

    def status(self) -> dict[str, Any]:
        out: dict[str, Any] = {"state": self.state, "vehicles": self.status_rows(),
                               "events": self.events[-20:]}
        if self.loop is not None and self.loop_running:
            out["loop"] = self.loop.scheduler.stats.summary()
        return out

    def link_stats(self) -> dict[str, Any]:
        """Packets received / lost / dropped per link, for the report."""
        return link_stats(self.links)


__all__ = ["COMMAND_RETRIES", "DEFAULT_START_ALT_M", "Result", "SafetyError", "Station",
           "VehicleError", "check_fleet", "results_ok", "scenario_shift", "signing_keys"]

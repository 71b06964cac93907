"""One vehicle's formation loop: the distributed mode's agent (docs/distributed.md).

``AgentStation`` is a ``Station`` that opens the MAVLink link of *one* vehicle of the flight
file and sees the others as :class:`RemoteMember` s: the states their own agents publish on the
broker (``<root>/agent/<name>/nav``, stamped with the time of the sample). Its
``FormationLoop`` runs over the whole fleet as this agent sees it, so a neighbour whose state
goes stale is taken out of the formation and the formation holds exactly as the station does
with a stale vehicle, and the same safety supervisor checks the own vehicle against every
neighbour it hears (separation) and against the obstacles and its speed. The mission steps
(``station.mission``) run unchanged on the one own member; operator commands arrive signed on
the flight's command topics (``agent.bridge``).

Coordination without a centre, each piece one message field:

* the **reference agent** (``reference_from``) integrates the leader reference and publishes
  it in its nav; the others follow it (``agent_control``);
* an agent that starts holding (a stale neighbour, a safety breach, the operator's ``stop``)
  counts up ``hold_seq``; the reference agent, hearing a neighbour's count go up, holds the
  reference, so the whole formation brakes as one; a follower seeing the published reference
  become held holds too (not counted: no echo);
* an agent leaving the formation (land, RTL) says ``in_formation: false``; the others take it
  out (it does not come back by itself; the operator's ``start`` re-admits every neighbour
  that is fresh and flying in formation again).
"""

from __future__ import annotations

import json
import math
import time
from typing import Any

import numpy as np

from gcs_formation.agent.control import AgentController, Sample
from gcs_formation.errors import GcsError
from gcs_formation.operator.commands import Operator
from gcs_formation.safety.policy import GCS_HEARTBEAT_HZ
from gcs_formation.station.core import COMMAND_RETRIES, Station
from gcs_formation.station.fleet import Member
from gcs_formation.station.loop import FormationLoop, MemberState
from gcs_formation.station.settings import (
    build_supervisor,
    setpoint_forms,
    shifted_law,
    station_settings,
)
from gcs_formation.station.state import SCHEMA_PREFIX

#: States in which an agent flies in the formation (its nav says ``in_formation: true``).
FLYING = ("assembling", "formation", "holding")


def default_reference(config: Any) -> str:
    """The vehicle whose agent publishes the leader reference: the one with a zero offset
    (the paper's "leader"), else the first."""
    for v in config.vehicles:
        if float(np.linalg.norm(v.offset_m)) == 0.0:
            return str(v.name)
    return str(config.vehicles[0].name)


def _vec(a: Any) -> list[float] | None:
    if a is None:
        return None
    arr = np.asarray(a, dtype=float).reshape(-1)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        return None
    return [round(float(x), 5) for x in arr]


def _arr(x: Any, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"{what}: expected 3 finite numbers")
    return a


class RemoteMember:
    """A neighbour as a loop member: what its agent last published; nothing is ever sent to it
    (the loop never streams to it)."""

    setpoint_form = "accel"

    def __init__(self, index: int, name: str):
        self.index = index
        self.name = name
        self.latency_s = 0.0
        self._state: MemberState | None = None
        self.law: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None = None  # mono
        self.ref: tuple[np.ndarray, np.ndarray, np.ndarray, float, bool] | None = None
        self.in_formation = False
        self.hold_seq: int | None = None
        self.pending_hold_seq = 0
        self.hold_reason = ""
        self.state = "unknown"
        self.armed: bool | None = None
        self.landed: str | None = None
        self.received = 0
        self.malformed = 0
        self.last_error = ""

    def latest_state(self) -> MemberState | None:
        return self._state

    def send_setpoint_enu(self, *, pos_m: Any, vel_mps: Any, accel_mps2: Any) -> None:
        raise GcsError(f"{self.name}: a neighbour's setpoints are its own agent's")

    def update(self, msg: dict[str, Any], now_mono: float, now_unix: float) -> None:
        """Take one nav message (raises ``ValueError``/``KeyError``/``TypeError`` on a bad one;
        nothing of it is kept then). Stamps move from the sender's wall clock to this
        process's monotonic clock: agents on several machines need synchronised clocks."""
        def mono(t_unix: Any) -> float:
            t = float(t_unix)
            if not math.isfinite(t):
                raise ValueError("non-finite time")
            return now_mono - (now_unix - t)

        meas = msg.get("meas")
        state = None
        if meas is not None:
            state = MemberState(pos_m=_arr(meas["pos_enu_m"], "meas.pos_enu_m"),
                                vel_mps=_arr(meas["vel_enu_mps"], "meas.vel_enu_mps"),
                                stamp_mono=mono(meas["t_unix_s"]))
            lat = float(meas.get("latency_s") or 0.0)
            self.latency_s = lat if math.isfinite(lat) and lat >= 0 else 0.0
        law = msg.get("law")
        law_t = None
        if law is not None:
            law_t = (_arr(law["pos_enu_m"], "law.pos_enu_m"),
                     _arr(law["vel_enu_mps"], "law.vel_enu_mps"),
                     _arr(law["accel_enu_mps2"], "law.accel_enu_mps2"), mono(law["t_unix_s"]))
        ref = msg.get("ref")
        ref_t = None
        if ref is not None:
            ref_t = (_arr(ref["pos_enu_m"], "ref.pos_enu_m"),
                     _arr(ref["vel_enu_mps"], "ref.vel_enu_mps"),
                     _arr(ref["accel_enu_mps2"], "ref.accel_enu_mps2"), mono(ref["t_unix_s"]),
                     bool(ref.get("held")))
        hold_seq = int(msg.get("hold_seq") or 0)
        # All checked: keep it.
        if state is not None:
            self._state = state
        self.law = law_t
        if ref_t is not None:
            self.ref = ref_t
        self.in_formation = bool(msg.get("in_formation"))
        self.hold_reason = str(msg.get("hold_reason") or "")
        self.state = str(msg.get("state") or "unknown")
        self.armed = msg.get("armed")
        self.landed = msg.get("landed")
        self.pending_hold_seq = hold_seq
        self.received += 1


class AgentStation(Station):
    """A ``Station`` for the one vehicle ``vehicle`` of ``config`` (see the module docstring).

    ``reference_from``: the vehicle whose agent publishes the leader reference (default:
    :func:`default_reference`). The flight file must give ``origin:`` (every agent places its
    vehicle in the same common frame without seeing the others' EKF origins).
    """

    def __init__(self, config: Any, vehicle: str, *, reference_from: str | None = None,
                 neighbours: str = "all", **kw: Any):
        names = list(config.names)
        if vehicle not in names:
            raise GcsError(f"{config.source}: no vehicle named {vehicle!r} (vehicles: "
                           f"{', '.join(names)})")
        ref = reference_from or default_reference(config)
        if ref not in names:
            raise GcsError(f"--reference-from {ref!r}: no such vehicle in {config.source} "
                           f"(vehicles: {', '.join(names)})")
        if config.origin is None:
            raise GcsError(f"{config.source}: origin: required by `agent` (every agent must "
                           "place its vehicle in the same common frame; give the formation "
                           "origin as lat_deg, lon_deg, alt_m)")
        super().__init__(config, **kw)
        self.own = names.index(vehicle)
        self.vehicle_name = vehicle
        self.reference_index = names.index(ref)
        self.is_reference = self.own == self.reference_index
        self.remotes: list[RemoteMember | None] = [
            None if i == self.own else RemoteMember(i, n) for i, n in enumerate(names)]
        self.by_name = {r.name: r for r in self.remotes if r is not None}
        if neighbours not in ("all", "topology"):
            raise GcsError(f"--neighbours: expected all or topology (got {neighbours!r})")
        #: Whom this agent hears: ``all`` (default; the repulsion and the separation check see
        #: every vehicle) or ``topology`` (its row of the adjacency, and the reference agent).
        adj = np.asarray(config.adjacency, dtype=float)
        self.sensed = [i for i in range(len(names)) if i != self.own and (
            neighbours == "all" or adj[self.own, i] > 0 or i == self.reference_index)]
        self.hold_seq = 0
        self.hold_reason = ""
        self.nav_seq = 0
        self.nav_wake: Any = None
        self.lost_since: float | None = None
        self._ref_was_fresh = False
        self._ref_was_held = False
        self._mirroring = False
        self._tick_s: float | None = None
        # Station time 0 as wall time: the nav stamps (wall) and the merged report need it.
        self.unix_at_zero = time.time() - self.clock.now_s() / self.clock.speedup

    # ------------------------------------------------------------------ connecting

    async def _open(self) -> None:
        import asyncio

        from gcs_formation.mavlink import Link, Vehicle

        assert self._stack is not None
        st = self.config.station
        v = self.config.vehicles[self.own]
        assert v.url is not None and v.sysid is not None
        self.state = "connecting"
        self.nav_wake = asyncio.Event()
        link = await self._stack.enter_async_context(
            Link(v.url, sysid=st.sysid, compid=st.compid, heartbeat_hz=GCS_HEARTBEAT_HZ))
        self.links[v.url] = link
        key = self.keys[self.own]
        if key is not None:
            link.set_signing(v.sysid, key, require=st.signing.mode == "require")
        self._tg = await self._stack.enter_async_context(asyncio.TaskGroup())
        autopilot = v.autopilot or "px4"
        vehicle = await self._stack.enter_async_context(
            Vehicle(link, v.sysid, name=v.name, compid=v.compid, autopilot=autopilot,
                    telemetry_rate_hz=st.rate_hz))
        vehicle.commands.retries = max(vehicle.commands.retries, COMMAND_RETRIES)
        self.members.append(Member(self.own, v.name, vehicle, autopilot,
                                   setpoint_forms(self.config)[autopilot]))
        await self._wait_connected(st.connect_timeout_s)
        await self._after_connect()

    @property
    def me(self) -> Member:
        return self.members[0]

    def _build_controller(self) -> None:
        cfg = self.config
        n = len(self.names)
        guidance: list[float | None] = [None] * n
        guidance[self.own] = self.me.guidance_accel_mps2
        self.settings = station_settings(cfg, guidance)
        lead = self.me.latency_s
        if lead > 0:
            self.settings = self.settings.replace(
                setpoint_lead_s=self.settings.setpoint_lead_s + lead)
        self.me.setpoint_form = self.settings.setpoint_form
        law = shifted_law(cfg, self.shift_m, self.settings)
        self.controller = AgentController(
            law, leader_start_m=cfg.leader_start_m + self.shift_m, settings=self.settings,
            seed=cfg.control.seed, own=self.own,
            reference=None if self.is_reference else self._reference,
            neighbour_law=self._neighbour_law)
        self.controller.hold()
        self.supervisor = build_supervisor(cfg, law)
        members: list[Any] = [self.me if r is None else r for r in self.remotes]
        self.loop = FormationLoop(
            members, self.controller, clock=self.clock, period_s=1.0 / cfg.station.rate_hz,
            stale_after_s=cfg.station.stale_after_s, safety_fn=self._safety,
            recorder=self._record, on_stale=self._on_stale, on_hold=self._on_hold,
            supervisor=self.supervisor, on_safety=self._on_safety, on_escape=self._on_escape)
        for i, r in enumerate(self.remotes):
            if r is not None and i not in self.sensed:
                self.loop.active[i] = False   # never heard: not in this agent's formation

    # ------------------------------------------------------------------ neighbours

    def _mono_to_s(self, mono: float) -> float:
        return self.clock.from_monotonic(mono)

    def _fresh(self, stamp_mono: float, now_s: float | None = None) -> bool:
        now = self.clock.now_s() if now_s is None else now_s
        return now - self._mono_to_s(stamp_mono) <= self.config.station.stale_after_s

    def _reference(self) -> tuple[Sample | None, bool]:
        r = self.remotes[self.reference_index]
        if r is None or r.ref is None:
            return None, False
        x, v, a, mono, held = r.ref
        sample = Sample(x, v, a, self._mono_to_s(mono), held)
        fresh = self._fresh(mono)
        if self._ref_was_fresh and not fresh and self.loop is not None and self.loop_running:
            # Braked from its last copy (agent_control): every agent stops the same way.
            self.loop.hold_formation(f"leader reference from {r.name} stale; braking it to "
                                     "rest")
            self._neighbour_lost()
        self._ref_was_fresh = fresh
        if fresh and held and not self._ref_was_held and self.loop is not None \
                and self.loop_running:
            # The reference agent holds (a neighbour of its lost, a breach, the operator's
            # stop): so does this agent, so that its own checks (the leader-stall watch) know
            # the reference is held on purpose. Not counted in hold_seq: no echo.
            self._mirroring = True
            try:
                self.loop.hold_formation(f"the reference agent ({r.name}) holds")
            finally:
                self._mirroring = False
        self._ref_was_held = bool(fresh and held)
        return sample, fresh

    def _neighbour_law(self, j: int, now_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        r = self.remotes[j]
        if r is None or r.law is None:
            return None
        x, v, a, mono = r.law
        return Sample(x, v, a, self._mono_to_s(mono)).at(now_s)

    def on_nav(self, name: str, data: bytes) -> None:
        """A neighbour's nav message from the broker."""
        r = self.by_name.get(name)
        if r is None:
            return
        try:
            msg = json.loads(data)
            if not isinstance(msg, dict):
                raise ValueError("not an object")
            r.update(msg, time.monotonic(), time.time())
        except (ValueError, KeyError, TypeError) as exc:
            r.malformed += 1
            r.last_error = str(exc)
            if r.malformed <= 3 or r.malformed % 100 == 0:
                self.note(f"agent: nav from {name} refused ({r.malformed} so far): "
                          f"{type(exc).__name__}: {exc}", kind="refused", vehicle=name)
            return
        seq = r.pending_hold_seq
        loop = self.loop
        if r.hold_seq is not None and seq > r.hold_seq and self.is_reference and loop is not None \
                and self.loop_running and loop.active[r.index]:
            loop.hold_formation(f"{name} holds ({r.hold_reason or 'no reason given'})")
        r.hold_seq = seq
        if (loop is not None and loop.active[r.index] and self.loop_running
                and not r.in_formation and r.state in ("landing", "returning", "landed",
                                                        "aborted")):
            loop.take_out(r.index, self.clock.now_s(), f"{name} left the formation ({r.state})",
                          kind="left")
            self.note(f"{name} left the formation ({r.state}); the formation holds",
                      vehicle=name)

    def rejoin(self) -> list[str]:
        """The operator's ``start`` while holding: re-admit every neighbour that is fresh and
        flying in its own formation again (a stale one never comes back by itself)."""
        loop = self.loop
        back: list[str] = []
        if loop is None:
            return back
        for r in self.remotes:
            if r is None or loop.active[r.index] or r.index not in self.sensed:
                continue
            st = r.latest_state()
            if st is not None and self._fresh(st.stamp_mono) and r.in_formation:
                loop.active[r.index] = True
                back.append(r.name)
        if back:
            self.note(f"agent: {', '.join(back)} back in the formation (operator start)")
        self.lost_since = None
        return back

    def _neighbour_lost(self) -> None:
        if self.lost_since is None:
            self.lost_since = self.clock.now_s()

    # ------------------------------------------------------------------ loop hooks

    def _record(self, now_s: float, pos: Any, vel: Any, active: Any, sp: Any, **kw: Any) -> None:
        self._tick_s = now_s
        if self.loop is not None and self.loop.active[self.own]:
            self.log(now_s, pos, vel, active, sp, **kw)
        if self.nav_wake is not None:
            self.nav_wake.set()

    def _on_stale(self, i: int) -> None:
        if i == self.own:
            m = self.me
            m.state = "lost"
            self.note(f"{m.name}: out of the formation (telemetry older than "
                      f"{self.config.station.stale_after_s:g} s); commanding hold",
                      kind="vehicle_lost", vehicle=m.name)
            self.lost.set()
            self.command_hold(m)
            return
        name = self.names[i]
        self.note(f"neighbour {name}: state from the broker older than "
                  f"{self.config.station.stale_after_s:g} s: out of the formation, the "
                  "formation holds", kind="vehicle_lost", vehicle=name)
        self._neighbour_lost()

    def _on_hold(self, reason: str) -> None:
        if not self._mirroring:
            self.hold_seq += 1
            self.hold_reason = reason
        super()._on_hold(reason)
        if self.nav_wake is not None:
            self.nav_wake.set()

    def _on_safety(self, breach: Any, action: str) -> None:
        """The supervisor's event, for the own vehicle only (a neighbour's agent commands its
        own vehicle; here it only leaves this agent's formation)."""
        self.safety_event.set()
        mine = self.own in breach.indices
        kw: dict[str, Any] = {"kind": "safety", "vehicle": ",".join(breach.vehicles),
                              "breach": breach.kind, "action": action}
        if action == "land_vehicle" and mine:
            self.me.state = "landing"
            self.note(f"safety: {breach.kind}: {breach.text}; landing {self.me.name}", **kw)
            self.command_land(self.me)
        elif action in ("out", "hold") and mine:
            self.me.state = "held"
            self.note(f"safety: {breach.kind}: {breach.text}; {self.me.name} out of the "
                      "formation, commanding hold", **kw)
            if breach.kind != "mode":
                self.command_hold(self.me)
        elif action == "land":
            self.note(f"safety: {breach.kind}: {breach.text}; landing", **kw)
            self.land_all()
        else:
            self.note(f"safety: {breach.kind}: {breach.text}; the formation holds", **kw)

    # ------------------------------------------------------------------ views

    def select(self, vehicle: str | None) -> list[Member]:
        if vehicle is None or vehicle == self.vehicle_name:
            return list(self.members)
        if vehicle in self.names:
            return []        # another agent's vehicle: its agent answers
        raise GcsError(f"no vehicle named {vehicle!r} (vehicles: {', '.join(self.names)})")

    def positions_m(self) -> np.ndarray:
        out = np.full((len(self.names), 3), np.nan)
        members: list[Any] = [self.me if r is None else r for r in self.remotes] \
            if self.members else []
        for i, m in enumerate(members):
            s = m.latest_state()
            if s is not None:
                out[i] = s.pos_m
        return out

    def status_rows(self) -> list[dict[str, Any]]:
        rows = super().status_rows()
        if self.loop is not None:
            for row in rows:
                row["in_formation"] = bool(self.loop.active[self.own])
        return rows

    # ------------------------------------------------------------------ the nav message

    def nav_message(self) -> dict[str, Any]:
        """What this agent publishes at the loop rate (``agent-nav/1``, docs/distributed.md)."""
        now_mono, now_unix = time.monotonic(), time.time()
        m = self.me
        tel = m.telemetry
        meas = None
        s = m.latest_state()
        if s is not None and _vec(s.pos_m) is not None and _vec(s.vel_mps) is not None:
            meas = {"t_unix_s": round(now_unix - (now_mono - s.stamp_mono), 5),
                    "pos_enu_m": _vec(s.pos_m), "vel_enu_mps": _vec(s.vel_mps),
                    "latency_s": round(m.latency_s, 5)}
        law = ref = None
        loop, ctl = self.loop, self.controller
        if loop is not None and self._tick_s is not None and self.loop_running:
            t_unix = round(self.unix_at_zero + self._tick_s / self.clock.speedup, 5)
            own = ctl.own_model()
            if own is not None and all(_vec(a) is not None for a in own):
                law = {"t_unix_s": t_unix, "pos_enu_m": _vec(own[0]),
                       "vel_enu_mps": _vec(own[1]), "accel_enu_mps2": _vec(own[2])}
            sp = loop.last_setpoints
            if self.is_reference and sp is not None:
                ref = {"t_unix_s": t_unix, "pos_enu_m": _vec(sp.leader_pos_m),
                       "vel_enu_mps": _vec(sp.leader_vel_mps),
                       "accel_enu_mps2": _vec(sp.leader_accel_mps2), "held": bool(sp.held),
                       "target_enu_m": _vec(ctl.law.target_m)}
                if any(ref[k] is None for k in ("pos_enu_m", "vel_enu_mps", "accel_enu_mps2")):
                    ref = None
        in_formation = bool(loop is not None and self.loop_running and loop.active[self.own]
                            and self.state in FLYING)
        self.nav_seq += 1
        return {"schema": f"{SCHEMA_PREFIX}/agent-nav/1", "flight": self.config.name,
                "vehicle": self.vehicle_name, "seq": self.nav_seq,
                "t_unix_s": round(now_unix, 5), "meas": meas, "law": law, "ref": ref,
                "in_formation": in_formation, "hold_seq": self.hold_seq,
                "hold_reason": self.hold_reason[:200], "state": self.state,
                "mode": tel.mode, "armed": tel.armed,
                "landed": tel.landed.state if tel.landed is not None else None}


class AgentOperator(Operator):
    """The station's command handler; ``start`` while holding first re-admits the fresh
    neighbours (``AgentStation.rejoin``)."""

    async def __call__(self, req: dict[str, Any]) -> dict[str, Any]:
        st = self.st
        if (req.get("cmd") == "start" and isinstance(st, AgentStation)
                and st.state in ("formation", "holding") and st.loop_running):
            st.rejoin()
        return await super().__call__(req)

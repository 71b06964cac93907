"""Mission steps per autopilot, and the ``fly`` sequence built from them.

Steps (each returns one ``Result`` per vehicle; ``fly`` runs them in order, ``run`` on the
operator's request):

``arm``
    ``MAV_CMD_COMPONENT_ARM_DISARM``; refused on the ground (prearm) with its reason.
``takeoff``
    to each vehicle's start slot (scenario start + start altitude), or ``alt_m`` above where it
    stands (not above HOME_POSITION, which PX4 moves by itself).
    PX4: ``MAV_CMD_NAV_TAKEOFF`` (AUTO.TAKEOFF, then it loiters). ArduPilot: GUIDED +
    ``NAV_TAKEOFF`` (param 7 = relative altitude); **no setpoint until the climb is done** (a
    setpoint aborts ArduPilot's takeoff). Waits until every vehicle is within
    ``CLIMB_TOL_M`` of its altitude.
``start``
    the formation: stream setpoints first, then switch (PX4: OFFBOARD is refused without a
    stream; ArduPilot: GUIDED); the law pulls every vehicle onto its slot with the reference
    held (*assembly*), then the reference is released toward the target. Which vehicle flies
    which slot is chosen first, once, from where the vehicles are (``assembly.py``:
    ``formation.assign_slots``). After ``stop`` it only releases the reference.
``stop``
    the reference stops: the formation holds in place, setpoints keep streaming.
``land`` / ``rtl`` / ``abort``, and ``wait_landed``, ``safe_end`` (Ctrl-C)
    in ``landing.py`` (imported here: ``mission.land`` is the operator's step as before).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gcs_formation.errors import CommandRejected, GcsError, SafetyError
from gcs_formation.station.assembly import choose_assignment
from gcs_formation.station.core import Result, Station, results_ok
from gcs_formation.station.fleet import Member
from gcs_formation.station.landing import (
    abort,
    install_sigint,
    land,
    rtl,
    safe_end,
    spread_for_landing,
    wait_landed,
)

CLIMB_TOL_M = 0.3
"""A takeoff is done when the vehicle is this close to its takeoff altitude..."""
CLIMB_SETTLED_TOL_M = 1.0
"""...or this close and no longer climbing: PX4 climbs to an AMSL altitude from its GPS home
(SIH's GPS altitude noise is 0.5 m), so it may settle up to ~0.5 m off the local-frame goal;
the formation's assembly then takes every vehicle to its slot's altitude."""
ASSEMBLE_TOL_M = 0.1
"""Assembly is done when every vehicle is this close to its slot (and slower than 0.2 m/s)."""
STREAM_BEFORE_SWITCH_S = 0.5
"""PX4 refuses OFFBOARD without a setpoint stream: stream this long (station s) first."""


# ---------------------------------------------------------------------------- steps


PREARM_WAIT_S = 30.0
"""How long ``arm`` waits for a vehicle's pre-arm checks (GPS/EKF warm-up) to pass."""


async def arm(st: Station, vehicle: str | None = None) -> list[Result]:
    async def one(m: Member) -> str:
        if m.telemetry.armed:
            return "already armed"
        health = m.telemetry.health
        if health is not None and health.prearm_ok is False:
            # Still warming up (GPS, EKF): arming now would only be refused.
            try:
                await st.wait_for("pre-arm checks", lambda: _prearm_ok(m), PREARM_WAIT_S, [m])
            except GcsError:
                raise GcsError(f"pre-arm checks not passing after {PREARM_WAIT_S:g} s "
                               "(GPS/EKF not ready?)") from None
        await m.vehicle.autopilot.prepare_arm(m.vehicle)
        await m.vehicle.arm()
        m.state = "armed"
        return "armed"
    results = await st.each(st.select(vehicle), one)
    if st.state == "connected" and results_ok(results):
        st.state = "armed"
    return results


def _prearm_ok(m: Member) -> bool:
    h = m.telemetry.health
    return h is None or h.prearm_ok is not False


def takeoff_altitudes(st: Station, members: Sequence[Member],
                      alt_m: float | None) -> dict[str, float]:
    """Altitude to climb (m above where the vehicle stands now) per vehicle."""
    out = {}
    pos = st.positions_m()
    for m in members:
        if alt_m is not None:
            out[m.name] = float(alt_m)
        else:
            slot_up = float(st.config.vehicles[m.index].start_m[2] + st.shift_m[2])
            out[m.name] = slot_up - float(pos[m.index, 2])
    return out


async def takeoff(st: Station, vehicle: str | None = None, alt_m: float | None = None,
                  *, timeout_s: float = 90.0) -> list[Result]:
    members = st.select(vehicle)
    # Counted from where each vehicle stands, as each adapter counts them (PX4: from its
    # local position and EKF origin; ArduPilot: from the home it sets where it arms), not from
    # HOME_POSITION: PX4 moves its home by itself, over 1 m after a flight (docs/sitl.md).
    pos0 = st.positions_m()
    alts = takeoff_altitudes(st, members, alt_m)
    ground = {m.name: float(pos0[m.index, 2]) for m in members}
    for m in members:
        if not 0.5 <= alts[m.name] <= 120.0:
            raise SafetyError(f"{m.name}: takeoff altitude {alts[m.name]:.2f} m out of "
                              "0.5..120 m (is --start-alt / --alt right?)")

    async def one(m: Member) -> str:
        if m.state == "armed" and not m.telemetry.armed:
            # Its autopilot may have disarmed it while the others were still arming
            # (ArduPilot's DISARM_DELAY, PX4's COM_DISARM_PRFLT: 10 s; on a lossy link arming
            # five vehicles can take that long): arm it again. The HEARTBEAT that shows the
            # arming may simply not be here yet: give it a second first.
            try:
                await st.wait_for("armed", lambda: bool(m.telemetry.armed), 1.0, [m])
            except GcsError:
                st.note(f"{m.name}: disarmed itself before the takeoff; arming it again")
                await m.vehicle.arm()
        try:
            await m.vehicle.takeoff(alts[m.name], wait=False)  # we wait on our own clock
        except CommandRejected as exc:
            # On a lossy link the first NAV_TAKEOFF may be obeyed and its ack lost: the
            # retry then finds the vehicle climbing and is refused (ArduPilot: "can't take
            # off again"). Climbing is what was asked.
            if not await _climbing(st, m):
                raise
            st.note(f"{m.name}: a takeoff retry was refused ({exc}) but it is climbing: the "
                    "first one's ack was lost")
        m.state = "taking off"
        goal = ground[m.name] + alts[m.name]
        await st.wait_for(f"climb to {alts[m.name]:.2f} m", lambda: _climbed(st, m, goal),
                          timeout_s, [m])
        m.state = "airborne"
        return f"at {alts[m.name]:.2f} m above home"
    results = await st.each(members, one)
    if results_ok(results) and all(m.state == "airborne" for m in st.members):
        st.state = "airborne"
    return results


async def _climbing(st: Station, m: Member) -> bool:
    """The vehicle left the ground after a takeoff command (its telemetry within 1 s says
    so: EXTENDED_SYS_STATE takeoff / in air, or a climb rate)."""
    def up() -> bool:
        landed = m.telemetry.landed
        state = m.latest_state()
        return bool((landed is not None and landed.state in ("takeoff", "in_air"))
                    or (state is not None and float(state.vel_mps[2]) > 0.2))
    try:
        await st.wait_for("climbing", up, 1.0, [m])
    except GcsError:
        return False
    return True


def _climbed(st: Station, m: Member, goal_up_m: float) -> bool:
    dz = abs(float(st.positions_m()[m.index, 2]) - goal_up_m)
    if dz < CLIMB_TOL_M:
        return True
    state = m.latest_state()
    landed = m.telemetry.landed
    return (dz < CLIMB_SETTLED_TOL_M and state is not None
            and abs(float(state.vel_mps[2])) < 0.1
            and (landed is None or landed.state == "in_air"))


async def start(st: Station, vehicle: str | None = None, *,
                assemble_timeout_s: float = 15.0) -> list[Result]:
    loop = st.loop
    assert loop is not None
    if vehicle is not None:
        raise GcsError("start applies to the whole formation (no --vehicle)")
    if st.state in ("formation", "holding") and st.loop_running:
        loop.resume_formation()
        st.state = "formation"
        st.note("formation resumed")
        return [Result(m.name, True, "formation resumed") for m in st.members
                if loop.active[m.index]]
    if st.state != "airborne":
        raise GcsError(f"cannot start the formation while {st.state} "
                       "(take off first: every vehicle must be airborne)")
    # Who flies which slot, once, from where the vehicles are now (station/assembly.py).
    await choose_assignment(st)
    for m in st.members:
        loop.streaming[m.index] = bool(loop.active[m.index])
    st.start_loop()
    await st.clock.sleep(STREAM_BEFORE_SWITCH_S)

    async def switch(m: Member) -> str:
        # Our loop is already streaming: no adapter priming (it would interleave its own hold
        # setpoints with the loop's).
        if m.autopilot == "ardupilot":
            await m.vehicle.start_guided(prime=False)
            m.state = "guided"
            return "GUIDED, streaming"
        await m.vehicle.start_offboard(prime=False)
        m.state = "offboard"
        return "OFFBOARD, streaming"
    flying = [m for m in st.members if loop.active[m.index]]
    results = await st.each(flying, switch)
    # From here on the vehicles fly on our setpoints: the safety supervisor watches them.
    loop.supervising = True
    st.operator.arm(st.clock.now_s())
    if not results_ok(results):
        # Do not fly a partial formation: hold everything that did switch.
        loop.hold_formation("not every vehicle accepted OFFBOARD/GUIDED")
        st.state = "holding"
        return results
    st.state = "assembling"
    try:
        await st.wait_for("assemble on the start slots",
                          lambda: assembled(st) or st.safety_event.is_set(), assemble_timeout_s)
    except GcsError as exc:
        st.note(f"{exc}; starting anyway")
    if loop.held and (st.lost.is_set() or st.safety_event.is_set()):
        st.state = "holding"
        return results
    st.log.start(st.clock.now_s())
    loop.resume_formation()
    st.state = "formation"
    st.formation_started.set()
    st.note("formation started: leader reference released toward the target")
    return results


def assembled(st: Station) -> bool:
    loop = st.loop
    if loop is None or loop.last_setpoints is None:
        return False
    pos = st.positions_m()
    err = np.linalg.norm(pos - st.slots_m(), axis=1)
    vel = np.linalg.norm(loop.last_vel, axis=1)
    act = loop.active
    return bool(np.all(err[act] < ASSEMBLE_TOL_M) and np.all(vel[act] < 0.2))


async def stop(st: Station, vehicle: str | None = None) -> list[Result]:
    if vehicle is not None:
        raise GcsError("stop holds the whole formation (no --vehicle)")
    if st.loop is None or not st.loop_running:
        raise GcsError(f"no formation to stop (station is {st.state})")
    st.loop.hold_formation("operator stop")
    st.state = "holding"
    return [Result(m.name, True, "holding in formation") for m in st.members
            if st.loop.active[m.index]]


# ---------------------------------------------------------------------------- fly


@dataclass
class FlyOptions:
    """``fly``'s knobs (station seconds)."""

    duration_s: float | None = None   # formation phase length; None: until arrived + hold_s
    hold_s: float = 3.0               # hold at the target before landing
    max_duration_s: float = 400.0     # give up (hold, land) if not arrived by then
    hold_on_loss_s: float = 5.0       # after a vehicle is lost: hold this long, then land
    arrive_tol_m: float = 0.1
    settle_s: float = 20.0            # reference arrived but vehicles unsettled: land after this


async def fly_mission(st: Station, opts: FlyOptions) -> dict[str, Any]:
    """Arm, take off, start, fly to the target, hold, land. Returns the mission summary.

    ``summary["end"]`` says why the formation phase ended: ``completed`` (arrived and held,
    or ``duration_s`` flown), ``safety`` (a safety event), ``lost`` (a vehicle's link),
    ``not_arrived`` (``max_duration_s`` passed) or ``operator`` (landed or aborted over the
    control socket or MQTT). Raises the first refusal as ``GcsError`` (the caller lands
    whatever flies).
    """
    summary: dict[str, Any] = {"lost": [], "completed": False}
    st.note("arming")
    _check(await arm(st), "arm")
    alts = takeoff_altitudes(st, st.members, None)
    st.note("taking off to the start slots: " +
            ", ".join(f"{k} {v:.2f} m" for k, v in alts.items()))
    _check(await takeoff(st), "takeoff")
    st.note("airborne; starting the formation (stream, then OFFBOARD/GUIDED, assembly)")
    _check(await start(st), "start")
    t_start = st.clock.now_s()
    arrived_at: float | None = None
    ref_at: float | None = None
    next_progress = t_start + PROGRESS_EVERY_S
    target = st.target_m()
    while True:
        now = st.clock.now_s()
        if not np.array_equal(st.target_m(), target):
            # An operator's retarget (MQTT, the control socket) moves the goal of this flight:
            # arrival starts over.
            target = st.target_m()
            arrived_at = ref_at = None
        if st.state in ("landing", "aborted", "landed"):
            # An operator landed or aborted the formation (MQTT or the control socket).
            st.note(f"operator ended the formation ({st.state}); waiting for the landing")
            summary["operator_ended"] = st.state
            summary["end"] = "operator"
            break
        if now >= next_progress:
            next_progress += PROGRESS_EVERY_S
            _progress(st, now - t_start, target)
        if st.lost.is_set():
            summary["lost"] = [e.vehicle for e in st.loop.events if e.kind == "stale"]
            summary["end"] = "lost"
            st.note(f"vehicle lost: holding {opts.hold_on_loss_s:g} s, then landing")
            await _hold_before_landing(st, opts.hold_on_loss_s)
            break
        if st.safety_event.is_set():
            st.note(f"safety event: holding {opts.hold_on_loss_s:g} s, then landing")
            summary["end"] = "safety"
            await _hold_before_landing(st, opts.hold_on_loss_s)
            break
        elapsed = now - t_start
        if opts.duration_s is not None:
            if elapsed >= opts.duration_s:
                summary["completed"] = True
                summary["end"] = "completed"
                break
        else:
            if ref_at is None and _reference_arrived(st, target, opts.arrive_tol_m):
                ref_at = now
            if arrived_at is None and _arrived(st, target, opts.arrive_tol_m):
                arrived_at = now
                st.note(f"arrived at the target after {elapsed:.1f} s; holding {opts.hold_s:g} s")
            if arrived_at is not None and now - arrived_at >= opts.hold_s:
                summary["completed"] = True
                summary["end"] = "completed"
                break
            if ref_at is not None and arrived_at is None and now - ref_at >= opts.settle_s:
                # The reference is there but the vehicles do not settle within the tolerance
                # (noisy estimates, a disturbance): the flight is over all the same.
                st.note(f"reference at the target for {opts.settle_s:g} s but the vehicles not "
                        f"all within {opts.arrive_tol_m:g} m of their slots; landing")
                summary["completed"] = True
                summary["settled"] = False
                summary["end"] = "completed"
                break
        if elapsed > opts.max_duration_s:
            st.note(f"not arrived after {opts.max_duration_s:g} s: holding and landing")
            summary["end"] = "not_arrived"
            break
        await st.clock.sleep(0.1)
    summary["formation_time_s"] = st.clock.now_s() - t_start
    st.log.stop()
    if st.loop is not None:
        st.loop.hold_formation("mission: landing")
    if "operator_ended" not in summary and st.safety_land_task is None \
            and not st.safety_event.is_set():
        summary["landing_spread"] = await spread_for_landing(st, tol_m=opts.arrive_tol_m)
    if st.safety_land_task is not None:
        # The supervisor is already landing everything (a second breach, or action land).
        await st.safety_land_task
    elif "operator_ended" not in summary:
        await land(st)
    await wait_landed(st)
    return summary


async def _hold_before_landing(st: Station, hold_s: float) -> None:
    """Hold ``hold_s`` station seconds, or less if the supervisor starts landing meanwhile."""
    deadline = st.clock.now_s() + hold_s
    while st.clock.now_s() < deadline and st.safety_land_task is None:
        await st.clock.sleep(0.05)


PROGRESS_EVERY_S = 10.0


def _progress(st: Station, elapsed_s: float, target: np.ndarray) -> None:
    loop = st.loop
    if loop is None or loop.last_setpoints is None:
        return
    xd = np.asarray(loop.last_setpoints.leader_pos_m)
    err = np.linalg.norm(st.positions_m() - st.slots_m(), axis=1)[loop.active]
    st.note(f"t+{elapsed_s:.0f}s: reference {np.linalg.norm(xd - target):.2f} m from the "
            f"target, formation error max {err.max() if err.size else float('nan'):.3f} m, "
            f"{int(loop.active.sum())}/{len(st.members)} in formation")


def _reference_arrived(st: Station, target: np.ndarray, tol: float) -> bool:
    loop = st.loop
    if loop is None or loop.last_setpoints is None:
        return False
    return bool(np.linalg.norm(np.asarray(loop.last_setpoints.leader_pos_m) - target) <= tol)


def _arrived(st: Station, target: np.ndarray, tol: float) -> bool:
    loop = st.loop
    if loop is None or loop.last_setpoints is None:
        return False
    xd = np.asarray(loop.last_setpoints.leader_pos_m)
    if np.linalg.norm(xd - target) > tol:
        return False
    err = np.linalg.norm(st.positions_m() - (target + st.offsets_m()), axis=1)
    return bool(np.all(err[loop.active] < tol))


def _check(results: list[Result], step: str) -> None:
    bad = [r for r in results if not r.ok]
    if bad:
        raise GcsError(f"{step} refused: " + "; ".join(f"{r.vehicle}: {r.detail}" for r in bad))


__all__ = ["FlyOptions", "abort", "arm", "assembled", "fly_mission", "install_sigint", "land",
           "rtl", "safe_end", "start", "stop", "takeoff", "takeoff_altitudes", "wait_landed"]

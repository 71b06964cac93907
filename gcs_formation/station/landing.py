"""The landing footprint: before a planned landing the formation spreads out in plan view.

Every vehicle lands straight down from where it is, so a formation whose slots are close in
plan view (the paper's: 0.25 m between two slots 0.5 m apart in altitude) touches down that
close, and a wind or an estimate's drift during the descent closes the gap further (the fault
matrix's gust cell: 0.17 m at touchdown with a 0.2 m collision distance). So the station first
spreads the footprint to ``safety.landing_spacing_m`` (``safety.reshape.landing_spreads``,
checked like an operator's reshape: separation along the blend, obstacles, fence), waits for
the vehicles to reach their new slots, then lands. A spread that the checks refuse is said,
and the formation lands where it is. Emergencies (the supervisor's land, an abort) never wait
for it.

Also the steps that end a flight (``mission`` re-exports them):

``land`` / ``rtl``
    the mode command first, then that vehicle leaves the formation and stops receiving
    setpoints (stopping the stream first would trigger PX4's offboard-loss failsafe;
    ``Station.leave``).
``abort``
    ``land`` for everything at once, then the loop stops; a vehicle that refuses LAND is
    sent to hold so that no vehicle is left in OFFBOARD/GUIDED without a stream.
``wait_landed``, ``safe_end`` (what Ctrl-C or a failure in flight does), ``install_sigint``.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
from typing import Any

import numpy as np

from gcs_formation.errors import GcsError
from gcs_formation.safety import reshape
from gcs_formation.station.core import Result, Station, results_ok
from gcs_formation.station.fleet import Member

SETTLE_S = 5.0
"""After the blend, how long (station s) to wait for every vehicle to reach its new slot."""


async def spread_for_landing(st: Station, *, tol_m: float) -> bool:
    """Spread the active vehicles' footprint if it is tighter than the landing spacing, and
    wait until they are on their new slots (or ``SETTLE_S`` after the blend). Returns whether
    a spread was flown."""
    loop, ctrl = st.loop, st.controller
    if loop is None or ctrl is None:
        return False
    cfg = st.config
    spacing = reshape.landing_spacing_m(cfg.limits.collision_distance_m,
                                        cfg.safety.landing_spacing_m)
    active = loop.active.copy()
    old = st.offsets_m()
    candidates = reshape.landing_spreads(old, spacing, active)
    if not candidates:
        return False
    names = [n for n, a in zip(st.names, active, strict=True) if a]
    law = ctrl.law
    refusals = []
    for new in candidates:
        try:
            plan = reshape.plan_reshape(
                names, old[active], new[active],
                collision_distance_m=cfg.limits.collision_distance_m,
                leader_pos_m=st.controller_leader_pos(), target_m=st.target_m(),
                obstacle_centers_m=law.obstacles.centers_m,
                obstacle_radii_m=law.obstacles.radii_m, fence=cfg.geofence)
            break
        except GcsError as exc:
            refusals.append(str(exc))
    else:
        reason = "; ".join(refusals)
        st.event("landing", f"landing footprint not spread ({reason}); landing where they are",
                 spacing_m=spacing, spread=False, reason=reason)
        return False
    ctrl.reshape(new, plan.duration_s)
    st.event("landing", f"landing: spreading the footprint to {spacing:g} m between vehicles "
             f"over {plan.duration_s:.1f} s (largest move {plan.max_move_m:.2f} m), then landing",
             spacing_m=spacing, spread=True, duration_s=plan.duration_s)
    start = st.clock.now_s()
    blended = start + plan.duration_s
    deadline = blended + SETTLE_S
    while st.safety_land_task is None and not st.safety_event.is_set():
        now = st.clock.now_s()
        if now >= deadline:
            st.note(f"landing: not every vehicle within {tol_m:g} m of its spread slot "
                    f"{SETTLE_S:g} s after the blend; landing all the same")
            break
        if now >= blended:
            err = np.linalg.norm(st.positions_m() - st.slots_m(), axis=1)[loop.active]
            if np.all(err < tol_m):
                break
        await st.clock.sleep(0.05)
    return True


# ---------------------------------------------------------------------------- ending


async def land(st: Station, vehicle: str | None = None) -> list[Result]:
    return await st.leave(vehicle, "land")


async def rtl(st: Station, vehicle: str | None = None) -> list[Result]:
    return await st.leave(vehicle, "rtl")


async def abort(st: Station, vehicle: str | None = None) -> list[Result]:
    if vehicle is not None:
        return await land(st, vehicle)
    st.note("abort: landing every vehicle, then stopping the setpoint stream")
    results = await st.each(st.members, _land_or_hold(st))
    if st.loop is not None:
        st.loop.streaming[:] = False
        st.loop.active[:] = False
    await st.stop_loop()
    st.state = "aborted"
    return results


def _land_or_hold(st: Station) -> Any:
    async def one(m: Member) -> str:
        st.expect_mode_change(m)
        try:
            await m.vehicle.land()
            m.state = "landing"
            return "landing"
        except GcsError as exc:
            # No vehicle may be left in OFFBOARD/GUIDED without its stream: try hold.
            st.expect_mode_change(m)
            await m.vehicle.hold()
            m.state = "holding"
            return f"LAND refused ({exc}); holding instead"
    return one


async def wait_landed(st: Station, *, timeout_s: float = 120.0) -> list[Result]:
    """Wait until every vehicle reports on the ground and disarmed (disarm if it lingers)."""
    async def one(m: Member) -> str:
        if m.state == "lost" and not await _link_back(st, m):
            # Its link is gone: nothing to wait for; its own failsafe (PX4 offboard loss,
            # ArduPilot GCS failsafe) brings it down.
            raise GcsError("lost (no telemetry): left to its own failsafe")
        await st.wait_for("land", lambda: on_ground(m), timeout_s, [m])
        # Autopilots disarm by themselves a moment after touchdown; nudge if they do not.
        with contextlib.suppress(GcsError):
            await st.wait_for("auto-disarm", lambda: not m.telemetry.armed, 5.0, [m])
        if m.telemetry.armed:
            await m.vehicle.disarm()
            await st.wait_for("disarm", lambda: not m.telemetry.armed, 5.0, [m])
        m.state = "landed"
        return "landed and disarmed"
    results = await st.each(st.members, one)
    if results_ok(results):
        st.state = "landed"
    return results


LOST_WAIT_S = 15.0
"""How long (station s) the landing waits for a lost vehicle's link to come back."""


async def _link_back(st: Station, m: Member) -> bool:
    """Wait up to ``LOST_WAIT_S`` for a lost vehicle's telemetry; if it comes back, land it
    (it does not rejoin the formation: the formation is landing) and return True."""
    stale = st.config.station.stale_after_s

    def fresh() -> bool:
        age = st.age_s(m)
        return age is not None and age < stale

    try:
        await st.wait_for("link back", fresh, LOST_WAIT_S, [m])
    except GcsError:
        return False
    st.note(f"{m.name}: link back; landing it (a lost vehicle does not rejoin the formation)")
    if on_ground(m):
        return True
    st.expect_mode_change(m)
    try:
        await m.vehicle.land()
    except GcsError as exc:
        st.note(f"{m.name}: land failed: {exc}")
        return False
    m.state = "landing"
    return True


def on_ground(m: Member) -> bool:
    landed = m.telemetry.landed
    return landed is not None and landed.state == "on_ground"


async def safe_end(st: Station, *, hold_s: float = 1.0) -> None:
    """What Ctrl-C (or any failure in flight) does: every vehicle holds, then lands.

    Vehicles on the ground are left alone (disarmed if armed). Bounded in time; errors are
    reported, not raised (this runs while unwinding).
    """
    airborne = [m for m in st.members if not on_ground(m) and m.telemetry.armed]
    if not airborne:
        for m in st.members:
            if m.telemetry.armed:
                with contextlib.suppress(GcsError, TimeoutError):
                    await asyncio.wait_for(m.vehicle.disarm(), timeout=10)
        return
    if st.loop is not None and st.loop_running:
        st.loop.hold_formation("interrupted: holding, then landing")
        await st.clock.sleep(hold_s)
    else:
        st.note("interrupted: vehicles hold, then land")
        for m in airborne:
            st.expect_mode_change(m)
        await st.each(airborne, _hold_one)
        await st.clock.sleep(hold_s)
    results = await st.each(airborne, _land_or_hold(st))
    if st.loop is not None:
        for m in airborne:
            st.loop.streaming[m.index] = False
            st.loop.active[m.index] = False
    await st.stop_loop()
    for r in results:
        st.note(f"{r.vehicle}: {r.detail}")
    st.state = "landing"


async def _hold_one(m: Member) -> str:
    await m.vehicle.hold()
    return "holding"


def install_sigint(loop: asyncio.AbstractEventLoop, task: asyncio.Task[Any],
                   second: Any = None) -> None:
    """First Ctrl-C cancels ``task`` (whose cleanup holds and lands); a second one calls
    ``second`` (land now, do not wait)."""
    count = {"n": 0}

    def handler() -> None:
        count["n"] += 1
        if count["n"] == 1:
            task.cancel()
        elif second is not None:
            second()

    with contextlib.suppress(NotImplementedError, RuntimeError):
        loop.add_signal_handler(signal.SIGINT, handler)
        loop.add_signal_handler(signal.SIGTERM, handler)

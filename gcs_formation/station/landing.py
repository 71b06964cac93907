"""The landing footprint: before a planned landing the formation spreads out in plan view.

Every vehicle lands straight down from where it is, so a formation whose slots are close in
plan view (the paper's: 0.25 m between two slots 0.5 m apart in altitude) touches down that
close, and a wind or an estimate's drift during the descent closes the gap further (the fault
matrix's gust cell: 0.17 m at touchdown with a 0.2 m collision distance). So the station first
spreads the footprint to ``safety.landing_spacing_m`` (``reshape.landing_spread``, checked like
an operator's reshape: separation along the blend, obstacles, fence), waits for the vehicles
to reach their new slots, then lands. A spread that the checks refuse is said, and the
formation lands where it is. Emergencies (the supervisor's land, an abort) never wait for it.
"""

from __future__ import annotations

import numpy as np

from gcs_formation.errors import GcsError
from gcs_formation.station import reshape
from gcs_formation.station.core import Station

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

"""The slot assignment at the formation's start: who flies which of the file's slots.

Chosen once, when ``start`` begins the formation (every vehicle airborne, before the loop
streams), from the vehicles' measured positions in the common frame and the held leader
reference: ``control.assign.plan_assembly`` (CAPT: the minimum sum of squared distances, so
the straight synchronised paths to the slots never cross), the same call the offline
simulator makes at t = 0. ``formation.assign_slots: fixed`` keeps the file's assignment;
``formation.keep_slots`` pins some vehicles to their own slot; a vehicle out of the
formation keeps its own. The choice is announced (the station's note of kind
``assignment``, over MQTT as an event), kept in ``Station.assembly`` for the report and the
``--log`` file, and applied to the controller (``FormationController.assign``) at once.
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np

from gcs_formation.control.assign import Assembly, plan_assembly

__all__ = ["assembly_summary", "choose_assignment", "describe"]


async def choose_assignment(st: Any) -> Assembly:
    """Plan the assembly for ``st`` (a ``Station`` with its controller and loop), apply it to
    the controller, announce it and keep it in ``st.assembly``. The plan (the Hungarian
    algorithm, O(n³): 0.2 s for 200 vehicles, 1.4 s for 500 on a busy 2-core machine) runs in
    a worker thread on copies, so telemetry and heartbeats go on meanwhile."""
    cfg = st.config
    loop = st.loop
    keep = cfg.kept_slots()
    if loop is not None:
        keep = keep | ~np.asarray(loop.active, dtype=bool)
    plan = await asyncio.to_thread(plan_assembly, st.positions_m(), st.controller_leader_pos(),
                                   st.offsets_m(), keep=keep)
    if plan.changed:
        st.controller.assign(plan.offsets_m)
    st.assembly = plan
    st.log.slot_of, st.log.offsets_m = plan.slot_of.copy(), plan.offsets_m.copy()
    recorder = getattr(st, "_recorder", None)
    if recorder is not None:
        recorder.assignment(plan.slot_of)
    names = list(st.names)
    slots = {names[i]: names[int(j)] for i, j in enumerate(plan.slot_of)}
    st.event("assignment", describe(plan, names, cfg),
             mode=cfg.formation.assign_slots, slots=slots,
             min_separation_m=_finite(plan.min_separation_m),
             file_min_separation_m=_finite(plan.file_min_separation_m))
    return plan


def describe(plan: Assembly, names: list[str], cfg: Any) -> str:
    """The one line the operator reads: who flies whose slot, and how close any two come on
    straight paths to their slots (against the file's assignment and the collision distance)."""
    mode = cfg.formation.assign_slots
    moved = [f"{names[i]} flies {names[int(j)]}'s slot" for i, j in enumerate(plan.slot_of)
             if int(j) != i]
    if moved:
        who = ", ".join(moved)
        rest = len(names) - len(moved)
        if rest:
            who += "; 1 keeps its own" if rest == 1 else f"; {rest} keep their own"
    elif mode == "fixed":
        who = "every vehicle flies its own slot (formation.assign_slots: fixed)"
    else:
        who = "every vehicle flies its own slot (the file's assignment is the shortest)"
    text = (f"slot assignment ({mode}): {who}; closest approach on the way "
            f"{_m(plan.min_separation_m)}")
    if plan.changed:
        text += f" (the file's assignment: {_m(plan.file_min_separation_m)})"
    limit = float(cfg.limits.collision_distance_m)
    if plan.min_separation_m < limit:
        text += f", under limits.collision_distance_m {limit:g} m"
    return text


def assembly_summary(st: Any) -> dict[str, Any] | None:
    """The report's ``assignment`` key (None before the formation started)."""
    plan = getattr(st, "assembly", None)
    if plan is None:
        return None
    names = list(st.names)
    return {"mode": st.config.formation.assign_slots,
            "keep_slots": list(st.config.formation.keep_slots),
            "slots": {names[i]: names[int(j)] for i, j in enumerate(plan.slot_of)},
            "changed": plan.changed,
            "offsets_m": {names[i]: [float(c) for c in plan.offsets_m[i]]
                          for i in range(len(names))},
            "min_separation_m": _finite(plan.min_separation_m),
            "file_min_separation_m": _finite(plan.file_min_separation_m)}


def _m(value: float) -> str:
    return f"{value:.2f} m" if np.isfinite(value) else "n/a (one vehicle)"


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None

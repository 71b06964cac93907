"""The operator's commands, one handler for every way in: the control socket (``run``, the
operator CLI) and MQTT (``station.mqtt``). Each answer carries one result per vehicle.

``retarget`` and ``reshape`` change a flight mid-air: they are checked first
(``safety.reshape``: slots above the ground, outside obstacles and the fence; a reshape's
separation during the whole blend) and a refused change leaves the flight as it was.
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np

from gcs_formation.errors import GcsError
from gcs_formation.safety import reshape
from gcs_formation.station import mission
from gcs_formation.station.core import Result, Station

#: Every command, in the order help texts list them.
COMMANDS = ("status", "arm", "takeoff", "start", "stop", "land", "rtl", "abort", "heartbeat",
            "retarget", "reshape")
#: What ``fly`` / ``demo`` accept while their own mission flies (the mission does arm,
#: take off and start itself; an operator may stop, resume, move, land or abort it).
DURING_MISSION = ("status", "stop", "start", "land", "rtl", "abort", "heartbeat", "retarget",
                  "reshape")
#: States in which the formation's target and shape may still change.
CHANGEABLE = ("connected", "armed", "airborne", "assembling", "formation", "holding")


def _vector3(value: Any, what: str) -> np.ndarray:
    if (not isinstance(value, list | tuple) or len(value) != 3
            or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in value)):
        raise GcsError(f"{what}: expected [e, n, u] metres (got {value!r})")
    vec = np.array(value, dtype=float)
    if not np.isfinite(vec).all():
        raise GcsError(f"{what}: expected finite numbers (got {value!r})")
    return vec


async def retarget(st: Station, target_m: Any) -> list[Result]:
    """Send the leader reference to ``target_m`` (the flight file's frame: ENU m from the
    formation origin, z from the scenario's ground; the start altitude is added)."""
    if st.controller is None or st.state not in CHANGEABLE:
        raise GcsError(f"cannot retarget while {st.state}")
    t = _vector3(target_m, "retarget: target_m") + st.shift_m
    cfg = st.config
    law = st.controller.law
    reshape.check_target(list(st.names), st.offsets_m(), t,
                         obstacle_centers_m=law.obstacles.centers_m,
                         obstacle_radii_m=law.obstacles.radii_m, fence=cfg.geofence)
    # The navigation field takes seconds over a large field: build it off the event loop so
    # that the setpoint stream never pauses (PX4 leaves OFFBOARD after 1 s without one).
    escape = await asyncio.to_thread(st.controller.escape_builder(t))
    if st.controller is None or st.state not in CHANGEABLE:
        raise GcsError(f"retarget abandoned: the formation is {st.state} now")
    st.controller.retarget(t, escape=escape)
    shown = np.round(t - st.shift_m, 3).tolist()
    st.event("retarget", f"retarget: leader reference now goes to {shown} m", target_m=shown)
    active = st.loop.active if st.loop is not None else np.ones(len(st.members), bool)
    slots = np.round(t + st.offsets_m() - st.shift_m, 3)
    return [Result(m.name, True, f"slot at the target {slots[m.index].tolist()} m")
            for m in st.members if active[m.index]]


async def reshape_formation(st: Station, offsets: Any) -> list[Result]:
    """Move to new offsets (``{name: [e, n, u]}``, any subset), checked for separation along
    the whole blend, then blended in smoothly (``reshape.blend_duration_s``)."""
    if st.controller is None or st.state not in CHANGEABLE:
        raise GcsError(f"cannot reshape while {st.state}")
    names = list(st.names)
    old = st.offsets_m()
    new = reshape.parse_offsets(offsets, names, old)
    cfg = st.config
    law = st.controller.law
    plan = reshape.plan_reshape(
        names, old, new, collision_distance_m=cfg.limits.collision_distance_m,
        leader_pos_m=st.controller_leader_pos(), target_m=st.target_m(),
        obstacle_centers_m=law.obstacles.centers_m, obstacle_radii_m=law.obstacles.radii_m,
        fence=cfg.geofence)
    st.controller.reshape(plan.offsets_m, plan.duration_s)
    st.event("reshape", f"reshape: new offsets over {plan.duration_s:.1f} s (largest move "
             f"{plan.max_move_m:.2f} m, closest pair {plan.min_separation_m:.3f} m)",
             duration_s=plan.duration_s, min_separation_m=plan.min_separation_m,
             offsets_m={n: np.round(plan.offsets_m[i], 4).tolist()
                        for i, n in enumerate(names)})
    moved = np.linalg.norm(plan.offsets_m - old, axis=1)
    return [Result(m.name, True, f"slot moves {moved[m.index]:.2f} m over "
                   f"{plan.duration_s:.1f} s") for m in st.members]


class Operator:
    """Maps requests (``{"cmd", "vehicle", "args"}``) to mission steps; one step at a time
    (``status`` and ``abort`` excepted: abort is the way out of a step in progress).

    ``allowed``: the commands this station takes (``fly`` runs its own mission and takes
    :data:`DURING_MISSION` only).
    """

    def __init__(self, st: Station, *, allowed: tuple[str, ...] = COMMANDS):
        self.st = st
        self.lock = asyncio.Lock()
        self.allowed = allowed

    async def __call__(self, req: dict[str, Any]) -> dict[str, Any]:
        cmd = req["cmd"]
        vehicle = req.get("vehicle")
        args = req.get("args") or {}
        st = self.st
        if cmd not in COMMANDS:
            raise GcsError(f"unknown command {cmd!r} (expected one of {', '.join(COMMANDS)})")
        if cmd not in self.allowed:
            raise GcsError(f"{cmd} is refused while `fly` runs its own mission (it arms, takes "
                           "off and starts by itself; use `gcs-formation run` to command "
                           "every step)")
        if (cmd in ("start", "stop") and self.allowed == DURING_MISSION
                and st.state not in ("formation", "holding")):
            # The mission starts the formation itself; a start or stop before that would race
            # its own (and a stop during assembly would be undone by the mission's release).
            raise GcsError(f"{cmd} while `fly` runs its own mission only stops or resumes a "
                           f"formation in flight (the station is {st.state})")
        # Every accepted command is a sign of life of the operator (safety.operator_timeout_s),
        # whichever way it came (the control socket, or a signed command over MQTT); a
        # `status` read is not: a dashboard polling it must not keep a lost operator's flight
        # going.
        operator = getattr(st, "operator", None)
        if operator is not None and cmd != "status":
            operator.heard(st.clock.now_s())
        if cmd == "heartbeat":
            return {"ok": True, "state": st.state}
        if cmd == "status":
            return {"ok": True, "status": st.status()}
        if cmd == "abort":
            results = await mission.abort(st, vehicle)
            return self._answer(cmd, results)
        async with self.lock:
            if cmd == "arm":
                results = await mission.arm(st, vehicle)
            elif cmd == "takeoff":
                alt = args.get("alt_m")
                if alt is not None and (isinstance(alt, bool) or not isinstance(alt, int | float)):
                    raise GcsError(f"takeoff: alt_m must be a number (got {alt!r})")
                results = await mission.takeoff(st, vehicle, alt)
            elif cmd == "start":
                results = await mission.start(st, vehicle)
            elif cmd == "stop":
                results = await mission.stop(st, vehicle)
            elif cmd == "land":
                results = await mission.land(st, vehicle)
            elif cmd == "rtl":
                results = await mission.rtl(st, vehicle)
            elif cmd == "retarget":
                if vehicle is not None:
                    raise GcsError("retarget moves the whole formation (no vehicle)")
                results = await retarget(st, args.get("target_m"))
            else:  # reshape
                if vehicle is not None:
                    raise GcsError("reshape takes offsets by vehicle name (no vehicle)")
                results = await reshape_formation(st, args.get("offsets_m"))
        return self._answer(cmd, results)

    def _answer(self, cmd: str, results: list[Any]) -> dict[str, Any]:
        for r in results:
            if not r.ok:
                self.st.event("refused", f"{r.vehicle}: {cmd} refused: {r.detail}",
                              vehicle=r.vehicle, command=cmd)
        return {"ok": all(r.ok for r in results), "results": [r.as_dict() for r in results],
                "state": self.st.state}

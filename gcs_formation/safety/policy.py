"""The safety policy's steps that talk to the vehicles or the operator (docs/safety.md).

The checks themselves are pure (``supervisor.py``, ``watch.py``); this module holds what the
station does around them:

* :func:`set_lost_link_failsafes`: before take-off, each autopilot's own GCS-loss failsafe is
  set to ``safety.lost_link_failsafe`` (PX4 ``NAV_DLL_ACT``, ArduPilot ``FS_GCS_ENABLE`` and
  ``MAV_GCS_SYSID``), because a vehicle whose link is gone can only be saved by itself;
* :data:`GCS_HEARTBEAT_HZ`: the station's own HEARTBEAT, faster than the usual 1 Hz so that a
  lossy link does not trip the failsafe just set;
* :func:`watch_modes`: HEARTBEAT asked at ``MODE_WATCH_HZ`` from the connection on, so that
  a vehicle that leaves OFFBOARD/GUIDED is seen within a tenth of a second, not the 1 s of the
  default HEARTBEAT rate, and a lossy link never looks dead to the MAVLink layer's 3 s
  liveness check (the emulator honours SET_MESSAGE_INTERVAL for HEARTBEAT; on real PX4 /
  ArduPilot SITL it is not checked yet: a refusal is a progress line, and the mode check then
  sees a change within 1 s);
* :class:`OperatorWatch`: the operator's heartbeat over the control socket
  (``safety.operator_timeout_s``);
* :func:`respond`: what the station does on a supervisor's event (log it with its figures,
  hold or land the vehicles named, or every vehicle).

The station is seen through two small interfaces defined here (:class:`PolicyStation`,
:class:`Responder`), which ``station.core.Station`` supplies; nothing here imports the station.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Sequence
from typing import Any, Protocol

from gcs_formation.errors import GcsError


class PolicyStation(Protocol):
    """What the failsafe and mode-watch steps need of the station: the flight file, the
    members, ``each`` (run a step on every member at once, one result per member with
    ``vehicle``, ``ok``, ``detail``) and the progress line."""

    config: Any
    members: Sequence[Any]

    def each(self, members: Sequence[Any],
             fn: Callable[[Any], Awaitable[str | None]]) -> Awaitable[Sequence[Any]]: ...

    def note(self, text: str, *, kind: str = ..., vehicle: str | None = ...,
             **data: Any) -> None: ...


class Responder(Protocol):
    """What :func:`respond` needs of the station: its members and loop, the event that tells
    ``fly`` to hold and land, the progress line, and vehicle commands that run in the
    background (a failure is a progress line, the loop never waits)."""

    members: Sequence[Any]
    loop: Any
    safety_event: asyncio.Event

    def note(self, text: str, *, kind: str = ..., vehicle: str | None = ...,
             **data: Any) -> None: ...

    def command_hold(self, m: Any) -> None: ...

    def command_land(self, m: Any) -> None: ...

    def land_all(self) -> None: ...

#: The station's own HEARTBEAT rate (Hz). A vehicle's GCS-loss failsafe fires after 5 s
#: (ArduPilot FS_GCS_TIMEOUT) of silence: at 1 Hz a link losing 20 % each way drops five in a
#: row about once an hour of flight per vehicle (measured: once in ten fault-matrix flights);
#: at 4 Hz it would take twenty.
GCS_HEARTBEAT_HZ = 4.0
#: HEARTBEAT rate asked from every vehicle from the connection on (Hz).
MODE_WATCH_HZ = 10.0
HEARTBEAT_MSG_ID = 0
PARAM_RETRIES = 10
#: ``safety.lost_link_failsafe`` → each autopilot's parameter value.
PX4_DLL_ACT = {"land": 4, "rtl": 3}          # NAV_DLL_ACT: 3 Return, 4 Land
APM_FS_GCS = {"land": 5, "rtl": 1}           # FS_GCS_ENABLE: 1 RTL, 5 Land


async def set_lost_link_failsafes(st: PolicyStation) -> None:
    """Set every vehicle's GCS-loss failsafe as ``safety.lost_link_failsafe`` says (``keep``:
    leave it). A vehicle that refuses the setting refuses the flight (``GcsError``): flying
    with a failsafe the operator believes is set is worse than not flying."""
    want = st.config.safety.lost_link_failsafe
    if want == "keep":
        return

    # Generous retries: a lossy link (20 % each way) loses a third of the exchanges.
    kw = {"timeout_s": 1.0, "retries": PARAM_RETRIES}

    async def one(m: Any) -> str:
        v = m.vehicle
        if m.autopilot == "px4":
            value = await v.set_param("NAV_DLL_ACT", PX4_DLL_ACT[want], **kw)
            timeout = await v.get_param("COM_DL_LOSS_T", **kw)
            return f"NAV_DLL_ACT {value} after COM_DL_LOSS_T {timeout:g} s"
        # ArduPilot counts only the heartbeats of its own GCS sysid.
        await v.set_param("MAV_GCS_SYSID", int(st.config.station.sysid), **kw)
        value = await v.set_param("FS_GCS_ENABLE", APM_FS_GCS[want], **kw)
        timeout = await v.get_param("FS_GCS_TIMEOUT", **kw)
        return f"FS_GCS_ENABLE {value} after FS_GCS_TIMEOUT {timeout:g} s"

    results = await st.each(st.members, one)
    bad = [r for r in results if not r.ok]
    if bad:
        raise GcsError("safety.lost_link_failsafe: " + "; ".join(
            f"{r.vehicle}: could not set its GCS-loss failsafe ({r.detail})" for r in bad))
    st.note(f"lost-link failsafe set to {want}: " + "; ".join(
        f"{r.vehicle} {r.detail}" for r in results))


async def watch_modes(st: PolicyStation, members: Any) -> None:
    """Ask ``members`` for HEARTBEAT at :data:`MODE_WATCH_HZ`; a refusal is reported (the
    mode check then sees a change within 1 s, the default rate), not fatal."""
    async def one(m: Any) -> str:
        await m.vehicle.set_message_interval(HEARTBEAT_MSG_ID, MODE_WATCH_HZ)
        return "ok"

    for r in await st.each(list(members), one):
        if not r.ok:
            st.note(f"{r.vehicle}: HEARTBEAT at {MODE_WATCH_HZ:g} Hz refused ({r.detail}); a "
                    "mode change shows within 1 s")


class OperatorWatch:
    """When the operator was last heard (station seconds). Until the first heartbeat the
    watch counts from ``armed_at`` (the moment the formation came under supervision), so an
    operator who never started a heartbeat is "lost" after the timeout too."""

    def __init__(self) -> None:
        self.last_s: float | None = None
        self.armed_at_s: float | None = None

    def heard(self, now_s: float) -> None:
        self.last_s = now_s

    def arm(self, now_s: float) -> None:
        if self.armed_at_s is None:
            self.armed_at_s = now_s

    def age_s(self, now_s: float) -> float | None:
        ref = max(x for x in (self.last_s, self.armed_at_s, -float("inf")) if x is not None)
        if ref == -float("inf"):
            return None
        return now_s - ref


def respond(st: Responder, breach: Any, action: str) -> None:
    """The supervisor's event (``breach``: a ``breach.Breach``; ``action``: what the
    supervisor decided): log it (names, figures, action) and command the vehicles without
    blocking the loop (the loop itself takes them out and holds the formation)."""
    st.safety_event.set()
    who = ",".join(breach.vehicles)
    safety_kw: dict[str, Any] = {"kind": "safety", "vehicle": who, "breach": breach.kind,
                                 "action": action}
    if action == "land_vehicle":
        m = st.members[breach.indices[0]]
        m.state = "landing"
        st.note(f"safety: {breach.kind}: {breach.text}; out of the formation, landing it",
                **safety_kw)
        st.command_land(m)
        return
    if action == "hold_formation":
        st.note(f"safety: {breach.kind}: {breach.text}; the formation holds", **safety_kw)
        return
    if action == "out":
        m = st.members[breach.indices[0]]
        m.state = "out"
        if breach.kind == "mode":
            # Someone (a pilot, another GCS, its own failsafe) put it in another mode:
            # that mode is in charge now; commanding hold would override it.
            st.note(f"safety: {breach.text}; out of the formation, no longer streamed",
                    **safety_kw)
        else:
            st.note(f"safety: {breach.text}; out of the formation, commanding hold",
                    **safety_kw)
            st.command_hold(m)
        return
    if action == "hold":
        who = ", ".join(breach.vehicles)
        st.note(f"safety: {breach.kind}: {breach.text}; the formation holds, {who} out "
                "of it, commanding hold", **safety_kw)
        for i in breach.indices:
            m = st.members[i]
            if st.loop is None or st.loop.active[i]:
                m.state = "held"
                st.command_hold(m)
    elif action == "land":
        st.note(f"safety: {breach.kind}: {breach.text}; landing every vehicle",
                **safety_kw)
        st.land_all()
    else:
        st.note(f"safety: {breach.kind}: {breach.text}; no action (safety.action none)",
                **safety_kw)

"""MAVLink vehicles as formation-loop members, placed in the common ENU frame.

The one place where the station touches ``gcs_formation.mavlink``'s ``Vehicle`` and
``gcs_formation.frames``: everything else in the station sees :class:`Member`.

Frames: a vehicle reports ``LOCAL_POSITION_NED`` relative to its own EKF origin
(``GPS_GLOBAL_ORIGIN``). ``frames.CommonFrame.place(origin)`` gives its ``Placement``:
common ENU = R·enu(local) + offset. Setpoints go back the other way (``from_common``);
velocities and accelerations only rotate (translation invariance).

Also what the formation loop sees of a member (:class:`LoopMember`, :class:`MemberState`;
the loop imports them from here and knows nothing of MAVLink) and an operator step's
per-vehicle :class:`Result`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

SetpointForm = str  # "accel" | "vel_accel" | "pos_vel_accel"

FORM_FIELDS: dict[str, tuple[bool, bool]] = {
    # form: (carries position, carries velocity)
    "accel": (False, False),
    "vel_accel": (False, True),
    "pos_vel_accel": (True, True),
}


@dataclass(frozen=True)
class MemberState:
    """A member's latest state in the common ENU frame: (3,) arrays, ``stamp_mono`` in
    ``time.monotonic()`` seconds (the receive time of the position message) and, when the
    message carries one, ``sample_time_s``: the vehicle's own clock when it took the sample
    (``LOCAL_POSITION_NED.time_boot_ms``; the emulator's simulated time)."""

    pos_m: np.ndarray
    vel_mps: np.ndarray
    stamp_mono: float
    sample_time_s: float | None = None


class LoopMember(Protocol):
    """What the loop needs from one vehicle."""

    name: str
    setpoint_form: SetpointForm

    def latest_state(self) -> MemberState | None: ...

    def send_setpoint_enu(self, *, pos_m: np.ndarray | None, vel_mps: np.ndarray | None,
                          accel_mps2: np.ndarray) -> None: ...

    # Optional: ``setpoint_mode() -> (in the setpoint mode: bool | None, mode name)``; a member
    # without it is never checked for leaving OFFBOARD/GUIDED.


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


class Member:
    """One vehicle of the formation: its MAVLink ``Vehicle`` plus its place in the frame.

    ``placement``: its ``frames.Placement`` (set once the EKF origin is known; until then the
    vehicle cannot join the formation); ``origin_offset_m`` (3,) its origin in the common frame.
    """

    def __init__(self, index: int, name: str, vehicle: Any, autopilot: str,
                 setpoint_form: str):
        self.index = index
        self.name = name
        self.vehicle = vehicle
        self.autopilot = autopilot
        self.setpoint_form = setpoint_form
        self.placement: Any = None
        self.origin_offset_m: np.ndarray | None = None
        #: [setpoints sent, setpoints dropped]; a row of FleetBatch's counts once batched.
        self._counts = np.zeros(2, dtype=np.int64)
        self.state = "connecting"
        #: The autopilot's guidance acceleration limit as read from it (ArduPilot WPNAV_ACCEL,
        #: m/s^2); None: not read (the profile's default applies).
        self.guidance_accel_mps2: float | None = None
        #: One-way link latency (station s): half the TIMESYNC round trip measured at connect.
        #: The loop adds it to every telemetry age; the controller leads its setpoints by it.
        self.latency_s = 0.0

    @property
    def sent(self) -> int:
        """Setpoints sent to this vehicle."""
        return int(self._counts[0])

    @property
    def send_failures(self) -> int:
        """Setpoints the link could not send (dropped, counted)."""
        return int(self._counts[1])

    # -- telemetry -------------------------------------------------------------------------

    @property
    def telemetry(self) -> Any:
        return self.vehicle.telemetry

    def latest_state(self) -> MemberState | None:
        pl = self.placement
        if pl is None:
            return None
        lp = self.vehicle.telemetry.local_position
        if lp is None:
            return None
        # time_boot_ms counts whole milliseconds (truncated): the sample is half a one later
        # on average.
        boot = lp.time_boot_ms
        return MemberState(pos_m=pl.to_common(lp.pos_ned_m), vel_mps=pl.vec_to_common(
            lp.vel_ned_mps), stamp_mono=lp.received_s,
            sample_time_s=None if boot is None else (boot + 0.5) / 1000.0)

    def setpoint_mode(self) -> tuple[bool | None, str | None]:
        """(the last HEARTBEAT shows the mode in which setpoints are obeyed — PX4 OFFBOARD,
        ArduPilot GUIDED —, that mode's name); (None, None) before the first HEARTBEAT."""
        # One part, not the whole snapshot: the loop asks this of every vehicle every tick.
        status = self._part("status")
        if status is None:
            return None, None
        return bool(self.vehicle.autopilot.is_offboard(status.mode)), status.mode

    def battery_pct(self) -> float | None:
        """The charge left as the vehicle reports it (SYS_STATUS), percent; None: unknown."""
        b = self._part("battery")
        return None if b is None else b.remaining_pct

    def _part(self, name: str) -> Any:
        part = getattr(self.vehicle, "part", None)
        return part(name) if part is not None else getattr(self.vehicle.telemetry, name)

    # -- setpoints -------------------------------------------------------------------------

    def send_setpoint_enu(self, *, pos_m: np.ndarray | None, vel_mps: np.ndarray | None,
                          accel_mps2: np.ndarray) -> None:
        pl = self.placement
        assert pl is not None
        pos_ned = None if pos_m is None else pl.from_common(pos_m)
        vel_ned = None if vel_mps is None else pl.vec_from_common(vel_mps)
        try:
            if self.vehicle.send_setpoint(pos_ned_m=pos_ned, vel_ned_mps=vel_ned,
                                          acc_ned_mps2=pl.vec_from_common(accel_mps2)):
                self._counts[0] += 1
            else:
                self._counts[1] += 1
        except Exception:
            # A full socket buffer or a closed link must not stop the loop for the others;
            # staleness takes the vehicle out if its link is really gone.
            self._counts[1] += 1


class FleetBatch:
    """Every member at once, for the many-vehicle loop (``FormationLoop(batch=...)``): the
    positions from one ``PositionTable`` placed in the common frame with one einsum, the
    setpoints taken back to each vehicle's NED the same way and sent by one
    ``SetpointBatch``. Same numbers as :class:`Member`'s one-by-one path
    (tests/test_scale_fastpath.py), no object per vehicle per tick.

    Build it once every member is placed in the frame and its latency measured.
    """

    def __init__(self, members: list[Member]):
        from gcs_formation.mavlink.batch import PositionTable, SetpointBatch, StatusTable

        self.members = list(members)
        n = len(self.members)
        self.table = PositionTable(n)
        self.status = StatusTable(n)
        for i, m in enumerate(self.members):
            m.vehicle.use_table(self.table, i)
            m.vehicle.use_status_table(self.status, i)
        self.sender = SetpointBatch([m.vehicle for m in self.members])
        # Every member counts its setpoints in a row of one array (one add per tick).
        self.counts = np.stack([m._counts for m in self.members]) if n else np.zeros((0, 2),
                                                                                   np.int64)
        for i, m in enumerate(self.members):
            m._counts = self.counts[i]
        # Each member's rotation with the NED -> ENU axis swap folded in (one einsum per
        # vector; its transpose takes common ENU back to the member's NED).
        self._from_ned = np.zeros((n, 3, 3))
        self.offset_m = np.zeros((n, 3))
        self.placed = np.zeros(n, dtype=bool)
        self.latency_s = np.zeros(n)
        self.refresh()

    def refresh(self) -> None:
        """Take the members' placements and latencies again (after they change)."""
        for i, m in enumerate(self.members):
            pl = m.placement
            self.placed[i] = pl is not None
            if pl is not None:
                self.offset_m[i] = pl.offset_m
                self._from_ned[i] = pl.rotation @ _NED_TO_ENU
            self.latency_s[i] = m.latency_s

    def states(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(pos (n, 3), vel (n, 3)) common ENU, the receive stamps (n,) on the monotonic clock
        and the samples' vehicle times (n,) s; NaN rows: no position yet (or not placed)."""
        d = self.table.data
        pos = np.einsum("nij,nj->ni", self._from_ned, d[:, 0:3]) + self.offset_m
        vel = np.einsum("nij,nj->ni", self._from_ned, d[:, 3:6])
        stamp = d[:, 7].copy()
        # time_boot_ms counts whole milliseconds (truncated): half a one later on average.
        sample = (d[:, 6] + 0.5) / 1000.0
        stamp[~self.placed] = np.nan
        return pos, vel, stamp, sample

    def stamps(self) -> np.ndarray:
        """Each member's last position receive time (monotonic s; NaN: none or not placed)."""
        stamp = self.table.data[:, 7].copy()
        stamp[~self.placed] = np.nan
        return stamp

    def send(self, rows: np.ndarray, *, pos_m: np.ndarray | None, vel_mps: np.ndarray | None,
             accel_mps2: np.ndarray) -> None:
        """Setpoints (len(rows), 3) common ENU for the members at ``rows``; counts each
        member's sent / failed like :meth:`Member.send_setpoint_enu`."""
        F = self._from_ned[rows]
        pos_ned = None if pos_m is None else np.einsum("nji,nj->ni", F,
                                                       pos_m - self.offset_m[rows])
        vel_ned = None if vel_mps is None else np.einsum("nji,nj->ni", F, vel_mps)
        acc_ned = np.einsum("nji,nj->ni", F, accel_mps2)
        try:
            ok = self.sender.send(rows, pos_ned_m=pos_ned, vel_ned_mps=vel_ned,
                                  acc_ned_mps2=acc_ned)
        except Exception:
            # As one by one: a full buffer or a closed link must not stop the loop for the
            # others; staleness takes the vehicle out if its link is really gone.
            ok = np.zeros(len(rows), dtype=bool)
        rows = np.asarray(rows, dtype=np.intp)
        self.counts[rows[ok], 0] += 1
        self.counts[rows[~ok], 1] += 1


#: ENU = _NED_TO_ENU @ NED: (e, n, u) = (y, x, −z).
_NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


LEAD_MIN_S = 0.01
"""A measured latency below this (station s) is not compensated (a local link's round trip
is a millisecond or two, mostly the station's own scheduling)."""


async def measure_latencies(members: list[Member], speedup: float) -> list[float | None]:
    """Each member's one-way latency (station s), from the fastest of five TIMESYNC round
    trips; sets ``Member.latency_s`` (0 where below ``LEAD_MIN_S`` or not answered).

    Vehicles sharing one link (a router, a radio) share its latency: it is measured once, by
    the first of them. TIMESYNC names no target, so every vehicle behind the link answers
    each request; 200 vehicles measuring at once would measure their own flood."""
    import asyncio

    first: dict[int, Member] = {}
    for m in members:
        first.setdefault(id(m.vehicle.link), m)

    async def one(m: Member) -> float | None:
        rtt = await m.vehicle.round_trip_s(count=5, timeout_s=0.5)
        return None if rtt is None else 0.5 * rtt * speedup

    measured = dict(zip(first, await asyncio.gather(*(one(m) for m in first.values())),
                        strict=True))
    out: list[float | None] = []
    for m in members:
        lat = measured[id(m.vehicle.link)]
        if lat is not None:
            m.latency_s = lat if lat >= LEAD_MIN_S else 0.0
        out.append(lat)
    return out

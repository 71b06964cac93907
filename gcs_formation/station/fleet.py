"""MAVLink vehicles as formation-loop members, placed in the common ENU frame.

The one place where the station touches ``gcs_formation.mavlink``'s ``Vehicle`` and
``gcs_formation.frames``: everything else in the station sees :class:`Member`.

Frames: a vehicle reports ``LOCAL_POSITION_NED`` relative to its own EKF origin
(``GPS_GLOBAL_ORIGIN``). ``frames.CommonFrame.place(origin)`` gives its ``Placement``:
common ENU = R·enu(local) + offset. Setpoints go back the other way (``from_common``);
velocities and accelerations only rotate (translation invariance).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gcs_formation.station.loop import MemberState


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
        self.sent = 0
        self.send_failures = 0
        self.state = "connecting"
        #: The autopilot's guidance acceleration limit as read from it (ArduPilot WPNAV_ACCEL,
        #: m/s^2); None: not read (the profile's default applies).
        self.guidance_accel_mps2: float | None = None
        #: One-way link latency (station s): half the TIMESYNC round trip measured at connect.
        #: The loop adds it to every telemetry age; the controller leads its setpoints by it.
        self.latency_s = 0.0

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
        mode = self.vehicle.telemetry.mode
        if mode is None:
            return None, None
        return bool(self.vehicle.autopilot.is_offboard(mode)), mode

    def battery_pct(self) -> float | None:
        """The charge left as the vehicle reports it (SYS_STATUS), percent; None: unknown."""
        b = self.vehicle.telemetry.battery
        return None if b is None else b.remaining_pct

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
                self.sent += 1
            else:
                self.send_failures += 1
        except Exception:
            # A full socket buffer or a closed link must not stop the loop for the others;
            # staleness takes the vehicle out if its link is really gone.
            self.send_failures += 1


LEAD_MIN_S = 0.01
"""A measured latency below this (station s) is not compensated (a local link's round trip
is a millisecond or two, mostly the station's own scheduling)."""


async def measure_latencies(members: list[Member], speedup: float) -> list[float | None]:
    """Each member's one-way latency (station s), from the fastest of five TIMESYNC round
    trips; sets ``Member.latency_s`` (0 where below ``LEAD_MIN_S`` or not answered)."""
    import asyncio

    async def one(m: Member) -> float | None:
        rtt = await m.vehicle.round_trip_s(count=5, timeout_s=0.5)
        if rtt is None:
            return None
        lat = 0.5 * rtt * speedup
        m.latency_s = lat if lat >= LEAD_MIN_S else 0.0
        return lat

    return list(await asyncio.gather(*(one(m) for m in members)))

"""MAVLink vehicles as formation-loop members, placed in the common ENU frame.

The one place where the station touches ``gcs_formation.mavlink``'s ``Vehicle`` and
``gcs_formation.frames``: everything else in the station sees :class:`Member`.

Frames: a vehicle reports ``LOCAL_POSITION_NED`` relative to its own EKF origin
(``GPS_GLOBAL_ORIGIN``). Its common-frame position is ``enu(local) + origin_offset`` where
``origin_offset`` is its EKF origin in the formation's ENU frame (``frames.CommonFrame``).
Setpoints go back the other way: position minus the offset, then ENU → NED; velocities and
accelerations only swap axes (translation invariance).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gcs_formation.station.loop import MemberState


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """(…, 3) ENU → NED: (north, east, down) = (y, x, −z)."""
    a = np.asarray(v, dtype=float)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


ned_to_enu = enu_to_ned  # the swap is its own inverse


class Member:
    """One vehicle of the formation: its MAVLink ``Vehicle`` plus its place in the frame.

    ``origin_offset_m`` (3,) ENU: the vehicle's EKF origin in the common frame (set once the
    origin is known; until then the vehicle cannot join the formation).
    """

    def __init__(self, index: int, name: str, vehicle: Any, autopilot: str,
                 setpoint_form: str):
        self.index = index
        self.name = name
        self.vehicle = vehicle
        self.autopilot = autopilot
        self.setpoint_form = setpoint_form
        self.origin_offset_m: np.ndarray | None = None
        self.sent = 0
        self.send_failures = 0
        self.state = "connecting"

    # -- telemetry -------------------------------------------------------------------------

    @property
    def telemetry(self) -> Any:
        return self.vehicle.telemetry

    def latest_state(self) -> MemberState | None:
        if self.origin_offset_m is None:
            return None
        lp = self.vehicle.telemetry.local_position
        if lp is None:
            return None
        return MemberState(pos_m=ned_to_enu(np.asarray(lp.pos_ned_m)) + self.origin_offset_m,
                           vel_mps=ned_to_enu(np.asarray(lp.vel_ned_mps)),
                           stamp_mono=lp.received_s)

    # -- setpoints -------------------------------------------------------------------------

    def send_setpoint_enu(self, *, pos_m: np.ndarray | None, vel_mps: np.ndarray | None,
                          accel_mps2: np.ndarray) -> None:
        assert self.origin_offset_m is not None
        pos_ned = None if pos_m is None else enu_to_ned(np.asarray(pos_m) - self.origin_offset_m)
        vel_ned = None if vel_mps is None else enu_to_ned(vel_mps)
        try:
            if self.vehicle.send_setpoint(pos_ned_m=pos_ned, vel_ned_mps=vel_ned,
                                          acc_ned_mps2=enu_to_ned(accel_mps2)):
                self.sent += 1
            else:
                self.send_failures += 1
        except Exception:
            # A full socket buffer or a closed link must not stop the loop for the others;
            # staleness takes the vehicle out if its link is really gone.
            self.send_failures += 1

"""How a personality flies each behaviour, by turning it into a physics ``Command``.

* ``hold``: a position target at the point where the behaviour started (on the ground: idle).
* ``takeoff``: climb to a target height above home at the takeoff speed, then ``on_takeoff_done``.
* ``land``: descend at the landing speed over the current horizontal point until on the ground.
* ``rtl``: climb to the return height, fly home at the cruise speed, then ``land``.
* ``setpoint``: the latest accepted external setpoint (OFFBOARD / GUIDED).

:class:`Flying` is the base of ``base.Autopilot``: the personality decides *which* behaviour
runs (mode rules, failsafes), this class how it flies. All times are sim seconds; positions NED
metres around the vehicle's own EKF origin (= home).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sim_bridge.autopilot.host import Host
from sim_bridge.autopilot.messages import Setpoint
from sim_bridge.plant import IDLE, Command


class Flying:
    """The flight behaviours of a personality; the speeds and hooks are overridden by PX4 and
    ArduPilot (from their parameters). The state below is set up by ``Autopilot.__init__``."""

    v: Host
    behaviour: str
    hold_pos: np.ndarray
    takeoff_alt_m: float              # target height above home (positive up)
    rtl_phase: str
    setpoint: Setpoint | None
    airborne_since_arm: bool

    def height_m(self) -> float:
        return -float(self.v.plant.pos_ned_m[2])

    def on_ground(self) -> bool:
        return bool(self.v.plant.on_ground)

    def start_hold(self) -> None:
        self.behaviour = "hold"
        self.hold_pos = self.v.plant.believed_pos_ned_m()

    def start_land(self) -> None:
        self.behaviour = "land"
        self.hold_pos = self.v.plant.believed_pos_ned_m()

    def start_rtl(self) -> None:
        self.behaviour = "rtl"
        self.rtl_phase = "climb"
        self.hold_pos = self.v.plant.believed_pos_ned_m()

    def start_takeoff(self, height_m: float) -> None:
        self.behaviour = "takeoff"
        self.takeoff_alt_m = height_m
        self.hold_pos = self.v.plant.believed_pos_ned_m()

    # speeds (m/s), from parameters in the personality
    def takeoff_speed(self) -> float:
        return 1.5

    def land_speed(self, height_m: float) -> float:
        return 0.7

    def cruise_speed(self) -> float:
        return 5.0

    def rtl_height(self) -> float:
        return 15.0

    def on_takeoff_done(self) -> None:
        self.start_hold()

    def on_landed(self) -> None:
        """Touchdown in land/rtl: the personality decides when to disarm."""

    def behaviour_command(self) -> Any:
        b = self.behaviour
        pos = self.v.plant.pos_ned_m
        if b == "setpoint":
            return self.setpoint_command()
        if b == "takeoff":
            target = np.array([self.hold_pos[0], self.hold_pos[1], -self.takeoff_alt_m])
            if abs(pos[2] - target[2]) < 0.1 and abs(self.v.plant.vel_ned_mps[2]) < 0.3:
                self.on_takeoff_done()
                return self.behaviour_command()
            return Command(kind="pos", pos_ned_m=target, max_speed_mps=self.takeoff_speed())
        if b == "land":
            return self._descend_over(self.hold_pos)
        if b == "rtl":
            return self._rtl_command(pos)
        if b == "hold":
            if self.on_ground():
                return IDLE
            return Command(kind="pos", pos_ned_m=self.hold_pos, max_speed_mps=self.cruise_speed())
        return IDLE

    def setpoint_command(self) -> Any:
        if self.setpoint is None:
            return Command(kind="pos", pos_ned_m=self.hold_pos) if not self.on_ground() else IDLE
        return self.setpoint.command()

    def _descend_over(self, xy: np.ndarray) -> Any:
        if self.on_ground():
            self.on_landed()
            return IDLE
        # Aim 1 m below the ground at the landing speed; physics detects the touchdown.
        h = self.height_m()
        return Command(kind="pos", pos_ned_m=np.array([xy[0], xy[1], 1.0]),
                       max_speed_mps=self.land_speed(h))

    def _rtl_command(self, pos: np.ndarray) -> Any:
        ret_h = max(self.rtl_height(), self.hold_pos_height())
        if self.rtl_phase == "climb":
            if -pos[2] >= ret_h - 0.2 or (self.on_ground() and not self.airborne_since_arm):
                self.rtl_phase = "return"
            else:
                return Command(kind="pos", pos_ned_m=np.array([self.hold_pos[0],
                               self.hold_pos[1], -ret_h]), max_speed_mps=self.takeoff_speed()
                               * 2)
        if self.rtl_phase == "return":
            home = np.array([0.0, 0.0, -ret_h])
            if math.hypot(pos[0], pos[1]) < 0.3:
                self.rtl_phase = "land"
            else:
                return Command(kind="pos", pos_ned_m=home, max_speed_mps=self.cruise_speed())
        return self._descend_over(np.zeros(3))

    def hold_pos_height(self) -> float:
        return -float(self.hold_pos[2])


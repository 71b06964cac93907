"""pymavlink conformance: ``mavutil`` (pymavlink's own high-level helpers) flies sim-bridge.

Uses exactly the calls a pymavlink script uses against PX4 or ArduPilot SITL: ``mavlink_connection``
(``udpin:`` for PX4's API port, ``tcp:`` for ArduPilot's SERIAL0), ``wait_heartbeat``,
``mode_mapping``, ``set_mode`` (which picks pymavlink's PX4 path ``set_mode_px4`` or its APM path
``set_mode_apm`` from the heartbeat's autopilot), ``arducopter_arm``, ``flightmode``,
``motors_armed`` and raw ``command_long_send`` / ``set_position_target_local_ned_send``.
Each step is asserted on what pymavlink decodes from the vehicle.
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from emulator_process import running_sim_bridge

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil

mavlink = mavutil.mavlink
SPEEDUP = 3.0
# The clients see SITL-like estimator error (the station-facing default is none): conformance
# must hold against what real autopilots report, not against a perfect estimate.
SITL_NOISE = ("--noise", "sitl")
ACCEL_ONLY = 3135        # 0x0C3F: ignore position, velocity, yaw, yaw rate
VELOCITY_ONLY = 3527     # 0x0DC7: ignore position, acceleration, yaw, yaw rate
PREARM_CHECK = mavlink.MAV_SYS_STATUS_PREARM_CHECK


class Peer:
    """A pymavlink connection plus a loop that keeps reading while it waits or streams."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn
        self.stream: Callable[[], None] | None = None   # called at ~25 Hz wall while pumping
        self._next_stream = 0.0
        self.acks: list[Any] = []
        self.texts: list[str] = []

    def pump(self, wall_s: float) -> None:
        deadline = time.monotonic() + wall_s
        while True:
            now = time.monotonic()
            if self.stream is not None and now >= self._next_stream:
                self._next_stream = now + 0.04
                self.stream()
            msg = self.conn.recv_match(blocking=True, timeout=0.02)
            if msg is not None:
                kind = msg.get_type()
                if kind == "COMMAND_ACK":
                    self.acks.append(msg)
                elif kind == "STATUSTEXT":
                    self.texts.append(msg.text)
            if now >= deadline:
                return

    def wait(self, pred: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; last "
                                     f"messages: {self.summary()}; statustext: {self.texts[-5:]}")
            self.pump(0.05)

    def summary(self) -> str:
        keep = ("HEARTBEAT", "SYS_STATUS", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT")
        return "; ".join(str(self.conn.messages[k]) for k in keep if k in self.conn.messages)

    def msg(self, kind: str) -> Any:
        return self.conn.messages.get(kind)

    def ack(self, command: int, timeout_s: float = 10.0) -> int:
        """Wait for the COMMAND_ACK of ``command``; returns its MAV_RESULT."""
        start = len(self.acks)
        self.wait(lambda: any(a.command == command for a in self.acks[start:]), timeout_s,
                  f"COMMAND_ACK for {command}")
        return next(a.result for a in self.acks[start:] if a.command == command)

    def command(self, command: int, *params: float) -> int:
        """COMMAND_LONG to sysid 1 / compid 1, resent up to 3 times; returns the ack's result."""
        p = list(params) + [0.0] * (7 - len(params))
        start = len(self.acks)
        for _attempt in range(3):
            self.conn.mav.command_long_send(1, 1, command, 0, *p)
            try:
                self.wait(lambda: any(a.command == command for a in self.acks[start:]), 2.0,
                          f"COMMAND_ACK for {command}")
            except AssertionError:
                continue
            return next(a.result for a in self.acks[start:] if a.command == command)
        raise AssertionError(f"no COMMAND_ACK for command {command} after 3 tries")

    def fresh(self, kind: str, timeout_s: float = 10.0) -> Any:
        """The next message of ``kind`` received from now on."""
        old = self.msg(kind)
        self.wait(lambda: self.msg(kind) is not None and self.msg(kind) is not old, timeout_s,
                  f"a new {kind}")
        return self.msg(kind)

    def armable(self) -> bool:
        s = self.msg("SYS_STATUS")
        return s is not None and bool(s.onboard_control_sensors_health & PREARM_CHECK)

    def sim_pump(self, sim_s: float) -> None:
        self.pump(sim_s / SPEEDUP)


def accel_setpoint(peer: Peer, a_ned: tuple[float, float, float]) -> Callable[[], None]:
    def send() -> None:
        peer.conn.mav.set_position_target_local_ned_send(
            0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, ACCEL_ONLY, 0, 0, 0, 0, 0, 0, *a_ned, 0, 0)
    return send


def velocity_setpoint(peer: Peer, v_ned: tuple[float, float, float]) -> Callable[[], None]:
    def send() -> None:
        peer.conn.mav.set_position_target_local_ned_send(
            0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY, 0, 0, 0, *v_ned, 0, 0, 0, 0, 0)
    return send


def excess_displacement(a: dict[str, float], b: dict[str, float]) -> tuple[float, float]:
    """True (north, east) displacement from truth row ``a`` to ``b`` beyond coasting at
    ``a``'s velocity, metres: what the commanded acceleration added."""
    dt = b["t_s"] - a["t_s"]
    return (b["n_m"] - a["n_m"] - a["vn_mps"] * dt, b["e_m"] - a["e_m"] - a["ve_mps"] * dt)


def truth_rows(path: Path) -> list[dict[str, float]]:
    """sysid 1's rows of the emulator's truth CSV (sim time t_s, true NED state)."""
    with path.open() as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)
                if float(r["sysid"]) == 1]


def truth_at(rows: list[dict[str, float]], t_s: float) -> dict[str, float]:
    return min(rows, key=lambda r: abs(r["t_s"] - t_s))


def read_param(peer: Peer, name: str) -> float:
    peer.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
    peer.wait(lambda: (m := peer.msg("PARAM_VALUE")) is not None and m.param_id == name, 10,
              f"PARAM_VALUE {name}")
    return float(peer.msg("PARAM_VALUE").param_value)


def connect(url: str, autopilot: int) -> Peer:
    conn = mavutil.mavlink_connection(url, source_system=255, source_component=190,
                                      autoreconnect=False)
    hb = conn.wait_heartbeat(timeout=30)
    assert hb is not None, f"no HEARTBEAT on {url}"
    assert hb.autopilot == autopilot and hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    conn.target_system, conn.target_component = 1, 1
    return Peer(conn)


# ----------------------------------------------------------------------------- PX4

def fly_px4(peer: Peer) -> dict[str, tuple[float, float]]:
    conn = peer.conn
    assert conn.mode_mapping() is mavutil.px4_map            # pymavlink knows it is PX4
    peer.wait(lambda: peer.msg("LOCAL_POSITION_NED") is not None, 20, "PX4 default streams")
    peer.wait(peer.armable, 60, "PREARM_CHECK healthy")

    # pymavlink's PX4 path: set_mode -> set_mode_px4 (param1 = base mode flags, main, sub).
    conn.set_mode("LOITER")
    assert peer.ack(mavlink.MAV_CMD_DO_SET_MODE) == mavlink.MAV_RESULT_ACCEPTED
    peer.wait(lambda: conn.flightmode == "LOITER", 10, "flightmode LOITER")

    conn.arducopter_arm()
    assert peer.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == mavlink.MAV_RESULT_ACCEPTED
    peer.wait(conn.motors_armed, 10, "armed")

    takeoff_alt = read_param(peer, "MIS_TAKEOFF_ALT")
    nan = math.nan
    assert peer.command(mavlink.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan) == \
        mavlink.MAV_RESULT_ACCEPTED
    peer.wait(lambda: -peer.msg("LOCAL_POSITION_NED").z > takeoff_alt - 0.25, 60,
              f"climb to MIS_TAKEOFF_ALT={takeoff_alt}")
    peer.wait(lambda: conn.flightmode == "LOITER", 30, "LOITER after takeoff")

    # Setpoints: stream first, then OFFBOARD through pymavlink's own set_mode.
    peer.stream = accel_setpoint(peer, (0.0, 0.0, 0.0))
    peer.sim_pump(0.5)
    conn.set_mode("OFFBOARD")
    assert peer.ack(mavlink.MAV_CMD_DO_SET_MODE) == mavlink.MAV_RESULT_ACCEPTED
    peer.wait(lambda: conn.flightmode == "OFFBOARD", 10, "flightmode OFFBOARD")
    p0 = peer.fresh("LOCAL_POSITION_NED")
    peer.stream = accel_setpoint(peer, (0.0, 1.5, 0.0))          # 1.5 m/s^2 east
    peer.sim_pump(3.0)
    p1 = peer.fresh("LOCAL_POSITION_NED")
    # PX4's acceleration-only OFFBOARD has no velocity feedback (it drifts and couples axes,
    # see shared/reference) and its estimate is noisy (~0.3 m/s), so the client-side check is
    # on a large change; the truth file is checked precisely after the flight.
    dvx, dvy = p1.vx - p0.vx, p1.vy - p0.vy
    assert dvy > 0.7 and dvy > abs(dvx), (p0, p1)
    windows = {"accel_east": (p0.time_boot_ms / 1e3, p1.time_boot_ms / 1e3)}

    peer.stream = velocity_setpoint(peer, (-1.0, 0.0, 0.0))      # 1 m/s south
    peer.sim_pump(8.0)
    p2 = peer.fresh("LOCAL_POSITION_NED")
    assert p2.vx < -0.3 and abs(p2.vy) < 1.0, p2                 # estimate: noise peaks 0.7
    assert conn.flightmode == "OFFBOARD"
    windows["vel_south"] = (p2.time_boot_ms / 1e3, p2.time_boot_ms / 1e3)

    conn.set_mode("LAND")
    peer.stream = None
    assert peer.ack(mavlink.MAV_CMD_DO_SET_MODE) == mavlink.MAV_RESULT_ACCEPTED
    peer.wait(lambda: conn.flightmode == "LAND", 10, "flightmode LAND")
    peer.wait(lambda: not conn.motors_armed(), 90, "landed and auto-disarmed")
    assert -peer.fresh("LOCAL_POSITION_NED").z < 1.0       # estimate; truth checked after
    return windows


@pytest.mark.timeout(240)
def test_pymavlink_px4_modes_arm_takeoff_setpoints(tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    with running_sim_bridge("--truth", str(truth), *SITL_NOISE, vehicles=1, autopilot="px4",
                            speedup=SPEEDUP) as sb:
        peer = None
        try:
            peer = connect(f"udpin:0.0.0.0:{sb.udp_port(0)}", mavlink.MAV_AUTOPILOT_PX4)
            windows = fly_px4(peer)
        except BaseException:
            print("\n".join(sb.lines[-40:] + sb.stderr_lines[-40:]))
            raise
        finally:
            if peer is not None:
                peer.conn.close()
    assert sb.returncode == 0, sb.stderr_lines[-20:]
    assert sb.stats[1]["sp_applied"] > 0
    # What really happened (true state, no estimator noise).
    rows = truth_rows(truth)
    a, b = (truth_at(rows, t) for t in windows["accel_east"])
    # PX4 delivers only part of an acceleration-only command (drag, no velocity loop).
    dve, dvn = b["ve_mps"] - a["ve_mps"], b["vn_mps"] - a["vn_mps"]
    assert dve > 1.0 and abs(dvn) < 0.5 * dve, (a, b)
    assert excess_displacement(a, b)[1] > 1.0, (a, b)
    v = truth_at(rows, windows["vel_south"][0])
    # PX4's velocity loop has a slow integrator tail (~-25 % after 4 s in the reference).
    assert -1.35 < v["vn_mps"] < -0.6 and abs(v["ve_mps"]) < 0.4, v
    assert abs(rows[-1]["d_m"]) < 0.05 and rows[-1]["armed"] == 0


# ----------------------------------------------------------------------------- ArduPilot

def fly_apm(peer: Peer) -> dict[str, tuple[float, float]]:
    conn = peer.conn
    mapping = conn.mode_mapping()
    assert mapping is not None and mapping["GUIDED"] == 4 and mapping["LAND"] == 9
    # ArduPilot streams nothing but HEARTBEAT until asked; ask the pymavlink/MAVProxy way.
    peer.pump(1.0 / SPEEDUP)
    assert peer.msg("GLOBAL_POSITION_INT") is None, "ArduPilot must not stream unasked"
    conn.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_ALL, 10, 1)
    peer.wait(lambda: peer.msg("GLOBAL_POSITION_INT") is not None
              and peer.msg("LOCAL_POSITION_NED") is not None, 20, "requested streams")
    peer.wait(peer.armable, 60, "PREARM_CHECK healthy")

    # pymavlink's APM path: set_mode -> set_mode_apm (param1 = 1, param2 = mode number).
    conn.set_mode("GUIDED")
    assert peer.ack(mavlink.MAV_CMD_DO_SET_MODE) == mavlink.MAV_RESULT_ACCEPTED
    peer.wait(lambda: conn.flightmode == "GUIDED", 10, "flightmode GUIDED")

    conn.arducopter_arm()
    assert peer.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == mavlink.MAV_RESULT_ACCEPTED
    peer.wait(conn.motors_armed, 10, "armed")

    assert peer.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == \
        mavlink.MAV_RESULT_ACCEPTED
    peer.wait(lambda: peer.msg("GLOBAL_POSITION_INT").relative_alt > 2750, 60, "climb to 3 m")
    peer.wait(lambda: abs(peer.msg("LOCAL_POSITION_NED").vz) < 0.1, 30, "takeoff complete")

    p0 = peer.fresh("LOCAL_POSITION_NED")
    peer.stream = accel_setpoint(peer, (1.5, 0.0, 0.0))          # 1.5 m/s^2 north
    peer.sim_pump(3.0)
    p1 = peer.fresh("LOCAL_POSITION_NED")
    dvx, dvy = p1.vx - p0.vx, p1.vy - p0.vy
    assert dvx > 1.0 and dvx > abs(dvy), (p0, p1)
    windows = {"accel_north": (p0.time_boot_ms / 1e3, p1.time_boot_ms / 1e3)}

    peer.stream = velocity_setpoint(peer, (0.0, 1.0, 0.0))       # 1 m/s east
    peer.sim_pump(8.0)
    p2 = peer.fresh("LOCAL_POSITION_NED")
    assert p2.vy == pytest.approx(1.0, abs=0.6) and abs(p2.vx) < 0.6, p2
    assert conn.flightmode == "GUIDED"
    windows["vel_east"] = (p2.time_boot_ms / 1e3, p2.time_boot_ms / 1e3)

    peer.stream = None
    conn.set_mode("LAND")
    assert peer.ack(mavlink.MAV_CMD_DO_SET_MODE) == mavlink.MAV_RESULT_ACCEPTED
    peer.wait(lambda: conn.flightmode == "LAND", 10, "flightmode LAND")
    peer.wait(lambda: not conn.motors_armed(), 120, "landed and disarmed")
    assert peer.fresh("GLOBAL_POSITION_INT").relative_alt < 1000   # estimate; truth after
    return windows


@pytest.mark.timeout(240)
def test_pymavlink_ardupilot_modes_arm_takeoff_setpoints(tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    with running_sim_bridge("--truth", str(truth), *SITL_NOISE, vehicles=1, autopilot="ardupilot",
                            speedup=SPEEDUP) as sb:
        peer = None
        try:
            peer = connect(f"tcp:127.0.0.1:{sb.tcp_port(0)}",
                           mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
            windows = fly_apm(peer)
        except BaseException:
            print("\n".join(sb.lines[-40:] + sb.stderr_lines[-40:]))
            raise
        finally:
            if peer is not None:
                peer.conn.close()
    assert sb.returncode == 0, sb.stderr_lines[-20:]
    assert sb.stats[1]["sp_applied"] > 0
    rows = truth_rows(truth)
    a, b = (truth_at(rows, t) for t in windows["accel_north"])
    assert b["vn_mps"] - a["vn_mps"] > 2.5 and abs(b["ve_mps"] - a["ve_mps"]) < 0.5, (a, b)
    assert excess_displacement(a, b)[0] > 2.5, (a, b)
    v = truth_at(rows, windows["vel_east"][0])
    assert v["ve_mps"] == pytest.approx(1.0, abs=0.2) and abs(v["vn_mps"]) < 0.3, v
    assert abs(rows[-1]["d_m"]) < 0.05 and rows[-1]["armed"] == 0

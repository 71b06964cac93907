"""ArduPilot Copter personality rules, against a real sim-bridge process over TCP."""

from __future__ import annotations

import time

import pytest

from tests.emulator_process import (
    ACCEL_ONLY,
    VEL_ONLY,
    Client,
    mavlink,
    running_sim_bridge,
)

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
GUIDED, LOITER, LAND, RTL = 4, 5, 9, 6


def stream_for(c: Client, wall_s: float, **setpoint) -> None:
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        c.setpoint(**setpoint)
        c.pump(0.05)


def latest_fresh(c: Client, kind: str, timeout_s: float = 5.0):
    c.latest.pop(kind, None)
    return c.recv(kind, timeout_s)


def takeoff(c: Client, alt_m: float) -> None:
    assert c.set_mode_apm(GUIDED) == mavlink.MAV_RESULT_ACCEPTED
    assert c.command(ARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m) == \
        mavlink.MAV_RESULT_ACCEPTED
    c.recv("GLOBAL_POSITION_INT", 60, lambda m: m.relative_alt > (alt_m - 0.1) * 1000)
    c.pump(0.5)


def test_ardupilot_streams_only_on_request_and_refuses_before_ready():
    with running_sim_bridge(autopilot="ardupilot", speedup=4, ready_after_s=6) as sb:
        c = Client(sb.url(0))
        hb = c.recv("HEARTBEAT", 10)
        assert (hb.type, hb.autopilot, hb.custom_mode) == (
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0)
        c.pump(1.0)
        assert set(c.latest) <= {"HEARTBEAT", "STATUSTEXT"}, sorted(c.latest)
        # Before the EKF is ready: GUIDED and arming refused with FAILED and a PreArm text.
        assert c.set_mode_apm(GUIDED) == mavlink.MAV_RESULT_FAILED
        assert c.command(ARM, 1) == mavlink.MAV_RESULT_FAILED
        c.wait_text("PreArm")
        assert c.request_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20) == \
            mavlink.MAV_RESULT_ACCEPTED
        assert c.request_interval(mavlink.MAVLINK_MSG_ID_SYS_STATUS, 4) == \
            mavlink.MAV_RESULT_ACCEPTED
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 1.0:
            m = c.recv("LOCAL_POSITION_NED", 5)
            n += 1
        # 20 Hz sim at speedup 4 = 80 /s wall: well above the 0 before the request.
        assert n > 20
        c.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_EXTRA1, 10, 1)
        c.recv("ATTITUDE", 5)
        c.wait_armable(30)
        assert c.set_mode_apm(GUIDED) == mavlink.MAV_RESULT_ACCEPTED
        assert m.z == pytest.approx(0.0, abs=0.05)


@pytest.mark.parametrize("vehicles", [1, 40])
def test_ardupilot_guided_rules_type_mask_timeout_and_no_takeoff_from_setpoints(vehicles: int):
    # 40 vehicles: vehicle 0 flies while 39 stand idle, all stepped by the vectorised physics.
    with running_sim_bridge(autopilot="ardupilot", vehicles=vehicles, speedup=4,
                            ready_after_s=0.5) as sb:
        assert ("physics (vectorised)" in sb.lines[0]) == (vehicles > 1), sb.lines[0]
        c = Client(sb.url(0))
        c.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_ALL, 10, 1)
        c.wait_armable(30)
        # Setpoints outside GUIDED: silently ignored (LOITER, armed, on the ground).
        assert c.set_mode_apm(LOITER) == mavlink.MAV_RESULT_ACCEPTED
        assert c.command(ARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        stream_for(c, 0.5, type_mask=VEL_ONLY, vel=(0, 0, -2.0))
        # GUIDED on the ground: setpoints do not take off.
        assert c.set_mode_apm(GUIDED) == mavlink.MAV_RESULT_ACCEPTED
        stream_for(c, 0.8, type_mask=VEL_ONLY, vel=(0, 0, -2.0))
        lp = latest_fresh(c, "LOCAL_POSITION_NED")
        assert lp.z > -0.05, "ArduPilot must not take off from setpoints"
        # Take off; a setpoint during the climb ends the takeoff.
        assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 8) == \
            mavlink.MAV_RESULT_ACCEPTED
        c.recv("GLOBAL_POSITION_INT", 30, lambda m: m.relative_alt > 2500)
        stream_for(c, 0.6, type_mask=VEL_ONLY, vel=(0, 0, 0))
        c.wait_text("Takeoff aborted")
        h = latest_fresh(c, "GLOBAL_POSITION_INT").relative_alt / 1000
        assert h < 6.5, "the takeoff went on after a setpoint"
        # Velocity target, then silence: GUID_TIMEOUT (3 s) brakes to a hover, still GUIDED.
        stream_for(c, 1.0, type_mask=VEL_ONLY, vel=(2.0, 0, 0))
        assert latest_fresh(c, "LOCAL_POSITION_NED").vx > 1.0
        c.pump(0.5)   # 2 s sim: still moving
        assert latest_fresh(c, "LOCAL_POSITION_NED").vx > 1.0
        c.pump(1.5)   # > 3 s sim since the last target
        lp = latest_fresh(c, "LOCAL_POSITION_NED")
        assert abs(lp.vx) < 0.3, lp.vx
        assert latest_fresh(c, "HEARTBEAT").custom_mode == GUIDED
        # A group is ignored if any of its bits is set: vel with one bit set + acc -> acc only.
        stream_for(c, 1.0, type_mask=0x0C00 | 0x007 | 0x008, vel=(-5.0, -5.0, 0.0),
                   acc=(0.0, 1.0, 0.0))
        lp = latest_fresh(c, "LOCAL_POSITION_NED")
        assert lp.vy > 0.5 and lp.vx > -1.0, (lp.vx, lp.vy)
        # Position + acceleration without velocity: invalid -> the vehicle stops.
        p0 = latest_fresh(c, "LOCAL_POSITION_NED")
        stream_for(c, 1.0, type_mask=0x0C00 | 0x038, pos=(p0.x + 50.0, p0.y + 50.0, -20.0),
                   acc=(1.0, 1.0, 0.0))
        lp = latest_fresh(c, "LOCAL_POSITION_NED")
        assert abs(lp.z + 20) > 5, "pos+acc must not be flown"
        assert abs(lp.vx) < 1.0 and abs(lp.vy) < 1.5, (lp.vx, lp.vy)
        # FORCE bit and NaN: stop too.
        stream_for(c, 0.3, type_mask=ACCEL_ONLY | 0x200, acc=(3.0, 0, 0))
        stream_for(c, 0.3, type_mask=ACCEL_ONLY, acc=(float("nan"), 0, 0))
        c.pump(1.0)
        lp = latest_fresh(c, "LOCAL_POSITION_NED")
        assert abs(lp.vx) < 0.5 and abs(lp.vy) < 0.5
        # In the air, outside GUIDED (LOITER): a valid velocity target is ignored.
        assert c.set_mode_apm(LOITER) == mavlink.MAV_RESULT_ACCEPTED
        ignored0 = latest_fresh(c, "LOCAL_POSITION_NED")
        stream_for(c, 1.0, type_mask=VEL_ONLY, vel=(3.0, 0, 0))
        lp = latest_fresh(c, "LOCAL_POSITION_NED")
        assert abs(lp.vx) < 0.5 and abs(lp.x - ignored0.x) < 1.0, (ignored0.x, lp.x, lp.vx)
    rejected = sb.stats[1]["reasons"].get("invalid_setpoint", 0)
    assert rejected >= 3
    assert sb.stats[1]["sp_ignored"] > 0


def test_ardupilot_gcs_failsafe_and_land_disarm():
    with running_sim_bridge(autopilot="ardupilot", speedup=4, ready_after_s=0.5) as sb:
        c = Client(sb.url(0))
        c.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_ALL, 10, 1)
        c.wait_armable(30)
        c.mav.param_set_send(1, 1, b"FS_GCS_ENABLE", 5, mavlink.MAV_PARAM_TYPE_INT8)
        assert c.recv("PARAM_VALUE", 5, lambda m: m.param_id == "FS_GCS_ENABLE").param_value == 5
        c.heartbeat()
        takeoff(c, 3.0)
        # Heartbeats from a sysid that is not MAV_GCS_SYSID do not count.
        other = Client(sb.url(0), sysid=200)
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            other.heartbeat()
            c.pump(0.1)
        assert c.latest["HEARTBEAT"].custom_mode == LAND
        c.wait_text("GCS Failsafe")
        c.recv("HEARTBEAT", 30, lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        other.close()
    assert sb.returncode == 0

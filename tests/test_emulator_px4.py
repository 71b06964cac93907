"""PX4 personality rules, against a real sim-bridge process and a pymavlink client."""

from __future__ import annotations

import math
import struct
import time

import pymap3d
import pytest

from tests.emulator_process import ACCEL_ONLY, VEL_ONLY, Client, mavlink, running_sim_bridge

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
OFFBOARD, AUTO, LOITER, TAKEOFF, LAND = 6, 4, 3, 2, 6


def main_mode(hb) -> int:
    return (hb.custom_mode >> 16) & 0xFF


def sub_mode(hb) -> int:
    return (hb.custom_mode >> 24) & 0xFF


def stream_for(c: Client, wall_s: float, **setpoint) -> None:
    """Send a setpoint every 50 ms of wall time while reading."""
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        c.setpoint(**setpoint)
        c.pump(0.05)


def stream_until_mode(c: Client, main: int, timeout_s: float = 10.0, **setpoint) -> None:
    """Keep streaming until a HEARTBEAT shows main mode ``main``."""
    end = time.monotonic() + timeout_s
    c.latest.pop("HEARTBEAT", None)
    while time.monotonic() < end:
        c.setpoint(**setpoint)
        c.pump(0.05)
        hb = c.latest.get("HEARTBEAT")
        if hb is not None and main_mode(hb) == main:
            return
    raise TimeoutError(f"mode {main} not shown")


def set_param(c: Client, name: str, value: float, ptype: int) -> float:
    c.mav.param_set_send(c.target, 1, name.encode(), value, ptype)
    return c.recv("PARAM_VALUE", 5, lambda m: m.param_id == name).param_value


def test_px4_arming_refused_until_ready_then_offboard_rules():
    # speedup 2: COM_OF_LOSS_T (1 s sim) is 0.5 s of wall time, so a client stalled by a loaded
    # machine does not lose OFFBOARD by accident.
    with running_sim_bridge(speedup=2, ready_after_s=4) as sb:
        c = Client(sb.url(0))
        hb = c.recv("HEARTBEAT", 10)
        assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert hb.get_srcComponent() == 1
        # Before the simulated boot/EKF warm-up: refused with PX4's code and a STATUSTEXT.
        st = c.recv("SYS_STATUS", 5)
        assert not st.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
        assert c.command(ARM, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        c.wait_text("Arming denied")
        c.wait_armable(30)
        # OFFBOARD refused without a setpoint stream.
        assert c.set_mode_px4(OFFBOARD) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        assert main_mode(c.recv("HEARTBEAT", 5)) != OFFBOARD
        # Setpoints outside OFFBOARD are proof of life but do not move the vehicle.
        assert c.command(ARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        stream_for(c, 0.5, type_mask=ACCEL_ONLY, acc=(0.0, 0.0, -3.0))
        lp = c.recv("LOCAL_POSITION_NED", 5)
        assert abs(lp.z) < 0.5, "a setpoint outside OFFBOARD moved the vehicle"
        assert c.set_mode_px4(OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
        stream_until_mode(c, OFFBOARD, type_mask=ACCEL_ONLY, acc=(0.0, 0.0, 0.0))
        # PX4 takes off from offboard setpoints; climb, then accelerate north.
        stream_for(c, 1.0, type_mask=VEL_ONLY, vel=(0.0, 0.0, -2.0))
        stream_for(c, 0.6, type_mask=ACCEL_ONLY, acc=(2.0, 0.0, 0.0))
        lp = c.recv("LOCAL_POSITION_NED", 5)
        assert lp.z < -1.0 and lp.vx > 0.3, (lp.z, lp.vx)
        att = c.recv("ATTITUDE", 5)
        assert att.pitch < -0.02, "forward acceleration must show as nose-down pitch"
        # Offboard loss: stop streaming -> AUTO.LOITER (COM_OBL_RC_ACT 0) after COM_OF_LOSS_T.
        t0 = time.monotonic()
        hb = c.recv("HEARTBEAT", 10, lambda m: main_mode(m) != OFFBOARD)
        assert (main_mode(hb), sub_mode(hb)) == (AUTO, LOITER)
        assert time.monotonic() - t0 > 0.4  # not before COM_OF_LOSS_T (1 s sim = 0.5 s wall)
        c.wait_text("no offboard")
    s = sb.stats[1]
    assert s["sp_applied"] > 0 and s["sp_ignored"] > 0


@pytest.mark.parametrize("vehicles", [1, 40])
def test_px4_takeoff_land_autodisarm_and_loss_action_land(vehicles: int):
    # 40 vehicles: vehicle 0 flies while 39 stand idle, all stepped by the vectorised physics
    # (sim_bridge.fleetplant); streams capped so that the unread 39 cost little.
    extra = ("--max-stream-hz", "20") if vehicles > 1 else ()
    with running_sim_bridge(*extra, vehicles=vehicles, speedup=5, ready_after_s=1) as sb:
        assert ("physics (vectorised)" in sb.lines[0]) == (vehicles > 1), sb.lines[0]
        c = Client(sb.url(0))
        c.wait_armable(30)
        assert set_param(c, "MIS_TAKEOFF_ALT", 4.0, mavlink.MAV_PARAM_TYPE_REAL32) == 4.0
        assert c.command(ARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        nan = math.nan
        assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan,
                         nan) == mavlink.MAV_RESULT_ACCEPTED
        c.recv("EXTENDED_SYS_STATE", 5,
               lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_TAKEOFF)
        hb = c.recv("HEARTBEAT", 30, lambda m: (main_mode(m), sub_mode(m)) == (AUTO, LOITER))
        gp = c.recv("GLOBAL_POSITION_INT", 5)
        assert 3.5 < gp.relative_alt / 1000 < 4.6
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        # COM_OBL_RC_ACT = 4: offboard loss lands.
        ptype = mavlink.MAV_PARAM_TYPE_INT32
        wire = struct.unpack("<f", struct.pack("<i", 4))[0]   # PX4 bytewise int encoding
        got = set_param(c, "COM_OBL_RC_ACT", wire, ptype)
        assert struct.unpack("<i", struct.pack("<f", got))[0] == 4
        stream_for(c, 0.4, type_mask=VEL_ONLY, vel=(0.0, 0.0, 0.0))
        assert c.set_mode_px4(OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
        hb = c.recv("HEARTBEAT", 10, lambda m: main_mode(m) == AUTO)
        assert sub_mode(hb) == LAND
        c.recv("EXTENDED_SYS_STATE", 30,
               lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND)
        # Auto-disarm COM_DISARM_LAND (2 s) after touchdown.
        c.recv("HEARTBEAT", 30, lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def test_px4_commands_for_other_sysid_ignored_params_services_and_frames():
    with running_sim_bridge(vehicles=2, speedup=2, ready_after_s=0.5) as sb:
        c = Client(sb.url(1), target=2)
        c.wait_armable(30)
        # Another sysid: no ack at all (PX4 ignores it), counted as other_sysid.
        c.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
        with pytest.raises(TimeoutError):
            c.recv("COMMAND_ACK", 1.0)
        # Parameters: by name, by index, list count; system id.
        c.mav.param_request_read_send(2, 1, b"MAV_SYS_ID", -1)
        pv = c.recv("PARAM_VALUE", 5, lambda m: m.param_id == "MAV_SYS_ID")
        assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 2
        c.mav.param_request_read_send(2, 1, b"", pv.param_index)
        assert c.recv("PARAM_VALUE", 5).param_id == "MAV_SYS_ID"
        c.mav.param_request_list_send(2, 1)
        got = set()
        while len(got) < pv.param_count:
            got.add(c.recv("PARAM_VALUE", 5).param_index)
        # AUTOPILOT_VERSION on request, with the capabilities clients look for.
        c.mav.command_long_send(2, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
        av = c.recv("AUTOPILOT_VERSION", 5)
        for cap in ("MAVLINK2", "SET_POSITION_TARGET_LOCAL_NED", "PARAM_FLOAT", "COMMAND_INT",
                    "MISSION_INT"):
            assert av.capabilities & getattr(mavlink, f"MAV_PROTOCOL_CAPABILITY_{cap}"), cap
        # TIMESYNC request (tc1 = 0) answered with our ts1; PING answered.
        c.mav.timesync_send(0, 123456789)
        ts = c.recv("TIMESYNC", 5, lambda m: m.ts1 == 123456789)
        assert ts.tc1 > 0
        c.mav.ping_send(42, 7, 0, 0)
        c.recv("PING", 5, lambda m: m.seq == 7 and m.target_system == 255)
        # LOCAL_POSITION_NED and GLOBAL_POSITION_INT agree through GPS_GLOBAL_ORIGIN.
        origin = c.recv("GPS_GLOBAL_ORIGIN", 5)
        home = c.recv("HOME_POSITION", 5)
        assert (origin.latitude, origin.longitude) == (home.latitude, home.longitude)
        assert c.command(ARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        stream_for(c, 0.3, type_mask=VEL_ONLY, vel=(3.0, 4.0, -2.0))
        assert c.set_mode_px4(OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
        stream_for(c, 3.0, type_mask=VEL_ONLY, vel=(3.0, 4.0, -2.0))
        assert main_mode(c.latest["HEARTBEAT"]) == OFFBOARD
        local, glob = {}, {}
        end = time.monotonic() + 1.5
        while time.monotonic() < end and len(set(local) & set(glob)) < 3:
            m = c.recv(("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"), 5)
            (local if m.get_type() == "LOCAL_POSITION_NED" else glob)[m.time_boot_ms] = m
        common = sorted(set(local) & set(glob))
        assert common, "no LOCAL/GLOBAL pair from the same tick"
        for t in common:
            lp, gp = local[t], glob[t]
            n, e, d = pymap3d.geodetic2ned(gp.lat / 1e7, gp.lon / 1e7, gp.alt / 1000,
                                           origin.latitude / 1e7, origin.longitude / 1e7,
                                           origin.altitude / 1000)
            assert math.hypot(lp.x, lp.y) > 5.0
            # Same tick: equal to the resolution of GLOBAL_POSITION_INT (1e-7 deg = 1.1 cm).
            assert abs(n - lp.x) < 0.02 and abs(e - lp.y) < 0.02 and abs(d - lp.z) < 0.005, \
                (n - lp.x, e - lp.y, d - lp.z)
            assert abs(gp.relative_alt / 1000 + lp.z) < 0.002
    assert sb.stats[2]["reasons"].get("other_sysid", 0) >= 1
    assert sb.stats[1]["in"] == 0


def test_px4_datalink_loss_rtl_returns_home_and_lands():
    with running_sim_bridge(speedup=8, ready_after_s=0.5) as sb:
        c = Client(sb.url(0))
        c.heartbeat()
        c.wait_armable(30)
        i32 = mavlink.MAV_PARAM_TYPE_INT32

        def bw(v: int) -> float:
            return struct.unpack("<f", struct.pack("<i", v))[0]

        set_param(c, "COM_DL_LOSS_T", bw(2), i32)
        set_param(c, "NAV_DLL_ACT", bw(3), i32)
        set_param(c, "RTL_RETURN_ALT", 6.0, mavlink.MAV_PARAM_TYPE_REAL32)
        c.heartbeat()
        assert c.command(ARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == \
            mavlink.MAV_RESULT_ACCEPTED
        end = time.monotonic() + 30
        while time.monotonic() < end:   # keep the GCS heartbeat alive while climbing
            c.heartbeat()
            c.pump(0.1)
            hb = c.latest.get("HEARTBEAT")
            if hb is not None and (main_mode(hb), sub_mode(hb)) == (AUTO, LOITER):
                break
        # Fly 15-25 m north in OFFBOARD with heartbeats, then go silent.
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            c.heartbeat()
            c.setpoint(type_mask=VEL_ONLY, vel=(3.0, 0.0, 0.0))
            c.pump(0.05)
            if main_mode(c.latest["HEARTBEAT"]) != OFFBOARD:
                c.set_mode_px4(OFFBOARD)
        away = c.recv("LOCAL_POSITION_NED", 5)
        assert away.x > 8.0, away.x
        hb = c.recv("HEARTBEAT", 20, lambda m: (main_mode(m), sub_mode(m)) == (AUTO, 5))
        c.wait_text("no datalink")
        c.recv("HEARTBEAT", 60, lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        lp = c.recv("LOCAL_POSITION_NED", 5)
        # Back over home (within the PX4 estimate's wander) and on the ground.
        assert math.hypot(lp.x, lp.y) < 1.5 and abs(lp.z) < 0.8, (lp.x, lp.y, lp.z)
    assert sb.returncode == 0


def test_px4_force_bit_and_non_finite_setpoints_are_dropped_not_proof_of_life():
    with running_sim_bridge(speedup=4, ready_after_s=0.5) as sb:
        c = Client(sb.url(0))
        c.wait_armable(30)
        # Only FORCE-bit or NaN setpoints: no proof of life, the switch is refused.
        stream_for(c, 0.4, type_mask=ACCEL_ONLY | 0x200, acc=(0.0, 0.0, 0.0))
        stream_for(c, 0.2, type_mask=VEL_ONLY, vel=(math.nan, 0.0, 0.0))
        assert c.set_mode_px4(OFFBOARD) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        # Valid stream: accepted; then FORCE-bit only: offboard is lost.
        stream_for(c, 0.3, type_mask=VEL_ONLY, vel=(0.0, 0.0, 0.0))
        assert c.set_mode_px4(OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
        end = time.monotonic() + 3.0
        c.latest.pop("HEARTBEAT", None)
        while time.monotonic() < end:
            c.setpoint(type_mask=ACCEL_ONLY | 0x200, acc=(0.0, 0.0, 0.0))
            c.pump(0.05)
            hb = c.latest.get("HEARTBEAT")
            if hb is not None and main_mode(hb) == AUTO:
                break
        assert (main_mode(c.latest["HEARTBEAT"]), sub_mode(c.latest["HEARTBEAT"])) == \
            (AUTO, LOITER)
    assert sb.stats[1]["reasons"].get("invalid_setpoint", 0) >= 1
    assert sb.stats[1]["sp_ignored"] > 5

"""Faults per vehicle: loss each way, latency, link cut/restore, frozen estimate; truth file."""

from __future__ import annotations

import csv
import time

import numpy as np

from tests.emulator_process import ACCEL_ONLY, VEL_ONLY, Client, mavlink, running_sim_bridge


def ping_round_trips(c: Client, n: int, wait_s: float) -> list[float]:
    """Send n PING requests; return the wall round-trip of each answered one."""
    c.pump(0.3)   # drain what queued up while this client was idle
    sent = {}
    rtts = []
    for seq in range(n):
        sent[seq] = time.monotonic()
        c.mav.ping_send(seq, seq, 0, 0)
        time.sleep(0.01)
    end = time.monotonic() + wait_s
    while time.monotonic() < end:
        try:
            m = c.recv("PING", max(0.05, end - time.monotonic()))
        except TimeoutError:
            break
        if m.seq in sent and m.target_system == 255:
            rtts.append(time.monotonic() - sent.pop(m.seq))
    return rtts


def test_loss_in_and_out_are_seeded_and_counted():
    args = ("--loss-in", "0.5", "--loss-out", "0.3", "--seed", "3", "--fault-vehicles", "2",
            "--max-stream-hz", "5")
    with running_sim_bridge(*args, vehicles=2, speedup=1, ready_after_s=0.1) as sb:
        lossy = Client(sb.url(1), target=2)
        clean = Client(sb.url(0), target=1)
        lossy.recv("HEARTBEAT", 10)
        clean.recv("HEARTBEAT", 10)
        answered = len(ping_round_trips(lossy, 60, 2.0))
        clean_answered = len(ping_round_trips(clean, 20, 2.0))
    # P(answer) = 0.5 * 0.7 = 0.35 -> 21 of 60 expected; bounds are ~4 sigma wide.
    assert 6 <= answered <= 38, answered
    assert clean_answered == 20
    s = sb.stats[2]
    assert s["drop_in"] > 10 and s["drop_out"] > 10
    assert sb.stats[1]["drop_in"] == 0 and sb.stats[1]["drop_out"] == 0


def test_latency_delays_both_directions():
    with running_sim_bridge("--latency", "0.25", "--jitter", "0.05", "--max-stream-hz", "5",
                            speedup=1,
                            ready_after_s=0.1) as sb:
        c = Client(sb.url(0))
        c.recv("HEARTBEAT", 10)
        rtts = ping_round_trips(c, 10, 3.0)
    assert len(rtts) == 10
    # 2 x (0.25 +- 0.05) s one way; a loaded machine only adds delay.
    assert min(rtts) >= 0.38, rtts
    assert sb.returncode == 0


def test_link_cut_and_restore():
    with running_sim_bridge("--cut-at", "2", "--restore-at", "4", speedup=2,
                            ready_after_s=0.1) as sb:
        c = Client(sb.url(0))
        times = []
        end = time.monotonic() + 6.0
        while time.monotonic() < end:
            try:
                m = c.recv("ATTITUDE", 1.0)
            except TimeoutError:
                continue
            times.append(m.time_boot_ms / 1000)
            if times[-1] > 6.0:
                break
    t = np.array(times)
    gaps = np.diff(t)
    assert t.max() > 4.5, "the link never came back"
    i = int(np.argmax(gaps))
    assert gaps[i] > 1.8 and 1.8 <= t[i] <= 2.1 and 3.9 <= t[i + 1] <= 4.3, (t[i], t[i + 1])
    assert sb.stats[1]["drop_out"] > 100


def test_frozen_estimate_while_truth_moves(tmp_path):
    truth = tmp_path / "truth.csv"
    with running_sim_bridge("--freeze-at", "0", "--truth", str(truth), speedup=4,
                            ready_after_s=0.2) as sb:
        c = Client(sb.url(0))
        c.wait_armable(20)
        assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            c.setpoint(type_mask=VEL_ONLY, vel=(0, 0, -2.0))
            c.pump(0.05)
        assert c.set_mode_px4(6) == 0
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            c.setpoint(type_mask=VEL_ONLY, vel=(0, 0, -2.0))
            c.pump(0.05)
        lp = c.latest["LOCAL_POSITION_NED"]
        assert lp.z == 0.0 and lp.vz == 0.0, "the estimate should be frozen"
    with truth.open() as fh:
        rows = list(csv.DictReader(fh))
    assert rows and set(rows[0]) >= {"t_s", "sysid", "n_m", "e_m", "d_m", "vd_mps", "armed"}
    assert min(float(r["d_m"]) for r in rows) < -2.0, "the true vehicle climbed"
    assert sb.returncode == 0


def _fly_offboard(c: Client, climb_s: float) -> None:
    """Arm, stream a climb, switch to OFFBOARD and keep climbing for ``climb_s`` wall s."""
    c.wait_armable(20)
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    end = time.monotonic() + 0.3
    while time.monotonic() < end:
        c.setpoint(type_mask=VEL_ONLY, vel=(0, 0, -2.0))
        c.pump(0.05)
    assert c.set_mode_px4(6) == 0
    end = time.monotonic() + climb_s
    while time.monotonic() < end:
        c.setpoint(type_mask=VEL_ONLY, vel=(0, 0, -2.0))
        c.pump(0.05)


def test_position_jump_offsets_the_report_for_its_window(tmp_path):
    truth = tmp_path / "truth.csv"
    with running_sim_bridge("--jump-at", "1.0", "--jump-for", "2.0", "--jump-north", "2",
                            "--jump-east", "-1", "--truth", str(truth), speedup=1,
                            ready_after_s=0.1) as sb:
        c = Client(sb.url(0))
        seen = []
        end = time.monotonic() + 4.0
        while time.monotonic() < end:
            m = c.recv("LOCAL_POSITION_NED", 2.0)
            seen.append((m.time_boot_ms / 1000, m.x, m.y))
    t, x, y = (np.array(v) for v in zip(*seen, strict=True))
    inside = (t > 1.05) & (t < 2.95)
    outside = (t < 0.95) | (t > 3.05)
    assert inside.sum() > 10 and outside.sum() > 10
    # A vehicle standing on the ground at its home: 0 outside the window, the jump inside.
    assert np.allclose(x[inside], 2.0) and np.allclose(y[inside], -1.0)
    assert np.allclose(x[outside], 0.0) and np.allclose(y[outside], 0.0)
    with truth.open() as fh:
        rows = list(csv.DictReader(fh))
    assert max(abs(float(r["n_m"])) for r in rows) < 1e-9, "the true vehicle did not move"


def test_leave_mode_switches_px4_to_hold_and_ignores_setpoints():
    with running_sim_bridge("--leave-mode-at", "3.0", speedup=2, ready_after_s=0.2) as sb:
        c = Client(sb.url(0))
        _fly_offboard(c, 0.3)
        assert (c.latest["HEARTBEAT"].custom_mode >> 16) & 0xFF == 6   # OFFBOARD before T
        end = time.monotonic() + 3.0    # past T = 3 sim s, streaming all along
        while time.monotonic() < end:
            c.setpoint(type_mask=VEL_ONLY, vel=(0, 0, -2.0))
            c.pump(0.05)
        assert any("Switched to Hold" in t for t in c.statustexts), c.statustexts
        hb = c.latest["HEARTBEAT"]
        # AUTO (4) . LOITER (3): the hold mode; the streamed climb is no longer flown.
        assert (hb.custom_mode >> 16) & 0xFF == 4 and (hb.custom_mode >> 24) == 3
        assert abs(c.latest["LOCAL_POSITION_NED"].vz) < 0.3
    assert sb.stats[1]["sp_ignored"] > 5


def test_leave_mode_switches_ardupilot_from_guided_to_loiter():
    with running_sim_bridge("--leave-mode-at", "2.0", autopilot="ardupilot", speedup=2,
                            ready_after_s=0.2) as sb:
        c = Client(sb.url(0))
        c.request_interval(mavlink.MAVLINK_MSG_ID_SYS_STATUS, 5)
        c.wait_armable(20)
        assert c.set_mode_apm(4) == 0
        assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0) == 0
        c.wait_text("Mode switch: LOITER", 10.0)
        c.pump(0.5)
        assert c.latest["HEARTBEAT"].custom_mode == 5


def test_wind_pushes_a_vehicle_that_holds_no_position(tmp_path):
    """Accel-only zero setpoints hold nothing but the attitude: the calibrated PX4 airframe
    (drag 0.96 /s) drifts down the wind, and does not in calm air."""
    def drift(*extra: str) -> float:
        with running_sim_bridge(*extra, speedup=4, ready_after_s=0.2) as sb:
            c = Client(sb.url(0))
            _fly_offboard(c, 0.5)
            x0 = c.latest["LOCAL_POSITION_NED"].x
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                c.setpoint(type_mask=ACCEL_ONLY)
                c.pump(0.05)
            return c.latest["LOCAL_POSITION_NED"].x - x0
    assert drift("--wind-north", "3") > 2.0
    assert abs(drift()) < 0.5


def test_battery_drains_while_armed_and_drops_at_the_fault():
    with running_sim_bridge("--battery-at", "3.0", "--battery-pct", "12", speedup=2,
                            ready_after_s=0.2) as sb:
        c = Client(sb.url(0))
        first = c.recv("SYS_STATUS", 5.0).battery_remaining
        assert first == 100
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            m = c.recv("SYS_STATUS", 2.0)
            if m.battery_remaining < 50:
                break
        assert m.battery_remaining == 12
        b = c.recv("BATTERY_STATUS", 5.0)
        assert b.battery_remaining == 12 and b.voltages[0] < 3700
    assert sb.returncode == 0

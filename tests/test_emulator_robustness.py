"""Garbage, bad CRCs, unknown messages, other sysids: counted, never fatal; CLI errors; truth."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np

from tests.emulator_process import Client, mavlink, parse_stats, running_sim_bridge


def frame(msg, sysid: int = 255, compid: int = 190) -> bytearray:
    return bytearray(msg.pack(mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)))


def test_bad_input_is_counted_and_the_vehicle_still_answers():
    with running_sim_bridge(speedup=2, ready_after_s=0.1) as sb:
        c = Client(sb.url(0))
        c.recv("HEARTBEAT", 10)
        req = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                   148, 0, 0, 0, 0, 0, 0)
        rng = np.random.default_rng(1)
        c.conn.write(bytes(rng.integers(0, 253, 200, dtype=np.uint8)))   # garbage (no 0xFD/0xFE)
        bad = frame(req)
        bad[-1] ^= 0xFF                                                   # CRC broken
        c.conn.write(bytes(bad))
        unknown = frame(req)
        unknown[7:10] = (60000).to_bytes(3, "little")                     # unknown message id
        c.conn.write(bytes(unknown))
        other = mavlink.MAVLink_command_long_message(7, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                     148, 0, 0, 0, 0, 0, 0)
        c.conn.write(bytes(frame(other)))                                 # another sysid
        nan = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                   float("nan"), float("nan"), 0, 0, 0, 0, 0)
        c.conn.write(bytes(frame(nan)))                                    # NaN params
        sp = mavlink.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 1, 0x0C3F, 0, 0, 0, 0, 0, 0, float("inf"), 0, 0, 0, 0)
        c.conn.write(bytes(frame(sp)))                                     # non-finite setpoint
        truncated = frame(req)[:12]
        c.conn.write(bytes(truncated))
        c.pump(0.3)
        c.conn.write(bytes(frame(req)))
        assert c.recv("AUTOPILOT_VERSION", 5).capabilities & \
            mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    r = sb.stats[1]["reasons"]
    assert r.get("garbage", 0) >= 1 and r.get("bad_crc", 0) >= 1
    assert r.get("unknown_msg", 0) >= 1 and r.get("other_sysid", 0) >= 1
    assert r.get("invalid_setpoint", 0) >= 1
    assert r.get("handler_error", 0) == 0
    assert sb.returncode == 0


def test_stats_table_on_sigterm_and_truth_npz(tmp_path):
    truth = tmp_path / "t.npz"
    from tests.emulator_process import free_tcp_base
    base = free_tcp_base(2)
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--vehicles", "2",
                             "--autopilot", "ardupilot", "--tcp-base", str(base), "--speedup",
                             "4", "--truth", str(truth)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        while line and line.strip() != "sim-bridge: ready":
            line = proc.stdout.readline()
        assert line.strip() == "sim-bridge: ready"
        c = Client(f"tcp://127.0.0.1:{base + 10}", target=2)
        c.recv("HEARTBEAT", 10)
        c.close()
        proc.terminate()
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    stats = parse_stats(out.splitlines())
    assert set(stats) == {1, 2} and stats[1]["out"] > 0
    assert proc.returncode == 0, err
    data = np.load(truth)
    assert set(np.unique(data["sysid"])) == {1.0, 2.0}
    assert data["home_lat_deg"].shape == (2,)
    # Vehicle 2's home is offset_step (2 m) east of vehicle 1's.
    assert data["home_lon_deg"][1] > data["home_lon_deg"][0]


def test_bad_fleet_file_is_one_line_error(tmp_path):
    bad = tmp_path / "fleet.yaml"
    bad.write_text("vehicles:\n  - autopilot: px5\n")
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "--fleet", str(bad)],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert r.stderr.strip() == (f"sim-bridge: error: {bad}: vehicles[0].autopilot: expected one "
                                "of px4, ardupilot (got 'px5')")
    bad.write_text("faults: {loss_in: 2}\n")
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "--fleet", str(bad)],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "faults.loss_in" in r.stderr
    bad.write_text("vehicles: [\n")                       # YAML syntax: one line, not PyYAML's 4
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "--fleet", str(bad)],
                       capture_output=True, text=True, timeout=30)
    assert (r.returncode, r.stderr) == (2, f"sim-bridge: error: {bad}: line 2, column 1: not "
                                        "valid YAML (expected the node content, but found "
                                        "'<stream end>')\n")
    bad.write_text("count: 3\ncount: 1\n")                # not silently the last one
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "--fleet", str(bad)],
                       capture_output=True, text=True, timeout=30)
    assert (r.returncode, r.stderr) == (2, f"sim-bridge: error: {bad}: line 2, column 1: not "
                                        "valid YAML (duplicate key 'count')\n")
    bad.write_bytes(b"\xff\xfe")                            # not text: no traceback
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "--fleet", str(bad)],
                       capture_output=True, text=True, timeout=30)
    assert (r.returncode, r.stderr) == (2, f"sim-bridge: error: {bad}: cannot read fleet file: "
                                        "not UTF-8 text (invalid start byte at byte 0)\n")


def test_bad_flag_is_one_line_error():
    for argv, msg in ((["--vehicles", "abc"], "argument --vehicles: invalid int value: 'abc'"),
                      (["--bogus"], "unrecognized arguments: --bogus")):
        r = subprocess.run([sys.executable, "-m", "sim_bridge", *argv],
                           capture_output=True, text=True, timeout=30)
        assert (r.returncode, r.stdout) == (2, "")
        assert r.stderr == f"sim-bridge: error: {msg} (see sim-bridge --help)\n"


def test_fleet_yaml_mixed_personalities(tmp_path):
    from tests.emulator_process import free_tcp_base, free_udp_base
    udp, tcp = free_udp_base(1), free_tcp_base(1)
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(f"""
speedup: 2
ready_after_s: 0.1
vehicles:
  - {{name: a, autopilot: px4, port: {udp}}}
  - {{name: b, autopilot: ardupilot, sysid: 7, port: {tcp}, offset_m: [10, 0],
      faults: {{loss_out: 0.0}}}}
""")
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--fleet", str(fleet)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        while line and line.strip() != "sim-bridge: ready":
            line = proc.stdout.readline()
        a = Client(f"udpin://127.0.0.1:{udp}", target=1)
        b = Client(f"tcp://127.0.0.1:{tcp}", target=7)
        assert a.recv("HEARTBEAT", 10).autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert b.recv("HEARTBEAT", 10).autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 242, 1e6)
        ha = a.recv("HOME_POSITION", 10)
        hb = b.recv("HOME_POSITION", 10)
        assert hb.latitude > ha.latitude   # 10 m north
        a.close()
        b.close()
        proc.send_signal(2)
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert set(parse_stats(out.splitlines())) == {1, 7}


def test_udp_datagrams_pack_several_frames_within_the_mtu():
    import socket
    with running_sim_bridge(speedup=1, ready_after_s=0.1) as sb:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", sb.udp_port(0)))
        s.settimeout(5)
        sizes, counts = [], []
        try:
            for _ in range(100):
                data = s.recv(65536)
                parser = mavlink.MAVLink(None)
                msgs = parser.parse_buffer(data) or []
                assert all(m.get_type() != "BAD_DATA" for m in msgs)
                sizes.append(len(data))
                counts.append(len(msgs))
        finally:
            s.close()
    assert max(sizes) <= 1400
    assert max(counts) >= 2, "one tick's frames should share a datagram"
    assert sum(counts) >= 100


def test_exit_with_parent_stops_the_emulator_when_its_parent_is_sigkilled():
    # A parent that starts sim-bridge, prints its pid and waits; SIGKILL leaves no cleanup.
    code = ("import subprocess, sys, time\n"
            "p = subprocess.Popen([sys.executable, '-m', 'sim_bridge', '--udp-base', '47999',"
            " '--exit-with-parent'])\n"
            "print(p.pid, flush=True)\n"
            "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    try:
        time.sleep(1.0)
        assert _alive(child), "sim-bridge did not start"
        parent.kill()
        parent.wait()
        deadline = time.monotonic() + 10.0
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(child), "sim-bridge outlived its SIGKILLed parent by 10 s"
    finally:
        if _alive(child):
            os.kill(child, signal.SIGKILL)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (exited, not yet reaped by init) counts as gone.
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False

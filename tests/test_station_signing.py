"""MAVLink 2 signing both ways, against real ``sim-bridge --signing-key`` processes.

- The station's link in ``require`` mode drops spoofed (unsigned, from the vehicle's own peer
  and from a third socket), forged (wrong key, far-future timestamp) and replayed (authentic
  frames sent again) telemetry, counts each reason, and keeps the real stream; the same
  injection without ``require`` does reach the telemetry (the test can fail).
- A signed three-vehicle ``fly`` meets its bars while a real pymavlink client on vehicle b's
  link streams setpoints as the station's sysid (unsigned and wrongly signed): sim-bridge drops
  every one of them; the flight's .tlog rebuilds the same report.
- Key files: group/other-readable, missing or malformed keys are one-line errors that never
  print the key.
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from gcs_formation.emulator import EmulatorProcess, fleet_for, free_udp_ports
from gcs_formation.mavlink.codec import mav
from gcs_formation.mavlink.signing import now_timestamp, write_key_file
from tests.test_station_flight import HOME, finish, gcs, scenario
from tests.udp_relay import UdpRelay

FAR = 1000.0  # the spoofed position (m): far from anything the vehicle reports


def fake_position(*, key: bytes | None = None, timestamp: int | None = None) -> bytes:
    """LOCAL_POSITION_NED from sysid 1 / compid 1 at (1000, 1000, -1000)."""
    enc = mav.MAVLink(None, 1, 1)
    if key is not None:
        enc.signing.secret_key = key
        enc.signing.sign_outgoing = True
        enc.signing.link_id = 0
        enc.signing.timestamp = timestamp if timestamp is not None else now_timestamp()
    msg = mav.MAVLink_local_position_ned_message(1, FAR, FAR, -FAR, 0.0, 0.0, 0.0)
    return bytes(msg.pack(enc))


def fake_heartbeat() -> bytes:
    """An unsigned HEARTBEAT claiming sysid 1 (another mode)."""
    msg = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0,
                                        1 << 16, mav.MAV_STATE_ACTIVE, 3)
    return bytes(msg.pack(mav.MAVLink(None, 1, 1)))


async def _attack(relay: UdpRelay, key: bytes) -> None:
    from gcs_formation.mavlink import Link, Vehicle

    async with Link(f"udpin://127.0.0.1:{relay.station_ports[0]}") as link:
        link.set_signing(1, key, require=True)
        async with Vehicle(link, 1, name="a", autopilot="px4") as v:
            # The vehicle acknowledges our signed SET_MESSAGE_INTERVALs: it accepts our key.
            await v.connect(20)
            await v.wait_for(lambda t: t.local_position is not None, 10, "LOCAL_POSITION_NED")
            seen: list[tuple[float, float, float]] = []

            async def watch() -> None:
                async for lp in v.stream("local_position"):
                    seen.append(lp.pos_ned_m)

            watcher = asyncio.create_task(watch())
            authentic = [f for f in relay.frames(0) if f[2] & 1][:30]
            assert authentic, "no signed frames from the vehicle"
            for _ in range(20):
                relay.inject(0, fake_position())                      # unsigned, same peer
                relay.spoof(0, fake_position())                       # unsigned, third peer
                relay.spoof(0, fake_heartbeat())                      # a second "sysid 1"
                relay.inject(0, fake_position(key=b"\x07" * 32,       # forged, future time
                                              timestamp=now_timestamp() + 10**9))
                await asyncio.sleep(0.02)
            for f in authentic:
                relay.inject(0, f)                                    # replayed, same peer
                relay.spoof(0, f)                                     # replayed, third peer
            await asyncio.sleep(1.0)
            counts = link.signing_rejected(1)
            # The real stream goes on (the forgery's future timestamp did not block it).
            n_before = len(seen)
            await asyncio.sleep(0.5)
            assert len(seen) > n_before + 5, "the authentic stream stopped"
            assert v.connected
            assert all(abs(p[0]) < 100 for p in seen), "a spoofed position got through"
            assert counts["unsigned"] >= 60, counts           # 40 positions + 20 heartbeats
            assert counts["bad_signature"] >= 20, counts
            assert counts["replay"] >= 2 * len(authentic), counts
            # Control: without require, the same unsigned spoof from the vehicle's peer lands.
            link.set_signing(1, key, require=False)
            for _ in range(5):
                relay.inject(0, fake_position())
                await asyncio.sleep(0.02)
            await asyncio.sleep(0.2)
            assert any(abs(p[0] - FAR) < 1e-3 for p in seen), "control: spoof not received"
            watcher.cancel()


@pytest.mark.slow
def test_require_drops_unsigned_forged_and_replayed_telemetry(tmp_path: Path) -> None:
    key = os.urandom(32)
    with UdpRelay(free_udp_ports(1)) as relay:
        fleet = fleet_for(["a"], [[0.0, 0.0, 0.0]], autopilot="px4", home=HOME,
                          udp_ports=relay.vehicle_ports, model="ideal",
                          extra={"ready_after_s": 0.5, "signing_key": key.hex()})
        with EmulatorProcess(fleet, workdir=tmp_path):
            asyncio.run(_attack(relay, key))


async def _two_keys(port: int, keys: list[bytes]) -> None:
    from gcs_formation.mavlink import Link, Vehicle

    async with Link(f"udpin://127.0.0.1:{port}") as link:
        for sysid, key in zip((1, 2), keys, strict=True):
            link.set_signing(sysid, key, require=True)
        async with Vehicle(link, 1, name="a", autopilot="px4") as a, \
                Vehicle(link, 2, name="b", autopilot="px4") as b:
            # Each acknowledges the station's commands: each got packets signed with its key.
            await asyncio.gather(a.connect(20), b.connect(20))
            for v in (a, b):
                await v.wait_for(lambda t: t.local_position is not None, 10, "position")
                ack = await v.request_message(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
                assert ack.result == 0
            assert link.signing_rejected(1) == link.signing_rejected(2) == {
                "unsigned": 0, "bad_signature": 0, "replay": 0}


@pytest.mark.slow
def test_two_vehicles_with_their_own_keys_on_one_link(tmp_path: Path) -> None:
    keys = [os.urandom(32), os.urandom(32)]
    port = free_udp_ports(1)[0]
    fleets = [fleet_for([name], [[0.0, 2.0 * i, 0.0]], autopilot="px4", home=HOME,
                        udp_ports=[port], model="ideal",
                        extra={"ready_after_s": 0.5, "signing_key": key.hex()},
                        vehicle_extra={0: {"sysid": i + 1}})
              for i, (name, key) in enumerate(zip(("a", "b"), keys, strict=True))]
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    with EmulatorProcess(fleets[0], workdir=tmp_path / "a"), \
            EmulatorProcess(fleets[1], workdir=tmp_path / "b"):
        asyncio.run(_two_keys(port, keys))


def _spoofer(port: int, stop: threading.Event, sent: list[int]) -> None:
    """A real pymavlink client on vehicle b's TCP link, streaming 5 m/s setpoints as the
    station (sysid 255, compid 190): half unsigned, half signed with a wrong key."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255,
                                      source_component=190)
    wrong = mav.MAVLink(None, 255, 190)
    wrong.signing.secret_key = b"\x09" * 32
    wrong.signing.sign_outgoing = True
    wrong.signing.timestamp = now_timestamp()
    try:
        while not stop.is_set():
            msg = mav.MAVLink_set_position_target_local_ned_message(
                0, 2, 1, mav.MAV_FRAME_LOCAL_NED, 0x0DC7, 0, 0, 0, 5.0, 0, 0, 0, 0, 0, 0, 0)
            conn.write(msg.pack(conn.mav))
            conn.write(msg.pack(wrong))
            sent[0] += 2
            time.sleep(0.02)
    finally:
        conn.close()


@pytest.mark.slow
def test_signed_flight_meets_its_bars_and_ignores_a_spoofer(tmp_path: Path) -> None:
    path, fleet, urls = scenario(tmp_path, autopilot="ardupilot")
    key = write_key_file(tmp_path / "fleet.key")
    raw = yaml.safe_load(path.read_text())
    raw["station"]["signing"] = {"mode": "require", "key_file": "fleet.key"}
    path.write_text(yaml.safe_dump(raw))
    fleet["signing_key"] = key.secret.hex()
    report, tlog = tmp_path / "report.json", tmp_path / "flight.tlog"
    stop, sent = threading.Event(), [0]
    port_b = int(urls[1].rsplit(":", 1)[1])
    with EmulatorProcess(fleet, workdir=tmp_path) as emu:
        spoofer = threading.Thread(target=_spoofer, args=(port_b, stop, sent), daemon=True)
        spoofer.start()
        try:
            rc, _, err = finish(gcs("fly", str(path), "--speedup", "2", "--start-alt", "2",
                                    "--no-table", "--report", str(report), "--hold", "2",
                                    "--tlog", str(tlog)), 240)
        finally:
            stop.set()
            spoofer.join(timeout=5)
        emu.stop()
    assert rc == 0, err[-3000:]
    assert key.secret.hex() not in err  # never logged
    rep = json.loads(report.read_text())
    assert rep["run"]["completed"] and rep["collisions"] == 0, rep["run"]["events"]
    assert rep["post_avoidance_error_mean_m"] < 0.1
    assert rep["min_separation_m"] > 1.0
    assert all(v["landed"] == "on_ground" and not v["armed"] for v in rep["run"]["vehicles"])
    assert rep["link"]["signing"]["mode"] == "require"
    assert all(sum(c.values()) == 0 for c in rep["link"]["signing"]["rejected"].values())
    # sim-bridge dropped every spoofed setpoint: unsigned and wrongly signed, none applied.
    from tests.emulator_process import parse_stats

    stats = parse_stats(emu.stats_text.splitlines())
    reasons = stats[2]["reasons"]
    assert sent[0] > 200
    assert reasons.get("unsigned", 0) + reasons.get("bad_signature", 0) >= sent[0] - 10, stats
    assert reasons.get("unsigned", 0) > 50 and reasons.get("bad_signature", 0) > 50, stats
    # The .tlog holds the signed frames and rebuilds the same report.
    r = subprocess.run([sys.executable, "-m", "gcs_formation", "report", str(tlog),
                        "--report", str(tmp_path / "rebuilt.json"), "--no-plot"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    rebuilt = json.loads((tmp_path / "rebuilt.json").read_text())
    assert rebuilt["tlog"]["vehicles"]["b"]["signed"] == rebuilt["tlog"]["vehicles"]["b"][
        "messages"] > 100
    for k in ("post_avoidance_error_mean_m", "min_separation_m", "min_obstacle_clearance_m",
              "arrival_time_s", "peak_speed_mps"):
        assert rebuilt[k] == pytest.approx(rep[k], rel=1e-6, abs=1e-9), k
    assert rebuilt["collisions"] == rep["collisions"]


@pytest.mark.parametrize("problem", ["group-readable", "missing", "short"])
def test_bad_key_file_is_one_line_error(tmp_path: Path, problem: str) -> None:
    path, _, _ = scenario(tmp_path)
    keyfile = tmp_path / "k.key"
    secret = "ab" * 32
    if problem != "missing":
        keyfile.write_text(secret if problem != "short" else "abcd")
        os.chmod(keyfile, 0o644 if problem == "group-readable" else 0o600)
    raw = yaml.safe_load(path.read_text())
    raw["station"]["signing"] = {"mode": "require", "key_file": "k.key"}
    path.write_text(yaml.safe_dump(raw))
    r = subprocess.run([sys.executable, "-m", "gcs_formation", "fly", str(path), "--no-tlog"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    line = lines[0]
    assert line.startswith(f"gcs-formation: error: {path}: station.signing.key_file: key file")
    assert str(keyfile) in line and secret not in line
    expect = {"group-readable": "mode 0644", "missing": "No such file",
              "short": "64 hex digits or 32 raw bytes"}[problem]
    assert expect in line, line


def test_signing_config_errors(tmp_path: Path) -> None:
    from gcs_formation.config import parse_config
    from gcs_formation.errors import ConfigError

    raw = yaml.safe_load((Path(__file__).parent / "data" / "station-three.yaml").read_text())
    raw["station"]["signing"] = {"mode": "require"}
    with pytest.raises(ConfigError, match=r"vehicles\[0\]\.signing_key_file: expected a key"):
        parse_config(raw, source=tmp_path / "f.yaml")
    raw["station"]["signing"] = {"mode": "always", "key_file": "k"}
    with pytest.raises(ConfigError, match=r"station\.signing\.mode: expected one of off, sign"):
        parse_config(raw, source=tmp_path / "f.yaml")
    raw["station"]["signing"] = {"mode": "sign"}
    for v in raw["vehicles"]:
        v["signing_key_file"] = f"{v['name']}.key"
    cfg = parse_config(raw, source=tmp_path / "f.yaml")
    assert cfg.vehicles[1].signing_key_file == tmp_path / "b.key"


def test_status_table_shows_signing_drops_only_when_required() -> None:
    from gcs_formation.station.status import format_table

    head = format_table([{"vehicle": "a", "signing_rejected": 7}]).splitlines()
    assert head[0].split()[-1] == "SIG-DROPPED" and head[1].split()[-1] == "7"
    assert "SIG-DROPPED" not in format_table([{"vehicle": "a"}])


def _inject(relay: UdpRelay, stop: threading.Event, sent: list[int]) -> None:
    """Into vehicle a's link, from its own peer, every 20 ms: an unsigned and a forged
    spoofed position, and an authentic frame of a seen 1-2 s before (a replay)."""
    while not stop.is_set():
        relay.inject(0, fake_position())
        relay.inject(0, fake_position(key=b"\x05" * 32))
        old = [f for f in relay.frames(0) if f[2] & 1]
        if len(old) > 100:
            relay.inject(0, old[0])
        sent[0] += 1
        time.sleep(0.02)


@pytest.mark.slow
def test_signed_flight_drops_injected_telemetry_and_reports_it(tmp_path: Path) -> None:
    raw = yaml.safe_load((Path(__file__).parent / "data" / "station-three.yaml").read_text())
    ports = free_udp_ports(3)
    for v, port in zip(raw["vehicles"], ports, strict=True):
        v["url"] = f"udpin://127.0.0.1:{port}"
    key = write_key_file(tmp_path / "fleet.key")
    raw["station"]["signing"] = {"mode": "require", "key_file": "fleet.key"}
    path = tmp_path / "flight.yaml"
    path.write_text(yaml.safe_dump(raw))
    report = tmp_path / "report.json"
    stop, sent = threading.Event(), [0]
    with UdpRelay(ports) as relay:
        fleet = fleet_for([v["name"] for v in raw["vehicles"]],
                          [v["start_m"] for v in raw["vehicles"]], autopilot="px4", home=HOME,
                          udp_ports=relay.vehicle_ports, model="calibrated",
                          extra={"ready_after_s": 1.0, "signing_key": key.secret.hex()})
        with EmulatorProcess(fleet, workdir=tmp_path):
            p = gcs("fly", str(path), "--start-alt", "2", "--no-table", "--report",
                    str(report), "--hold", "2", "--tlog", str(tmp_path / "flight.tlog"))
            attacker = threading.Thread(target=_inject, args=(relay, stop, sent), daemon=True)
            attacker.start()
            try:
                rc, _, err = finish(p, 240)
            finally:
                stop.set()
                attacker.join(timeout=5)
    assert rc == 0, err[-3000:]
    rep = json.loads(report.read_text())
    assert rep["run"]["completed"] and rep["collisions"] == 0, rep["run"]["events"]
    assert rep["min_separation_m"] > 1.0 and rep["post_avoidance_error_mean_m"] < 0.3
    assert rep["peak_speed_mps"] < 3.0 + 1e-6  # no spoofed 1000 m position was used
    assert all(v["landed"] == "on_ground" and not v["armed"] for v in rep["run"]["vehicles"])
    rejected = rep["link"]["signing"]["rejected"]
    assert sent[0] > 100
    # (the attacker goes on for a moment after the station has closed its links)
    assert rejected["a"]["unsigned"] >= 0.9 * sent[0], rejected
    assert rejected["a"]["bad_signature"] >= 0.9 * sent[0], rejected
    assert rejected["a"]["replay"] > 50, rejected
    assert sum(rejected["b"].values()) == sum(rejected["c"].values()) == 0
    assert any(e.split(" ", 1)[1].startswith("a: signing: dropped")
               for e in rep["run"]["events"]), rep["run"]["events"]
    assert "a: signing: dropped" in err  # the progress line

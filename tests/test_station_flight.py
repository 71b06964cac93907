"""The station end to end against real ``sim-bridge`` processes (a separate process each).

A reduced scenario (tests/data/station-three.yaml: three vehicles, one leg). The emulator runs
the ``ideal`` response model for ArduPilot so that these tests check the station's wiring
(frames, ages, mission steps, safety) rather than the models' tuning; PX4 flies its calibrated
model (loop-design's PX4 profile feeds forward that airframe's drag, which the ideal model has
not).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from gcs_formation.cli.fly import EXIT_LOST
from gcs_formation.emulator import (
    EmulatorProcess,
    fleet_for,
    free_tcp_base,
    free_udp_ports,
    station_urls,
)

DATA = Path(__file__).parent / "data" / "station-three.yaml"
HOME = (47.397742, 8.545594, 488.0)


def scenario(tmp: Path, *, autopilot: str = "ardupilot", stale_after_s: float = 1.0,
             speedup: float = 2.0, faults: dict[int, dict[str, Any]] | None = None,
             n: int = 3, model: str = "ideal") -> tuple[Path, dict[str, Any], list[str]]:
    """Write the flight YAML (free ports) and the emulator fleet for it."""
    raw = yaml.safe_load(DATA.read_text())
    raw["vehicles"] = raw["vehicles"][:n]
    base = free_tcp_base(n)
    ports = free_udp_ports(n)
    urls = station_urls(n, autopilot=autopilot, tcp_base=base, udp_ports=ports)
    for v, url in zip(raw["vehicles"], urls, strict=True):
        v["url"] = url
        v["autopilot"] = autopilot
    raw["station"]["stale_after_s"] = stale_after_s
    path = tmp / "flight.yaml"
    path.write_text(yaml.safe_dump(raw))
    starts = [v["start_m"] for v in raw["vehicles"]]
    fleet = fleet_for([v["name"] for v in raw["vehicles"]], starts, autopilot=autopilot,
                      home=HOME, tcp_base=base, udp_ports=ports, speedup=speedup, model=model,
                      extra={"ready_after_s": 1.0},
                      vehicle_extra={i: {"faults": f} for i, f in (faults or {}).items()})
    return path, fleet, urls


def gcs(*args: str, **kw: Any) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "gcs_formation", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            **kw)


def finish(p: subprocess.Popen[str], timeout: float) -> tuple[int, str, str]:
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
        pytest.fail(f"gcs-formation did not finish in {timeout} s:\n{err[-3000:]}")
    return p.returncode, out, err


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_short_formation_flight_end_to_end(tmp_path: Path, autopilot: str) -> None:
    # PX4's loop profile feeds forward the calibrated PX4 airframe's drag: fly that model.
    path, fleet, _ = scenario(tmp_path, autopilot=autopilot,
                              model="calibrated" if autopilot == "px4" else "ideal")
    report = tmp_path / "report.json"
    with EmulatorProcess(fleet, workdir=tmp_path):
        rc, out, err = finish(gcs("fly", str(path), "--speedup", "2", "--start-alt", "2",
                                  "--no-table", "--report", str(report), "--hold", "2"), 240)
    assert rc == 0, err[-3000:]
    rep = json.loads(report.read_text())
    assert rep["run"]["completed"], rep["run"]["events"]
    assert rep["collisions"] == 0
    assert rep["arrival_time_s"] is not None
    assert rep["min_separation_m"] > 1.0  # slots are 1.5 m apart
    # A wiring error (frames, signs, ages) shows as metres; this short, fast leg (1.4 m/s peak)
    # is not the accuracy test (the demo is: docs/station.md).
    assert rep["post_avoidance_error_mean_m"] < (0.1 if autopilot == "ardupilot" else 0.3)
    assert rep["peak_speed_mps"] < 3.0 + 1e-6  # limits.speed_mps
    assert all(v["landed"] == "on_ground" and not v["armed"] for v in rep["run"]["vehicles"])
    link = rep["link"]
    assert link["ticks"] > 100 and link["setpoints_sent"] > 300
    for key in ("telemetry_age_p99_s", "jitter_p99_s", "overruns", "packets_lost"):
        assert key in link
    assert "arrival_time_s" in out  # the metrics table


@pytest.mark.slow
def test_link_cut_takes_the_vehicle_out_and_the_others_hold(tmp_path: Path) -> None:
    # Real time (speedup 1) so that 0.4 s is 0.4 s; the cut is mid-formation (sim time).
    path, fleet, _ = scenario(tmp_path, stale_after_s=0.4, speedup=1.0,
                              faults={1: {"cut_at_s": 13.0}})
    report = tmp_path / "report.json"
    with EmulatorProcess(fleet, workdir=tmp_path):
        rc, _, err = finish(gcs("fly", str(path), "--start-alt", "2", "--no-table",
                                "--report", str(report), "--duration", "15",
                                "--hold-on-loss", "2"), 240)
    assert rc == EXIT_LOST, err[-3000:]
    rep = json.loads(report.read_text())
    events = rep["link"]["stale_events"]
    assert [e["vehicle"] for e in events] == ["b"], rep["run"]["events"]
    # Out of the formation 0.4 s + at most a tick after its last telemetry: within 0.5 s.
    assert 0.4 < events[0]["age_s"] <= 0.5, events
    assert rep["run"]["lost"] == ["b"]
    text = "\n".join(rep["run"]["events"])
    assert "formation started" in text.split("b: out of the formation")[0], text
    assert "formation holding: b out of the formation" in text
    # The others stayed in the formation, safely apart, and landed.
    others = [v for v in rep["run"]["vehicles"] if v["vehicle"] != "b"]
    assert all(v["landed"] == "on_ground" and not v["armed"] for v in others)
    assert rep["collisions"] == 0 and rep["min_separation_m"] > 1.0


@pytest.mark.slow
def test_ctrl_c_in_flight_leaves_every_vehicle_holding_or_landing(tmp_path: Path) -> None:
    from pymavlink import mavutil

    path, fleet, urls = scenario(tmp_path)
    with EmulatorProcess(fleet, workdir=tmp_path):
        p = gcs("fly", str(path), "--speedup", "2", "--start-alt", "2", "--no-table")
        lines: list[str] = []
        try:
            assert p.stderr is not None
            deadline = time.monotonic() + 180
            for line in p.stderr:
                lines.append(line)
                if "formation started" in line:
                    break
                assert time.monotonic() < deadline, "".join(lines)
            time.sleep(1.0)  # in formation flight
            p.send_signal(signal.SIGINT)
            _, rest = p.communicate(timeout=180)
        finally:
            if p.poll() is None:
                p.kill()
                p.communicate()
        err = "".join(lines) + rest
        assert p.returncode == 130, err[-3000:]
        assert "interrupted: every vehicle holds, then lands" in err
        # An independent observer on each vehicle's own port: LAND mode, or down and disarmed.
        for sysid, url in enumerate(urls, start=1):
            conn = mavutil.mavlink_connection(url.replace("tcp://", "tcp:"), source_system=250)
            try:
                hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=15)
                while hb is not None and hb.get_srcSystem() != sysid:
                    hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=15)
                assert hb is not None, f"no heartbeat from sysid {sysid}"
                armed = bool(hb.base_mode & 128)
                assert hb.custom_mode == 9 or not armed, (sysid, hb.custom_mode, armed)
            finally:
                conn.close()


@pytest.mark.slow
def test_mixed_fleet_flies_each_vehicles_own_profile(tmp_path: Path) -> None:
    """PX4 and ArduPilot vehicles in one formation (one sim-bridge, one personality per
    vehicle): each gets its own autopilot's mode switch and profile (drag feed-forward for
    PX4, ArduPilot's guidance acceleration cap), and the formation flies and lands."""
    raw = yaml.safe_load(DATA.read_text())
    kinds = ["px4", "ardupilot", "px4"]
    ports, base = free_udp_ports(3), free_tcp_base(3)
    vehicles = []
    for i, (v, kind) in enumerate(zip(raw["vehicles"], kinds, strict=True)):
        port = ports[i] if kind == "px4" else base + 10 * i
        v["autopilot"] = kind
        v["url"] = (f"udpin://127.0.0.1:{port}" if kind == "px4" else f"tcp://127.0.0.1:{port}")
        vehicles.append({"name": v["name"], "sysid": v["sysid"], "autopilot": kind,
                         "link": "udp" if kind == "px4" else "tcp", "port": port,
                         "offset_m": [float(v["start_m"][1]), float(v["start_m"][0])]})
    path = tmp_path / "flight.yaml"
    path.write_text(yaml.safe_dump(raw))
    fleet = {"home": list(HOME), "model": "calibrated", "speedup": 2.0, "ready_after_s": 1.0,
             "vehicles": vehicles}
    report = tmp_path / "report.json"
    with EmulatorProcess(fleet, workdir=tmp_path):
        rc, _, err = finish(gcs("fly", str(path), "--speedup", "2", "--start-alt", "2",
                                "--no-table", "--report", str(report), "--hold", "2"), 240)
    assert rc == 0, err[-3000:]
    rep = json.loads(report.read_text())
    assert rep["settings"]["autopilots"] == {"a": "px4", "b": "ardupilot", "c": "px4"}
    # WPNAV_ACCEL read from the ArduPilot vehicle (250 cm/s^2), its model capped at 90 % of it.
    assert rep["settings"]["guidance_accel_mps2"] == {"a": None, "b": 2.5, "c": None}
    caps = rep["settings"]["model_accel_cap_mps2"]
    assert caps["b"] == pytest.approx(2.25) and caps["a"] == caps["c"] == raw["limits"][
        "accel_mps2"]
    assert rep["run"]["completed"], rep["run"]["events"]
    assert not rep["safety"]["events"], rep["safety"]
    assert rep["collisions"] == 0 and rep["min_separation_m"] > 1.0
    assert rep["post_avoidance_error_mean_m"] < 0.3
    assert all(v["landed"] == "on_ground" and not v["armed"] for v in rep["run"]["vehicles"])


@pytest.mark.slow
def test_an_unreachable_target_is_said_and_the_formation_holds(tmp_path: Path) -> None:
    """Issue 8: a target inside an obstacle is reported at the start and the formation holds
    where it is; it never wanders towards the obstacle."""
    path, fleet, _ = scenario(tmp_path)
    raw = yaml.safe_load(path.read_text())
    raw["obstacles"].append({"center_m": raw["leader"]["target_m"], "radius_m": 0.8})
    path.write_text(yaml.safe_dump(raw))
    report = tmp_path / "report.json"
    with EmulatorProcess(fleet, workdir=tmp_path):
        rc, _, err = finish(gcs("fly", str(path), "--speedup", "2", "--start-alt", "2",
                                "--no-table", "--report", str(report), "--duration", "6"), 240)
    assert rc == 0, err[-3000:]
    assert "is inside obstacle 1" in err and "formation holding: target unreachable" in err
    rep = json.loads(report.read_text())
    kinds = [e["kind"] for e in rep["link"]["escape_events"]]
    assert kinds == ["escape_unreachable"], rep["link"]["escape_events"]
    assert rep["arrival_time_s"] is None and rep["collisions"] == 0
    assert all(v["landed"] == "on_ground" and not v["armed"] for v in rep["run"]["vehicles"])


def _touchdown_en(truth: Path) -> dict[int, np.ndarray]:
    """Every vehicle's last true plan-view position, east/north metres from vehicle 1's home
    (flat earth: the homes are metres apart)."""
    data = np.load(truth)
    lat0, lon0 = float(data["home_lat_deg"][0]), float(data["home_lon_deg"][0])
    out = {}
    for sysid, lat, lon in zip(data["home_sysid"], data["home_lat_deg"], data["home_lon_deg"],
                               strict=True):
        rows = data["sysid"] == sysid
        home = np.array([np.radians(lon - lon0) * np.cos(np.radians(lat0)),
                         np.radians(lat - lat0)]) * 6_378_137.0
        out[int(sysid)] = home + np.array([data["e_m"][rows][-1], data["n_m"][rows][-1]])
    return out


@pytest.mark.slow
def test_a_planned_landing_spreads_slots_stacked_in_altitude_apart(tmp_path: Path) -> None:
    # b's slot is 0.3 m from a's in plan view, 0.8 m above it: landed in place they would
    # touch down 0.3 m apart; the landing spacing (3 × 0.2 m) spreads them first.
    path, fleet, _ = scenario(tmp_path)
    raw = yaml.safe_load(path.read_text())
    raw["vehicles"][1]["offset_m"] = [0.3, 0.0, 0.8]
    path.write_text(yaml.safe_dump(raw))
    report, truth = tmp_path / "report.json", tmp_path / "truth.npz"
    with EmulatorProcess(fleet, workdir=tmp_path, truth=truth):
        rc, _, err = finish(gcs("fly", str(path), "--speedup", "2", "--start-alt", "2",
                                  "--no-table", "--report", str(report), "--hold", "1"), 240)
    assert rc == 0, err[-3000:]
    rep = json.loads(report.read_text())
    assert rep["run"]["completed"], rep["run"]["events"]
    assert any("spreading the footprint to 0.6 m" in e for e in rep["run"]["events"]), \
        rep["run"]["events"]
    assert all(v["landed"] == "on_ground" and not v["armed"] for v in rep["run"]["vehicles"])
    down = _touchdown_en(truth)
    pairs = [float(np.linalg.norm(down[i] - down[j])) for i, j in ((1, 2), (1, 3), (2, 3))]
    # The ideal model lands straight down: each touchdown within a few cm of its spread slot.
    assert min(pairs) > 0.55, pairs

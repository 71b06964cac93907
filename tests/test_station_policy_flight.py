"""The safety policy (docs/safety.md) provoked against real ``sim-bridge`` processes: each case
with its event and its action, on the three-vehicle scenario (tests/data/station-three.yaml).

* geofence: b's slot outside the fence → geofence breach, b held, everything lands;
* leader stall: the target outside the fence, so the clipped reference stops short of it →
  the formation holds, then lands;
* position jump: b's estimate jumps 2 m (emulator fault) → b out at the jumped sample, held
  where it physically is (its true track barely moves);
* battery low: c's battery drops to 12 % (emulator fault) → c out of the formation, landing;
* lost vehicle: b's link cut for good → out within 0.5 s of the cut (fault time vs event time
  on one clock: the flight log's sample times), its GCS-loss failsafe (set by the station to
  LAND) lands it;
* vehicle leaves its setpoint mode (emulator fault): out within 0.5 s of the switch;
* lost operator (``run`` + ``gcs-formation heartbeat``): no landing while the heartbeat runs,
  every vehicle lands once it stops.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs_formation.cli.fly import EXIT_LOST, EXIT_SAFETY
from gcs_formation.emulator import EmulatorProcess
from tests.test_station_safety_flight import all_landed, flight, fly, safety_events

os.environ["MAVLINK20"] = "1"


def fault_to_event_s(log: Path, fault_sim_s: float, event_t_s: float, healthy: int = 0) -> float:
    """Station seconds from a fault (emulator sim time) to an event (station time), on one
    clock: the flight log's ticks pair station times with a healthy vehicle's sample times."""
    data = np.load(log)
    t = data["times_s"] + float(data["t0_s"])
    vt = data["vehicle_time_s"][:, healthy]
    ok = np.isfinite(vt)
    # Each sample is received a few ms after it was taken: the median pairing is the clock
    # offset (plus the telemetry's usual age, which makes the figure an upper bound).
    offset = float(np.median(t[ok] - vt[ok]))
    return event_t_s - (fault_sim_s + offset)


def truth_track(path: Path, sysid: int) -> dict[str, np.ndarray]:
    import csv

    with path.open() as fh:
        rows = [r for r in csv.DictReader(fh) if int(r["sysid"]) == sysid]
    return {k: np.array([float(r[k]) for r in rows])
            for k in ("t_s", "n_m", "e_m", "d_m", "armed", "custom_mode")}


@pytest.mark.slow
def test_geofence_breach_holds_the_vehicle_outside_then_all_land(tmp_path: Path) -> None:
    def fence(raw: dict[str, Any]) -> None:
        # Common frame, not shifted: b's slot (x = 1.5) is beyond max x.
        raw["geofence"] = {"kind": "box", "min_m": [-3.0, -3.0, 0.5], "max_m": [0.9, 5.0, 8.0]}

    path, fleet, _ = flight(tmp_path, autopilot="ardupilot", mutate=fence)
    rep, err = fly(tmp_path, path, fleet, "--duration", "5", expect_rc=EXIT_SAFETY)
    assert safety_events(rep)[:1] == [("geofence", ("b",))], err[-3000:]
    ev = rep["safety"]["events"][0]
    assert ev["value"] > 0.0
    text = "\n".join(rep["run"]["events"])
    assert "safety: geofence: b 0." in text and "m outside the geofence (box); the formation " \
        "holds, b out of it, commanding hold" in text, text
    assert all_landed(rep)


@pytest.mark.slow
def test_leader_stall_holds_the_formation(tmp_path: Path) -> None:
    def unreachable_target(raw: dict[str, Any]) -> None:
        # The reference is clipped so every slot stays 1 m inside the fence
        # (LoopSettings.fence_margin_m): b's slot holds it at x = 0, 3 m short of the target.
        raw["geofence"] = {"kind": "box", "min_m": [-3.0, -3.0, 0.5], "max_m": [2.5, 5.0, 8.0]}
        raw["safety"] = {"leader_stall_s": 3.0}

    path, fleet, _ = flight(tmp_path, autopilot="ardupilot", mutate=unreachable_target)
    rep, err = fly(tmp_path, path, fleet, "--duration", "30", expect_rc=EXIT_SAFETY)
    assert safety_events(rep) == [("leader_stall", ())], err[-3000:]
    ev = rep["safety"]["events"][0]
    assert ev["value"] < 0.1 and ev["bound"] == 0.1
    text = "\n".join(rep["run"]["events"])
    pattern = (r"safety: leader_stall: the leader reference came 0\.\d\d\d m closer to its "
               r"target in 3 s \(< 0\.1 m; safety\.leader_stall_s\), 3\.\d\d m from it")
    assert re.search(pattern, text), text
    assert "the formation is stuck; the formation holds" in text, text
    assert "safety event: holding 1 s, then landing" in text
    assert all_landed(rep)


@pytest.mark.slow
def test_position_jump_takes_the_vehicle_out_where_it_is(tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    path, fleet, _ = flight(tmp_path, autopilot="ardupilot", mutate=lambda raw: None,
                            faults={1: {"jump_at_s": 11.0, "jump_north_m": 2.0}})
    rep, err = fly(tmp_path, path, fleet, "--duration", "8", truth=truth,
                   expect_rc=EXIT_SAFETY)
    assert safety_events(rep)[:1] == [("jump", ("b",))], err[-3000:]
    ev = rep["safety"]["events"][0]
    assert 1.8 < ev["value"] < 2.2 and ev["bound"] == 1.0
    text = "\n".join(rep["run"]["events"])
    assert "safety: b's position jumped 2.0" in text and "GPS glitch or estimator reset; " \
        "out of the formation, commanding hold" in text, text
    # Held where it physically is: its true track moved little after the jump.
    b = truth_track(truth, 2)
    after = (b["t_s"] > 11.0) & (b["t_s"] < 13.0)
    spread = np.ptp(b["n_m"][after])
    assert spread < 0.3, spread
    assert all_landed(rep)


@pytest.mark.slow
def test_battery_low_lands_the_vehicle(tmp_path: Path) -> None:
    path, fleet, _ = flight(tmp_path, autopilot="ardupilot", mutate=lambda raw: None,
                            faults={2: {"battery_at_s": 11.0, "battery_pct": 12.0}})
    rep, err = fly(tmp_path, path, fleet, "--duration", "8", expect_rc=EXIT_SAFETY)
    assert safety_events(rep)[:1] == [("battery_low", ("c",))], err[-3000:]
    ev = rep["safety"]["events"][0]
    assert ev["value"] == 12.0 and ev["bound"] == 20.0
    text = "\n".join(rep["run"]["events"])
    assert ("safety: battery_low: c battery at 12 % (< safety.battery_low_pct 20 %); out of "
            "the formation, landing it") in text, text
    assert all_landed(rep)


@pytest.mark.slow
def test_lost_vehicle_is_out_within_half_a_second_and_lands_by_its_failsafe(
        tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    log = tmp_path / "log.npz"

    def fast_stale(raw: dict[str, Any]) -> None:
        raw["station"]["stale_after_s"] = 0.4
        raw["safety"] = {"lost_link_failsafe": "land"}

    # Real time: a 0.4 s staleness is 0.2 s of wall time at speedup 2, too tight on a loaded
    # machine. The cut is mid-formation (sim time).
    path, fleet, _ = flight(tmp_path, autopilot="ardupilot", mutate=fast_stale,
                            faults={1: {"cut_at_s": 9.0}}, speedup=1.0)
    rep, err = fly(tmp_path, path, fleet, "--duration", "6", "--log", str(log), truth=truth,
                   speedup=1.0, expect_rc=EXIT_LOST)
    text = "\n".join(rep["run"]["events"])
    assert "lost-link failsafe set to land: a FS_GCS_ENABLE 5 after FS_GCS_TIMEOUT 5 s" in text
    stale = rep["link"]["stale_events"]
    assert [e["vehicle"] for e in stale] == ["b"], err[-3000:]
    delay = fault_to_event_s(log, 9.0, stale[0]["t_s"])
    assert 0.3 < delay <= 0.5, delay
    # Its own GCS-loss failsafe (FS_GCS_ENABLE 5: LAND) brought it down, disarmed.
    b = truth_track(truth, 2)
    landing = b["custom_mode"] == 9
    assert landing.any(), "b never switched to LAND"
    # FS_GCS_TIMEOUT (5 s) after the last station HEARTBEAT (1 Hz) before the cut.
    assert 12.9 < b["t_s"][np.argmax(landing)] < 14.6
    assert b["armed"][-1] == 0 and b["d_m"][-1] > -0.1


@pytest.mark.slow
def test_vehicle_leaving_offboard_is_out_within_half_a_second(tmp_path: Path) -> None:
    log = tmp_path / "log.npz"
    path, fleet, _ = flight(tmp_path, autopilot="px4", mutate=lambda raw: None,
                            faults={1: {"leave_mode_at_s": 11.0}})
    rep, err = fly(tmp_path, path, fleet, "--duration", "8", "--log", str(log),
                   expect_rc=EXIT_SAFETY)
    assert safety_events(rep)[:1] == [("mode", ("b",))], err[-3000:]
    ev = rep["safety"]["events"][0]
    assert ev["mode"] == "AUTO.LOITER"
    delay = fault_to_event_s(log, 11.0, ev["t_s"])
    # The clock pairing is good to about one telemetry period (10 ms station at speedup 2): a
    # detection at the very next HEARTBEAT can come out a fraction of a millisecond "early".
    assert -0.02 < delay <= 0.5, delay
    assert all_landed(rep)


@pytest.mark.slow
def test_lost_operator_lands_every_vehicle(tmp_path: Path) -> None:
    from tests.test_cli_operator import op

    def watched(raw: dict[str, Any]) -> None:
        raw["safety"] = {"operator_timeout_s": 3.0}

    path, fleet, _ = flight(tmp_path, autopilot="ardupilot", mutate=watched)
    sock = tmp_path / "gcs.sock"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with EmulatorProcess(fleet, workdir=tmp_path):
        station = subprocess.Popen(
            [sys.executable, "-m", "gcs_formation", "run", str(path), "--socket", str(sock),
             "--speedup", "2", "--start-alt", "2", "--no-table"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        beat = None
        try:
            deadline = time.monotonic() + 90
            while not sock.exists():
                assert station.poll() is None, station.communicate()[1][-2000:]
                assert time.monotonic() < deadline, "station never served its socket"
                time.sleep(0.2)
            assert op(sock, "arm")[0] == 0
            assert op(sock, "takeoff")[0] == 0
            beat = subprocess.Popen(
                [sys.executable, "-m", "gcs_formation", "heartbeat", "--every", "0.3",
                 "--socket", str(sock)], env=env)
            rc, out, err = op(sock, "start")
            assert rc == 0, out + err
            time.sleep(3.0)   # 6 station s, twice the timeout: the heartbeat keeps it flying
            status = json.loads(op(sock, "status", "--json")[1])["status"]
            assert status["state"] == "formation", status
            assert not any("operator_lost" in e for e in status["events"]), status["events"]
            beat.send_signal(signal.SIGINT)
            assert beat.wait(timeout=10) == 130
            deadline = time.monotonic() + 60
            while True:
                status = json.loads(op(sock, "status", "--json")[1])["status"]
                if all(v["landed"] == "on_ground" and not v["armed"]
                       for v in status["vehicles"]):
                    break
                assert time.monotonic() < deadline, status
                time.sleep(0.5)
            text = "\n".join(status["events"])
            assert "safety: operator_lost: no operator heartbeat for 3.0" in text, text
            assert "; landing every vehicle" in text
        finally:
            if beat is not None and beat.poll() is None:
                beat.kill()
            if station.poll() is None:
                station.send_signal(signal.SIGINT)
            try:
                station.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                station.kill()
                station.communicate()

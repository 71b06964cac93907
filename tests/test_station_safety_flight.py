"""The safety supervisor against real ``sim-bridge`` processes: a fault that provokes each
breach, and the action it must trigger (issue 7 item 4).

Each test flies ``gcs-formation fly`` (a subprocess) on a variant of the station's reduced
three-vehicle scenario (tests/data/station-three.yaml) made to break one limit:

* separation: b's slot 0.3 m from a's with a 0.6 m collision distance → the formation holds,
  a and b hover (out of the formation), everything lands after ``--hold-on-loss``;
* obstacle, then separation: c takes off inside an obstacle (first breach: c out, hold) while
  b closes on a (second breach) → every vehicle lands;
* speed: another ground station streams 3 m/s velocity setpoints to b (limit 1 m/s);
* formation error: b starts 1.5 m from its slot with ``formation_error_max_m`` 0.3;
* mode: another ground station switches b to LOITER (both personalities) → b out at once, not
  commanded any more;
* tracking: b's position estimate freezes mid-flight (emulator fault) → b out.

The emulator runs its ``ideal`` model for ArduPilot, the calibrated one for PX4 (as in
tests/test_station_flight.py), at ``--speedup 2``.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from gcs_formation.cli.fly import EXIT_SAFETY
from gcs_formation.emulator import (
    EmulatorProcess,
    fleet_for,
    free_tcp_base,
    free_udp_ports,
    station_urls,
)
from tests.test_station_flight import DATA, HOME, gcs

os.environ["MAVLINK20"] = "1"

SPEEDUP = 2.0


def flight(tmp: Path, *, autopilot: str, mutate: Callable[[dict[str, Any]], None],
           faults: dict[int, dict[str, Any]] | None = None, speedup: float = SPEEDUP
           ) -> tuple[Path, dict[str, Any], list[str]]:
    """station-three changed by ``mutate`` (free ports), and the emulator fleet for it."""
    raw = yaml.safe_load(DATA.read_text())
    n = len(raw["vehicles"])
    base, ports = free_tcp_base(n), free_udp_ports(n)
    urls = station_urls(n, autopilot=autopilot, tcp_base=base, udp_ports=ports)
    for v, url in zip(raw["vehicles"], urls, strict=True):
        v["url"], v["autopilot"] = url, autopilot
    raw["station"]["stale_after_s"] = 1.0
    mutate(raw)
    path = tmp / "flight.yaml"
    path.write_text(yaml.safe_dump(raw))
    fleet = fleet_for([v["name"] for v in raw["vehicles"]], [v["start_m"] for v in raw["vehicles"]],
                      autopilot=autopilot, home=HOME, tcp_base=base, udp_ports=ports,
                      speedup=speedup, model="calibrated" if autopilot == "px4" else "ideal",
                      extra={"ready_after_s": 1.0},
                      vehicle_extra={i: {"faults": f} for i, f in (faults or {}).items()})
    return path, fleet, urls


def fly(tmp: Path, path: Path, fleet: dict[str, Any], *args: str,
        on_line: Callable[[str, EmulatorProcess], None] | None = None,
        timeout_s: float = 240.0, truth: Path | None = None,
        speedup: float = SPEEDUP, expect_rc: int = 0) -> tuple[dict[str, Any], str]:
    """Fly ``path`` against the fleet; ``on_line(line, emu)`` sees each stderr line as it
    comes; ``truth``: the emulator's truth file; ``expect_rc``: the exit status the mission
    must end with (``cli.fly.EXIT_*``), its reason on the last line. Returns the report and
    the whole stderr."""
    report = tmp / "report.json"
    lines: list[str] = []
    with EmulatorProcess(fleet, workdir=tmp, truth=truth) as emu:
        p = gcs("fly", str(path), "--speedup", str(speedup), "--start-alt", "2", "--no-table",
                "--report", str(report), "--hold-on-loss", "1", *args)
        try:
            assert p.stderr is not None
            timer = threading.Timer(timeout_s, p.kill)
            timer.start()
            try:
                for line in p.stderr:
                    lines.append(line)
                    if on_line is not None:
                        on_line(line, emu)
            finally:
                timer.cancel()
            p.wait(timeout=30)
        finally:
            if p.poll() is None:
                p.kill()
                p.communicate()
    err = "".join(lines)
    assert p.returncode == expect_rc, f"exit {p.returncode}, expected {expect_rc}\n{err[-4000:]}"
    assert lines and lines[-1].rstrip().endswith(f"(exit {expect_rc})"), lines[-1:]
    return json.loads(report.read_text()), err


def all_landed(rep: dict[str, Any]) -> bool:
    """Every vehicle down and disarmed, and every hold / land the station commanded accepted."""
    failed = [e for e in rep["run"]["events"] if "failed" in e]
    return not failed and all(v["landed"] == "on_ground" and not v["armed"]
                              for v in rep["run"]["vehicles"])


def safety_events(rep: dict[str, Any]) -> list[tuple[str, tuple[str, ...]]]:
    return [(e["kind"], tuple(e["vehicles"])) for e in rep["safety"]["events"]]


class Intruder:
    """Another ground station (pymavlink, sysid 250) talking to one emulated vehicle, on the
    vehicle's own endpoint: its TCP server (ArduPilot) or its UDP port (PX4)."""

    def __init__(self, emu: EmulatorProcess, name: str, autopilot: str, url: str):
        from pymavlink import mavutil

        if autopilot == "ardupilot":
            conn = "tcp:" + url.removeprefix("tcp://")
        else:
            # "sim-bridge: vehicle b sysid 2 px4 udp 127.0.0.1:PORT -> ..."
            line = next(ln for ln in emu.lines if f"vehicle {name} sysid" in ln)
            port = re.search(r"udp [\d.]+:(\d+) ->", line).group(1)  # type: ignore[union-attr]
            conn = f"udpout:127.0.0.1:{port}"
        self.m = mavutil.mavlink_connection(conn, source_system=250, source_component=190)
        self.mav = self.m.mav
        self.stop = threading.Event()
        self.thread: threading.Thread | None = None

    def set_mode(self, autopilot: str) -> None:
        from pymavlink import mavutil

        mav = mavutil.mavlink
        self.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        # PX4 AUTO.LOITER (main 4, sub 3); ArduPilot LOITER (5).
        params = (1, 4, 3) if autopilot == "px4" else (1, 5, 0)
        for _ in range(3):  # COMMAND_LONG over UDP: resend, the mode is idempotent
            self.mav.command_long_send(2, 1, mav.MAV_CMD_DO_SET_MODE, 0, *params, 0, 0, 0, 0)
            time.sleep(0.05)

    def stream_velocity(self, east_mps: float, rate_hz: float = 100.0) -> None:
        """Velocity-only setpoints to b (sysid 2) until ``stop`` is set."""
        from pymavlink import mavutil

        mav = mavutil.mavlink

        def run() -> None:
            while not self.stop.is_set():
                self.mav.set_position_target_local_ned_send(
                    0, 2, 1, mav.MAV_FRAME_LOCAL_NED, 0x0DC7, 0, 0, 0, 0.0, east_mps, 0.0,
                    0, 0, 0, 0, 0)
                time.sleep(1.0 / rate_hz)

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        if self.thread is not None:
            self.thread.join(timeout=5)
        self.m.close()


# --------------------------------------------------------------------------- the breaches


@pytest.mark.slow
def test_separation_breach_holds_the_pair_then_everything_lands(tmp_path: Path) -> None:
    def close_slots(raw: dict[str, Any]) -> None:
        raw["vehicles"][1]["offset_m"] = [0.3, 0.0, 0.0]   # starts 1.5 m away, closes on a
        raw["limits"]["collision_distance_m"] = 0.6
        # The safety filter would keep b off a: this is the supervisor's test, the second line
        # of defence when something other than the law (a bad estimate, a gust) closes a pair.
        raw["switches"] = {"safety_filter": False}

    path, fleet, _ = flight(tmp_path, autopilot="ardupilot", mutate=close_slots)
    rep, err = fly(tmp_path, path, fleet, "--duration", "5", expect_rc=EXIT_SAFETY)
    assert safety_events(rep) == [("separation", ("a", "b"))], err[-3000:]
    ev = rep["safety"]["events"][0]
    assert ev["value"] < 0.6 and ev["bound"] == 0.6
    assert rep["safety"]["incidents"] == 1
    text = "\n".join(rep["run"]["events"])
    assert re.search(r"safety: separation: a and b 0\.\d\d m apart \(< "
                     r"limits\.collision_distance_m 0\.6 m\); the formation holds, a, b out of "
                     r"it, commanding hold", text), text
    assert "formation holding: a out of the formation" in text
    assert "safety event: holding 1 s, then landing" in text
    assert [e["kind"] for e in rep["link"]["safety_events"]] == ["separation"]
    assert rep["link"]["stale_events"] == []
    assert all_landed(rep)


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_the_safety_filter_keeps_slots_too_close_apart_so_nothing_breaches(
        tmp_path: Path, autopilot: str) -> None:
    # The previous test's slots (b's 0.3 m from a's, collision distance 0.6 m), filter on: the
    # vehicles, as the emulator flies them, never come closer than the collision distance.
    def close_slots(raw: dict[str, Any]) -> None:
        raw["vehicles"][1]["offset_m"] = [0.3, 0.0, 0.0]
        raw["limits"]["collision_distance_m"] = 0.6

    path, fleet, _ = flight(tmp_path, autopilot=autopilot, mutate=close_slots)
    rep, err = fly(tmp_path, path, fleet, "--duration", "5")
    assert safety_events(rep) == [], err[-3000:]
    assert rep["min_separation_m"] >= 0.6, rep["min_separation_m"]
    assert rep["collisions"] == 0
    assert all_landed(rep)


@pytest.mark.slow
def test_obstacle_then_separation_lands_every_vehicle(tmp_path: Path) -> None:
    def obstacle_and_close_slots(raw: dict[str, Any]) -> None:
        raw["obstacles"] = [{"center_m": [0.0, 1.5, 0.0], "radius_m": 0.5}]  # c's start slot
        raw["vehicles"][1]["offset_m"] = [0.3, 0.0, 0.0]
        raw["limits"]["collision_distance_m"] = 0.6
        raw["switches"] = {"safety_filter": False}   # the supervisor's test, as above

    path, fleet, _ = flight(tmp_path, autopilot="px4", mutate=obstacle_and_close_slots)
    # The first breach holds the formation; b still closes on a during the hold.
    rep, err = fly(tmp_path, path, fleet, "--duration", "5", "--hold-on-loss", "6",
                   expect_rc=EXIT_SAFETY)
    assert safety_events(rep) == [("obstacle", ("c",)), ("separation", ("a", "b"))], \
        err[-3000:]
    assert rep["safety"]["incidents"] == 2
    obstacle = rep["safety"]["events"][0]
    assert obstacle["obstacle"] == 0 and obstacle["value"] < 0.5 and obstacle["bound"] == 0.5
    text = "\n".join(rep["run"]["events"])
    assert re.search(r"safety: obstacle: c 0\.\d\d m inside obstacle 0 \(0\.\d\d m from its "
                     r"centre < radius 0\.5 m\); the formation holds, c out of it", text), text
    assert "safety: separation: a and b" in text and "; landing every vehicle" in text
    assert all_landed(rep)


@pytest.mark.slow
def test_speed_breach_when_another_station_speeds_a_vehicle_up(tmp_path: Path) -> None:
    def slow(raw: dict[str, Any]) -> None:
        raw["limits"]["speed_mps"] = 1.0

    path, fleet, urls = flight(tmp_path, autopilot="ardupilot", mutate=slow)
    intruder: list[Intruder] = []

    def on_line(line: str, emu: EmulatorProcess) -> None:
        if "formation started" in line and not intruder:
            intruder.append(Intruder(emu, "b", "ardupilot", urls[1]))
            intruder[0].stream_velocity(3.0)
        elif "safety:" in line and intruder:
            intruder[0].close()

    try:
        rep, err = fly(tmp_path, path, fleet, "--duration", "8", on_line=on_line,
                       expect_rc=EXIT_SAFETY)
    finally:
        for i in intruder:
            i.close()
    assert safety_events(rep)[:1] == [("speed", ("b",))], err[-3000:]
    ev = rep["safety"]["events"][0]
    assert ev["value"] > 1.1 and ev["bound"] == pytest.approx(1.1)
    text = "\n".join(rep["run"]["events"])
    assert re.search(r"safety: speed: b at \d\.\d\d m/s > 1\.1 m/s \(limits\.speed_mps 1 \+ "
                     r"10 %\); the formation holds, b out of it, commanding hold", text), text
    assert all_landed(rep)


@pytest.mark.slow
def test_formation_error_breach(tmp_path: Path) -> None:
    def far_start(raw: dict[str, Any]) -> None:
        raw["vehicles"][1]["start_m"] = [3.0, 0.0, 0.5]    # its slot is at (1.5, 0, 0.5)
        raw["safety"] = {"formation_error_max_m": 0.3}

    path, fleet, _ = flight(tmp_path, autopilot="ardupilot", mutate=far_start)
    rep, err = fly(tmp_path, path, fleet, "--duration", "5", expect_rc=EXIT_SAFETY)
    assert safety_events(rep) == [("formation_error", ("b",))], err[-3000:]
    ev = rep["safety"]["events"][0]
    assert ev["value"] > 0.3 and ev["bound"] == 0.3
    text = "\n".join(rep["run"]["events"])
    assert re.search(r"safety: formation_error: b \d\.\d\d m from its slot \(> "
                     r"safety\.formation_error_max_m 0\.3 m\); the formation holds, b out", text)
    assert all_landed(rep)


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_vehicle_switched_out_of_its_setpoint_mode_leaves_at_once(tmp_path: Path,
                                                                   autopilot: str) -> None:
    path, fleet, urls = flight(tmp_path, autopilot=autopilot, mutate=lambda raw: None)
    intruder: list[Intruder] = []

    def on_line(line: str, emu: EmulatorProcess) -> None:
        if "formation started" in line and not intruder:
            time.sleep(0.5)
            intruder.append(Intruder(emu, "b", autopilot, urls[1]))
            intruder[0].set_mode(autopilot)

    try:
        rep, err = fly(tmp_path, path, fleet, "--duration", "6", on_line=on_line,
                       expect_rc=EXIT_SAFETY)
    finally:
        for i in intruder:
            i.close()
    mode = "AUTO.LOITER" if autopilot == "px4" else "LOITER"
    assert safety_events(rep) == [("mode", ("b",))], err[-3000:]
    assert rep["safety"]["events"][0]["mode"] == mode
    assert rep["safety"]["incidents"] == 0      # out of the formation, not an escalation
    text = "\n".join(rep["run"]["events"])
    assert (f"safety: b left its setpoint mode (now {mode}): it ignores the setpoints "
            "streamed to it; out of the formation, no longer streamed") in text, text
    assert "formation holding: b out of the formation" in text
    # Nothing commanded b back (its new mode is in charge) until the mission's landing.
    assert "b: hold" not in text
    assert all_landed(rep)


@pytest.mark.slow
def test_vehicle_whose_position_stops_following_leaves(tmp_path: Path) -> None:
    def long_leg(raw: dict[str, Any]) -> None:
        raw["leader"]["target_m"] = [12.0, 12.0, 1.0]   # the formation moves for ~30 s
        # The frozen-estimate check (docs/safety.md) would see this fault first: this test is
        # about the tracking check, which catches a vehicle that stops following for any reason.
        raw["safety"] = {"tracking_error_max_m": 0.3, "tracking_timeout_s": 1.0,
                         "jump_max_m": None}

    # b's reported position freezes at 14 s of sim time (the formation flies from ~5 s to
    # ~19 s of station time; the two clocks differ by the start-up) for 6 s, then comes back.
    path, fleet, _ = flight(tmp_path, autopilot="ardupilot", mutate=long_leg,
                            faults={1: {"freeze_at_s": 14.0, "freeze_for_s": 6.0}})
    rep, err = fly(tmp_path, path, fleet, "--duration", "14", expect_rc=EXIT_SAFETY)
    assert safety_events(rep) == [("tracking", ("b",))], err[-3000:]
    ev = rep["safety"]["events"][0]
    assert ev["value"] > 0.3 and ev["bound"] == 0.3
    text = "\n".join(rep["run"]["events"])
    assert "formation started" in text.split("safety: b not following")[0], text
    assert re.search(r"safety: b not following its setpoints: 0\.\d\d m from its position "
                     r"setpoint for 1 s \(> safety\.tracking_error_max_m 0\.3 m\), moved "
                     r"0\.\d\d m while its slot moved \d\.\d\d m; out of the formation, "
                     r"commanding hold", text), text
    assert all_landed(rep)

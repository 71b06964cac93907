"""``fly``'s exit status (docs/cli.md "Exit status of fly"): every way a mission ends has its
code, its reason on the last line, and the report and the raw log written all the same.

The flights run against real ``sim-bridge`` processes (tests/test_station_safety_flight.py's
rig); the safety-event (3) and lost-vehicle (4) codes are asserted by the flights in
test_station_safety_flight.py and test_station_policy_flight.py, Ctrl-C (130) and a completed
mission (0) by test_station_flight.py. The priority of causes is checked on the pure function.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs_formation.cli.fly import (
    EXIT_COMPLETED,
    EXIT_INTERRUPTED,
    EXIT_LOST,
    EXIT_NOT_ARRIVED,
    EXIT_NOT_LANDED,
    EXIT_REFUSED,
    EXIT_SAFETY,
    mission_exit,
)
from gcs_formation.emulator import EmulatorProcess
from tests.test_station_flight import finish, gcs, scenario
from tests.test_station_safety_flight import all_landed, flight, fly


@pytest.mark.slow
def test_a_refused_takeoff_exits_2_with_report_and_log(tmp_path: Path) -> None:
    # At --start-alt 0 vehicle a's start slot is on the ground: the takeoff step refuses a
    # 0 m climb (below 0.5 m) after every vehicle armed, and the cleanup disarms them.
    path, fleet, _ = flight(tmp_path, autopilot="ardupilot", mutate=lambda raw: None)
    log = tmp_path / "flight.npz"
    rep, err = fly(tmp_path, path, fleet, "--start-alt", "0", "--log", str(log),
                   expect_rc=EXIT_REFUSED)
    last = err.rstrip().splitlines()[-1]
    assert "mission failed: a: takeoff altitude 0.00 m out of 0.5..120 m" in last, last
    assert rep["run"]["completed"] is False
    assert all(v["landed"] == "on_ground" and not v["armed"] for v in rep["run"]["vehicles"])
    with np.load(log) as raw:
        assert raw["positions_m"].shape == (0, 3, 3)    # never formed, written all the same
        assert list(raw["names"]) == ["a", "b", "c"]


@pytest.mark.slow
def test_a_formation_that_does_not_reach_its_target_in_time_exits_5(tmp_path: Path) -> None:
    def far(raw: dict[str, Any]) -> None:
        raw["leader"]["target_m"] = [40.0, 40.0, 1.0]

    path, fleet, _ = flight(tmp_path, autopilot="ardupilot", mutate=far)
    rep, err = fly(tmp_path, path, fleet, "--max-duration", "3", expect_rc=EXIT_NOT_ARRIVED)
    assert "the formation did not reach the target after" in err.rstrip().splitlines()[-1]
    assert rep["run"]["completed"] is False
    assert all_landed(rep)


def _outcome(end: str | None = "completed", *, armed: tuple[bool, ...] = (False, False),
             **extra: Any) -> dict[str, Any]:
    vehicles = [{"vehicle": n, "armed": a, "landed": "in_air" if a else "on_ground"}
                for n, a in zip("ab", armed, strict=True)]
    report = {"run": {"vehicles": vehicles, "lost": ["b"], "formation_time_s": 12.0,
                      "final_state": "landed"},
              "safety": {"events": [{"text": "separation: a and b 0.31 m apart"}]}}
    return {"summary": {"end": end}, "report": report, **extra}


@pytest.mark.parametrize(("outcome", "code", "words"), [
    (_outcome(), EXIT_COMPLETED, "mission completed"),
    (_outcome("operator"), EXIT_COMPLETED, "by the operator (landed)"),
    (_outcome("safety"), EXIT_SAFETY, "separation: a and b 0.31 m apart"),
    (_outcome("lost"), EXIT_LOST, "vehicle lost (b)"),
    (_outcome("not_arrived"), EXIT_NOT_ARRIVED, "after 12 s"),
    (_outcome(armed=(False, True)), EXIT_NOT_LANDED, "not landed and disarmed: b"),
    # The first cause wins: a refusal before the safety event, Ctrl-C before everything.
    (_outcome("safety", error="takeoff: b: FAILED"), EXIT_REFUSED, "takeoff: b: FAILED"),
    (_outcome("lost", armed=(True, True), interrupted=True), EXIT_INTERRUPTED, "interrupted"),
    (_outcome("safety", armed=(True, False)), EXIT_SAFETY, "safety event"),
    (_outcome(None, error="arm: a: DENIED"), EXIT_REFUSED, "arm: a: DENIED"),
])
def test_each_way_a_mission_ends_has_its_code_and_reason(outcome: dict[str, Any], code: int,
                                                         words: str) -> None:
    got, reason = mission_exit(outcome)
    assert got == code
    assert words in reason


def test_the_codes_are_distinct() -> None:
    codes = [EXIT_COMPLETED, EXIT_REFUSED, EXIT_SAFETY, EXIT_LOST, EXIT_NOT_ARRIVED,
             EXIT_NOT_LANDED, EXIT_INTERRUPTED]
    assert len(set(codes)) == len(codes)


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_a_second_flight_on_the_same_vehicles_arms_from_the_mode_they_landed_in(
        tmp_path: Path, autopilot: str) -> None:
    # After a landing ArduPilot stays in LAND and PX4 in its landing mode, where neither arms
    # (seen on real SITL by the tier, tests/sitl/): the station leaves that mode first.
    path, fleet, _ = scenario(tmp_path, autopilot=autopilot, n=2)
    with EmulatorProcess(fleet, workdir=tmp_path):
        for flight_no in (1, 2):
            rc, _, err = finish(gcs("fly", str(path), "--start-alt", "2", "--no-table",
                                    "--speedup", "2", "--duration", "2", "--hold-on-loss",
                                    "1"), 240)
            assert rc == EXIT_COMPLETED, f"flight {flight_no}: {err[-3000:]}"

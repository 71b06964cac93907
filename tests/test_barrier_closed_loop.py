"""The safety filter in the station's loop, offline (``station_run``: the station's settings,
gains and the autopilot's plant model), on issue 22's shapes, and its budget against the
plant models it was derived from (benchmarks/barrier_budget.py)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest

from gcs_formation.config import load_config, parse_config
from gcs_formation.control.tuning import LOOP_PROFILES, command_speed
from gcs_formation.simulate import station_run

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import barrier_budget


def _flight(name: str, offsets: list[tuple[float, float, float]], target: tuple[float, ...],
            obstacles: list[dict[str, Any]], collision_m: float) -> dict[str, Any]:
    return {
        "gains": {"alpha5": 10.0}, "name": name,
        "leader": {"start_m": [0, 0, 0], "target_m": list(target)},
        "vehicles": [{"name": f"v{i}", "offset_m": list(o), "start_m": list(o)}
                     for i, o in enumerate(offsets)],
        "topology": {"kind": "ring", "leader_links": "all"},
        "obstacles": obstacles,
        "limits": {"accel_mps2": 5.0, "collision_distance_m": collision_m},
        "control": {"variant": "improved", "gain_profile": "flight", "loop_period_s": 0.02,
                    "latency_s": 0.02, "plant_lag_s": 0.05},
        "station": {"rate_hz": 50},
    }


def slalom() -> dict[str, Any]:
    """A 2×2 square (1.2 m) through spheres alternately left and right of its path, each
    blocking more than half of it; collision distance 0.4 m."""
    offsets = [(0.0, 0.0, 0.0), (0.0, 1.2, 0.0), (-1.2, 0.0, 0.0), (-1.2, 1.2, 0.0)]
    obstacles = [{"center_m": [x, 2.0 if k % 2 == 0 else -0.8, 0.0], "radius_m": 1.6}
                 for k, x in enumerate((7.0, 12.0, 17.0, 22.0))]
    return _flight("slalom", offsets, (30.0, 0.0, 0.0), obstacles, 0.4)


def _fly(raw: dict[str, Any], autopilot: str, duration_s: float) -> dict[str, Any]:
    cfg = parse_config(raw, source=f"<{raw['name']}>")
    return station_run(cfg, autopilot, dt_s=0.01, duration_s=duration_s, record_every=2).metrics()


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_slalom_keeps_every_pair_and_the_obstacle_margin(autopilot: str) -> None:
    m = _fly(slalom(), autopilot, 40.0)
    assert m["arrival_time_s"] is not None
    assert m["min_separation_m"] >= 0.4 and m["collisions"] == 0
    assert m["inside_margin_s"] == 0.0 and m["min_obstacle_clearance_m"] >= 0.4


def test_slalom_without_the_filter_breaks_both() -> None:
    """The same flight without the filter (issue 22: 0.25 m, inside the margin)."""
    raw = slalom()
    raw["switches"] = {"safety_filter": False}
    off = _fly(raw, "px4", 40.0)
    assert off["collisions"] > 0 and off["inside_margin_s"] > 0


# A 3×2 block (1 m) through a 2.4 m corridor narrower than it is not kept yet: with the
# passage logic's reshapes pairs come 0.47 m (PX4) / 0.49 m (ArduPilot, with the response
# prediction; 0.29 m before) apart against 0.5 m (docs/control.md, "Known limits of the
# filter"). Not flown here: two minutes of CI to restate it.


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_long_leg_at_the_speed_limit_keeps_speed_separation_and_margin(autopilot: str) -> None:
    """vehicles/chevron-long.yaml: 72 m at speed_mps 5, the commands on the limit most of the
    leg. The true speed stays within the limit + 10 % (the supervisor's default margin),
    every pair and every obstacle margin (1 m) is kept."""
    cfg = load_config("vehicles/chevron-long.yaml")
    m = station_run(cfg, autopilot, dt_s=0.01, duration_s=40.0, record_every=2).metrics()
    assert m["peak_speed_mps"] <= 5.0 * 1.1
    assert m["collisions"] == 0 and m["min_separation_m"] >= 1.0
    assert m["inside_margin_s"] == 0.0 and m["min_obstacle_clearance_m"] >= 1.0


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_profile_budget_covers_the_plant_models_overshoot(autopilot: str) -> None:
    """The numbers in LOOP_PROFILES are the plant models' (re-measured at three speeds)."""
    prof = LOOP_PROFILES[autopilot]
    for speed in (0.5, 1.0, 2.0):
        over = barrier_budget.overshoot(autopilot, speed, float(prof["brake_mps2"]))
        assert over <= prof["tracking_margin_m"] + prof["reaction_s"] * speed
    # A step to the cap from rest, then the brake at once: ArduPilot's worst (1.5 m/s).
    over = barrier_budget.overshoot(autopilot, 1.5, float(prof["brake_mps2"]),
                                    ramp_mps2=barrier_budget.SPEED_ACCEL_MPS2[autopilot],
                                    cruise_s=0.0)
    assert over <= prof["tracking_margin_m"] + prof["reaction_s"] * 1.5
    ratio, offset = prof["speed_overshoot"]
    accel = barrier_budget.SPEED_ACCEL_MPS2[autopilot]
    for v in (2.0, 5.0):
        assert barrier_budget.peak_speed(autopilot, v, accel) <= (1 + ratio) * v + offset
    cmd = command_speed(5.0, [autopilot])
    assert cmd is not None and barrier_budget.peak_speed(autopilot, cmd, accel) <= 5.0


def swap(n: int, spread_m: float, stagger_m: float) -> dict[str, Any]:
    """n vehicles abreast (1 m apart) whose starts are their slots mirrored across the line of
    flight, ``spread_m`` apart: the law drives them through each other at the cap."""
    raw = _flight(f"swap{n}", [(0.0, i - (n - 1) / 2, 0.0) for i in range(n)], (6.0, 0.0, 0.0),
                  [], 0.4)
    for i, veh in enumerate(raw["vehicles"]):
        veh["start_m"] = [-3.0 + stagger_m * i, -(i - (n - 1) / 2) * spread_m, 0.0]
    return raw


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_vehicles_crossing_at_the_cap_keep_the_collision_distance(autopilot: str) -> None:
    """Two vehicles sent through each other: the models brake in time, the vehicles' own
    response (ArduPilot's jerk-limited target) carries them on; before the response
    prediction the ArduPilot pair came 0.372 m apart against 0.4 m."""
    cfg = parse_config(swap(2, 3.0, 0.3), source="<swap>")
    m = station_run(cfg, autopilot, dt_s=0.01, duration_s=8.0, record_every=2).metrics()
    assert m["collisions"] == 0 and m["min_separation_m"] >= 0.4

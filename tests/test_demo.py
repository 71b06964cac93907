"""``gcs-formation demo`` end to end on a reduced scenario (the full paper demo is run by hand:
its figures and command are in docs/station.md; it takes ~3.5 minutes at real time)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data" / "station-three.yaml"


@pytest.mark.slow
def test_demo_command_flies_lands_and_writes_its_outputs(tmp_path: Path) -> None:
    out = tmp_path / "demo-output"
    r = subprocess.run(
        [sys.executable, "-m", "gcs_formation", "demo", "--scenario", str(DATA),
         "--autopilot", "ardupilot", "--model", "ideal", "--speedup", "2", "--start-alt", "2",
         "--output", str(out), "--no-table", "--compare"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
        env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "landed and disarmed: 3/3" in r.stdout
    assert "post_avoidance_error_mean_m" in r.stdout
    assert "sim-bridge: stats" in r.stderr  # the emulator was stopped and reported
    for name in ("report.json", "plot.png", "flight.yaml", "fleet.yaml", "flight-log.npz"):
        assert (out / name).is_file(), name
    rep = json.loads((out / "report.json").read_text())
    assert rep["collisions"] == 0 and rep["run"]["completed"]
    assert rep["settings"]["autopilots"] == {"a": "ardupilot", "b": "ardupilot", "c": "ardupilot"}
    assert rep["emulator"]["model"] == "ideal"
    # --compare flies the offline simulator over the same formation time as the flight, so
    # that the post-avoidance mean (a mean to the end of the record) covers the same window.
    off = json.loads((out / "offline-report.json").read_text())
    assert off["settings"]["stop_when_settled"] is False
    assert off["settings"]["duration_s"] == pytest.approx(rep["run"]["formation_time_s"])
    assert off["settings"]["setpoint_form"] == rep["settings"]["setpoint_forms"]["a"]
    assert off["settings"]["loop_period_s"] == rep["settings"]["period_s"]
    assert off["settings"]["autopilot"] == "ardupilot"
    assert off["arrival_time_s"] == pytest.approx(rep["arrival_time_s"], abs=0.5)
    assert "offline" in r.stdout


def _scenario_with(tmp_path: Path, **sections: dict) -> Path:
    """station-three.yaml with some top-level sections replaced, written to ``tmp_path``."""
    import yaml

    raw = yaml.safe_load(DATA.read_text(encoding="utf-8"))
    raw.update(sections)
    path = tmp_path / "scenario.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


@pytest.mark.slow
def test_demo_scenario_flies_the_files_own_limits_and_loop(tmp_path: Path) -> None:
    # Issue 7: a file with limits {accel 3, speed 2.5, collision 0.1} and its own flight loop
    # got the demo's 5 m/s² cap (and the demo's loop). Through the real CLI.
    import yaml

    src = _scenario_with(
        tmp_path, limits={"accel_mps2": 3.0, "speed_mps": 2.5, "collision_distance_m": 0.1},
        control={"variant": "improved", "gain_profile": "flight", "loop_period_s": 0.025,
                 "latency_s": 0.03, "plant_lag_s": 0.04, "setpoint_form": "vel_accel",
                 "predict": True, "seed": 0},
        station={"rate_hz": 40, "stale_after_s": 0.5, "connect_timeout_s": 30})
    out = tmp_path / "demo-output"
    r = subprocess.run(
        [sys.executable, "-m", "gcs_formation", "demo", "--scenario", str(src),
         "--autopilot", "ardupilot", "--model", "ideal", "--speedup", "2", "--start-alt", "2",
         "--output", str(out), "--no-table"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
        env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"demo: acceleration cap 3 m/s² (from {src}: limits.accel_mps2)" in r.stderr
    assert (f"demo: loop: flight gain profile, 40 Hz, latency 0.03 s, plant lag 0.04 s (from "
            f"{src}: control.gain_profile flight") in r.stderr
    flown = yaml.safe_load((out / "flight.yaml").read_text())
    assert flown["limits"] == {"accel_mps2": 3.0, "speed_mps": 2.5, "collision_distance_m": 0.1}
    assert flown["control"]["loop_period_s"] == 0.025
    assert flown["control"]["latency_s"] == 0.03 and flown["control"]["plant_lag_s"] == 0.04
    assert flown["station"]["rate_hz"] == 40
    rep = json.loads((out / "report.json").read_text())
    assert rep["settings"]["accel_limit_mps2"] == 3.0
    assert rep["settings"]["speed_limit_mps"] == 2.5
    assert rep["settings"]["rate_hz"] == 40
    assert rep["link"]["period_s"] == pytest.approx(0.025)
    assert rep["peak_accel_mps2"] <= 3.0 + 1e-6
    assert rep["run"]["completed"]


def test_demo_flight_yaml_gives_the_paper_file_the_demo_flight_settings(tmp_path: Path) -> None:
    # The paper's file is the offline reproduction's (gain_profile config, continuous loop, no
    # latency or lag, no cap): the demo flies it with its own flight settings and 5 m/s².
    from gcs_formation.cli.demo import demo_flight_yaml, scenario_file

    notes: list[str] = []
    raw = demo_flight_yaml(scenario_file(), autopilot="ardupilot", urls=["tcp://x:1"] * 5,
                           notes=notes)
    assert raw["limits"]["accel_mps2"] == 5.0
    assert raw["limits"]["speed_mps"] is None and raw["limits"]["collision_distance_m"] == 0.2
    c = raw["control"]
    assert (c["gain_profile"], c["loop_period_s"], c["latency_s"], c["plant_lag_s"]) == \
        ("flight", 0.02, 0.02, 0.05)
    assert raw["station"]["rate_hz"] == 50.0
    assert [v["sysid"] for v in raw["vehicles"]] == [1, 2, 3, 4, 5]
    assert {v["autopilot"] for v in raw["vehicles"]} == {"ardupilot"}
    assert "sets no limits.accel_mps2" in notes[0] and "demo's default" in notes[0]
    assert "has control.gain_profile config" in notes[1]


def test_demo_flight_yaml_fills_only_what_a_flight_file_leaves_out(tmp_path: Path) -> None:
    from gcs_formation.cli.demo import demo_flight_yaml

    src = _scenario_with(tmp_path, limits={"speed_mps": 2.0},
                         control={"gain_profile": "flight", "loop_period_s": 0.04},
                         station={"stale_after_s": 0.7})
    notes: list[str] = []
    raw = demo_flight_yaml(src, autopilot="px4", urls=["udpin://x:1"] * 3, notes=notes)
    assert raw["limits"] == {"speed_mps": 2.0, "accel_mps2": 5.0}
    assert raw["control"]["loop_period_s"] == 0.04
    assert raw["station"] == {"stale_after_s": 0.7, "rate_hz": 25.0}  # from the period
    assert (raw["control"]["latency_s"], raw["control"]["plant_lag_s"]) == (0.02, 0.05)
    assert "the demo's control.latency_s, control.plant_lag_s" in notes[1]


def _slipped_flight(tmp_path: Path, *, with_vehicle_times: bool):
    """A 30 s record of station-three's vehicles whose emulator fell 0.6 s behind at station
    t = 15 s (what sim-bridge does when it cannot keep up: it runs slower, never jumps), and
    the emulator's truth file. Telemetry = truth at the sample's simulated time."""
    from types import SimpleNamespace

    import numpy as np

    from gcs_formation.config import load_config
    from gcs_formation.control.controller import Setpoints
    from gcs_formation.flightlog.trajectories import FlightLog
    from gcs_formation.frames import CommonFrame

    cfg = load_config(DATA)
    n = len(cfg.names)
    origin = (cfg.origin.lat_deg, cfg.origin.lon_deg, cfg.origin.alt_m)

    def true_enu(i: int, t: np.ndarray) -> np.ndarray:
        return np.stack([1.5 * i + np.sin(0.5 * t), 0.3 * t, 2.0 + 0.1 * i + 0 * t], axis=-1)

    def true_vel(t: np.ndarray) -> np.ndarray:
        return np.stack([0.5 * np.cos(0.5 * t), 0.3 + 0 * t, 0 * t], axis=-1)

    ts = np.arange(0.0, 40.0, 0.02)  # the truth recorder's simulated times (50 Hz)
    rows = {k: [] for k in ("t_s", "sysid", "n_m", "e_m", "d_m", "vn_mps", "ve_mps", "vd_mps")}
    for i in range(n):
        enu, vel = true_enu(i, ts), true_vel(ts)
        rows["t_s"].append(ts)
        rows["sysid"].append(np.full(ts.size, i + 1))
        for key, col, sign in (("n", 1, 1), ("e", 0, 1), ("d", 2, -1)):
            rows[f"{key}_m"].append(sign * enu[:, col])
            rows[f"v{key}_mps"].append(sign * vel[:, col])
    truth = tmp_path / "truth.npz"
    np.savez(truth, **{k: np.concatenate(v) for k, v in rows.items()},
             home_sysid=np.arange(1, n + 1), home_lat_deg=np.full(n, origin[0]),
             home_lon_deg=np.full(n, origin[1]), home_alt_m=np.full(n, origin[2]))
    log = FlightLog(cfg.names)
    log.start(0.0)
    leader = np.asarray(cfg.leader_start_m, dtype=float)
    for t in np.arange(0.0, 30.0, 0.02):
        sim = t + (3.0 if t < 15.0 else 2.4)
        pos = np.stack([true_enu(i, np.array(sim)) for i in range(n)])
        sp = Setpoints(accel_mps2=np.zeros((n, 3)), vel_mps=None, pos_m=None,
                       leader_pos_m=leader, leader_vel_mps=np.zeros(3),
                       loop_closure_active=False)
        vel = np.stack([true_vel(np.array(sim))] * n)
        log(t, pos, vel, np.ones(n, dtype=bool), sp,
            sample_s=np.full(n, sim) if with_vehicle_times else None)
    st = SimpleNamespace(trajectory=log.trajectory(), log=log, members=list(range(n)),
                         config=cfg, frame=CommonFrame(origin), shift_m=np.zeros(3))
    return truth, st


def test_truth_column_reads_each_tick_at_its_samples_emulator_time(tmp_path: Path) -> None:
    # At --speedup 2 on a busy machine the emulator falls behind speedup x wall time (its
    # physics loop slips instead of jumping); the truth column assumed a constant clock offset
    # and misplaced every tick after the slip. It now reads the truth at each telemetry
    # sample's own simulated time (LOCAL_POSITION_NED.time_boot_ms).
    from gcs_formation.cli.demo import truth_report
    from gcs_formation.report import compute_metrics

    truth, st = _slipped_flight(tmp_path, with_vehicle_times=True)
    out = truth_report(truth, st)
    assert out is not None and out["clock"] == "vehicle"
    assert out["leader_track_misfit_m"] < 1e-3
    cfg = st.config
    tel = compute_metrics(st.trajectory, offsets_m=cfg.offsets_m, target_m=cfg.leader_target_m,
                          obstacle_centers_m=cfg.obstacles.centers_m,
                          obstacle_radii_m=cfg.obstacles.radii_m, influence_m=cfg.gains.d_o,
                          collision_distance_m=cfg.limits.collision_distance_m)
    for k in ("post_avoidance_error_mean_m", "final_error_max_m", "min_separation_m",
              "min_obstacle_clearance_m", "max_deformation_m", "peak_speed_mps"):
        assert out[k] == pytest.approx(tel[k], rel=1e-3, abs=1e-4), k


def test_truth_column_without_vehicle_times_falls_back_to_one_fitted_offset(
        tmp_path: Path) -> None:
    # What the single offset does with that slip: the ticks on one side of it are off by
    # 0.6 s of motion (here up to ~0.3 m), which the report says (clock: fitted).
    from gcs_formation.cli.demo import truth_report

    truth, st = _slipped_flight(tmp_path, with_vehicle_times=False)
    out = truth_report(truth, st)
    assert out is not None and out["clock"] == "fitted"
    assert out["leader_track_misfit_m"] > 0.05


#: The formation's figures a flight at --speedup 2 must reproduce from speedup 1 (issue 7).
#: Not the commanded-acceleration peaks: a single tick's transient, not the flight.
SPEEDUP_METRICS = ("arrival_time_s", "post_avoidance_error_mean_m", "max_deformation_m",
                   "min_obstacle_clearance_m", "min_separation_m", "collisions",
                   "peak_speed_mps")


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_demo_at_speedup_2_flies_like_speedup_1(tmp_path: Path, autopilot: str) -> None:
    # The same short flight against the calibrated emulator at --speedup 1 and 2: every
    # formation metric within 20 % (or the comparison's absolute floor, mm for the errors).
    # stale_after_s is raised so that a stall of this shared machine (0.25 s of wall time is
    # 0.5 station s at speedup 2) cannot end one of the two flights early.
    from gcs_formation.simulate.compare import compare_metrics

    src = _scenario_with(tmp_path, station={"sysid": 255, "compid": 190, "rate_hz": 50,
                                            "stale_after_s": 2.0, "connect_timeout_s": 30})

    def fly_pair(attempt: int) -> dict[str, tuple[object, object]]:
        reports = {}
        for k in ("1", "2"):
            out = tmp_path / f"speedup-{k}-{attempt}"
            r = subprocess.run(
                [sys.executable, "-m", "gcs_formation", "demo", "--scenario", str(src),
                 "--autopilot", autopilot, "--speedup", k, "--start-alt", "2",
                 "--output", str(out), "--no-table"],
                capture_output=True, text=True, timeout=300, cwd=tmp_path,
                env=dict(os.environ, PYTHONUNBUFFERED="1"))
            assert r.returncode == 0, r.stderr[-3000:]
            reports[k] = json.loads((out / "report.json").read_text())
            assert reports[k]["settings"]["speedup"] == float(k)
            assert reports[k]["truth_metrics"]["clock"] == "vehicle"
        rows = {row["metric"]: row for row in compare_metrics(reports["1"], reports["2"])}
        return {m: (rows[m]["mavlink"], rows[m]["offline"]) for m in SPEEDUP_METRICS
                if not rows[m]["agrees"]}

    # One second pair when the first disagrees: on CI's two busy cores the ArduPilot pair
    # disagreed once (2026-12-25 13:11 UTC, post-avoidance 0.135 vs 0.169 m) and agreed
    # on an idle machine at once; the safety filter's response prediction differences
    # velocities on host receive times, which a loaded scheduler jitters (closing note,
    # issue 22). Both pairs must disagree to fail, and the first pair's figures are kept.
    first = fly_pair(0)
    bad = fly_pair(1) if first else {}
    assert not bad, f"speedup 1 vs 2 ({autopilot}), twice: first {first}, then {bad}"

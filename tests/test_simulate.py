"""The offline simulator against issue 2's "Done when" and against hand-worked plant cases.

The two paper-scenario runs (dt = 1 ms, ~125 s of flight each) are done once per module through
the real command line and shared by the tests that read their reports.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs_formation.cli import main
from gcs_formation.config import load_config, parse_config
from gcs_formation.errors import ConfigError, SafetyError
from gcs_formation.report.metrics import METRIC_KEYS
from gcs_formation.simulate import SampledLoop, run_simulation
from gcs_formation.simulate.sampled import ReferenceController, ReferenceSetpoints

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "vehicles" / "paper-five.yaml"
TRAP = ROOT / "vehicles" / "trap.yaml"


def _cli_report(tmp: Path, *args: str, plot: bool = False) -> dict[str, Any]:
    report = tmp / "r.json"
    argv = ["simulate", *args, "--report", str(report), "--no-progress"]
    if plot:
        argv += ["--plot", str(tmp / "p.png")]
    assert main(argv) == 0
    return json.loads(report.read_text())


@pytest.fixture(scope="module")
def paper_report(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("paper")
    return _cli_report(tmp, str(PAPER), "--variant", "paper", "--dt", "0.001")


@pytest.fixture(scope="module")
def improved_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    tmp = tmp_path_factory.mktemp("improved")
    return _cli_report(tmp, str(PAPER), "--variant", "improved", "--dt", "0.001",
                       plot=True), tmp / "p.png"


@pytest.mark.slow
def test_paper_variant_reproduces_the_papers_claims(paper_report: dict[str, Any]) -> None:
    r = paper_report
    assert r["variant"] == "paper" and r["settings"]["dt_s"] == 0.001
    assert 105.0 <= r["arrival_time_s"] <= 130.0
    assert r["post_avoidance_error_mean_m"] < 0.01
    assert r["min_obstacle_clearance_m"] > 1.5
    assert list(r)[:len(METRIC_KEYS)] == list(METRIC_KEYS)


@pytest.mark.slow
def test_improved_variant_figures(improved_run: tuple[dict[str, Any], Path]) -> None:
    r, png = improved_run
    assert r["variant"] == "improved"
    assert r["post_avoidance_error_mean_m"] <= 0.002
    assert r["min_separation_m"] >= 0.25
    assert r["loop_closure_fraction"] == 0.0
    assert r["peak_accel_after_1s_mps2"] <= 10.0
    assert r["collisions"] == 0
    assert 105.0 <= r["arrival_time_s"] <= 130.0
    assert r["min_obstacle_clearance_m"] > 1.5
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_trap_without_loop_closure_stalls(tmp_path: Path) -> None:
    r = _cli_report(tmp_path, str(TRAP), "--dt", "0.005", "--duration", "60",
                    "--no-loop-closure")
    assert r["settings"]["loop_closure"] is False
    assert r["arrival_time_s"] is None
    assert r["loop_closure_fraction"] == 0.0
    # Stopped on the start-target line, well short of the target (16 m away at the start).
    assert r["leader_reference"]["final_distance_m"] > 5.0


@pytest.mark.slow
def test_trap_with_loop_closure_arrives() -> None:
    result = run_simulation(load_config(TRAP), dt_s=0.005, duration_s=200.0, settle_hold_s=1.0)
    m = result.metrics()
    assert m["arrival_time_s"] is not None and result.final_leader_distance_m < 0.1
    assert 0.0 < m["loop_closure_fraction"] < 0.5
    assert m["collisions"] == 0


def test_sampled_loop_at_50hz_with_paper_gains_is_unstable() -> None:
    """ERRATA §1: sampled at 20 ms (zero-order hold, plant still integrated at 1 ms) the
    paper's gains lose their equilibrium: the command settles into a ±100 m/s² limit cycle
    (bounded only by sal's sub-linear outer branch) that does not decay, where the same law
    integrated continuously asks for about 1 m/s² over the same 10 s."""
    config = load_config(PAPER)
    kw: dict[str, Any] = {"variant": "paper", "dt_s": 0.001, "duration_s": 10.0,
                          "stop_when_settled": False}
    with pytest.raises(SafetyError, match=r"sampled loop UNSTABLE.*gain_profile: flight"):
        run_simulation(config, loop=SampledLoop(period_s=0.02), **kw)
    sampled = run_simulation(config, loop=SampledLoop(period_s=0.02), force=True, **kw)
    continuous = run_simulation(config, loop=None, **kw)
    assert not sampled.settings["stable"] and continuous.settings["stable"]
    assert sampled.settings["loop"] == "sampled" and sampled.settings["loop_period_s"] == 0.02

    def median_accel(r: Any, t0: float, t1: float) -> float:
        m = (r.times_s >= t0) & (r.times_s < t1)
        return float(np.median(np.linalg.norm(r.accels_mps2[m], axis=2)))

    assert median_accel(continuous, 1.0, 10.0) < 2.0
    early, late = median_accel(sampled, 1.0, 3.0), median_accel(sampled, 8.0, 10.0)
    assert sampled.diverged or (early > 50.0 and late > 50.0)  # sustained, not decaying


# --------------------------------------------------------------------------- plant, hand-worked

ONE = {"leader": {"target_m": [100, 0, 0]}, "vehicles": [{"name": "a", "offset_m": [0, 0, 0]}]}


class ConstantController:
    """A real sampled-loop controller that commands a fixed acceleration and records what it
    was shown (so that the test can check the hold and the measurement age)."""

    def __init__(self, accel: np.ndarray):
        self.accel = np.asarray(accel, dtype=float)
        self.seen: list[tuple[float, np.ndarray, np.ndarray]] = []

    def tick(self, now_s: float, pos_m: np.ndarray, vel_mps: np.ndarray, age_s: np.ndarray,
             active: np.ndarray) -> ReferenceSetpoints:
        self.seen.append((now_s, pos_m.copy(), age_s.copy()))
        # Alternate the sign every tick: a visible zero-order hold.
        sign = 1.0 if len(self.seen) % 2 else -1.0
        return ReferenceSetpoints(accel_mps2=sign * self.accel[None].repeat(len(pos_m), 0),
                                  vel_mps=None, pos_m=None, leader_pos_m=np.zeros(3),
                                  leader_vel_mps=np.zeros(3), loop_closure_active=False)


def test_zero_order_hold_and_measurement_age() -> None:
    config = parse_config(ONE, source="one.yaml")
    ctrl = ConstantController(np.array([1.0, 0.0, 0.0]))
    res = run_simulation(config, dt_s=0.001, duration_s=0.2, stop_when_settled=False,
                         loop=SampledLoop(period_s=0.02, latency_s=0.005),
                         controller_factory=lambda law, **kw: ctrl)
    assert res.settings["controller"].endswith("<lambda>")
    ax = res.accels_mps2[:, 0, 0]
    # Held for 20 steps, then flipped.
    np.testing.assert_array_equal(ax[:20], 1.0)
    np.testing.assert_array_equal(ax[20:40], -1.0)
    assert len(ctrl.seen) == 10
    for now, pos, age in ctrl.seen[1:]:
        k = round((now - 0.005) / 0.001)
        np.testing.assert_allclose(pos, res.positions_m[k])   # the state 5 ms earlier
        np.testing.assert_allclose(age, [0.005])


def test_semi_implicit_euler_and_acceleration_lag() -> None:
    config = parse_config(ONE, source="one.yaml")

    class Const(ConstantController):
        def tick(self, *a: Any) -> ReferenceSetpoints:
            sp = super().tick(*a)
            return dataclasses.replace(sp, accel_mps2=np.abs(sp.accel_mps2))

    dt, tau = 0.001, 0.05
    res = run_simulation(config, dt_s=dt, duration_s=0.5, stop_when_settled=False,
                         loop=SampledLoop(period_s=dt), plant_lag_s=tau,
                         controller_factory=lambda law, **kw: Const(np.array([0, 2.0, 0])))
    k = np.arange(res.times_s.size)
    # Exact discrete lag a_k = 2 (1 - r^k), r = e^(-dt/tau); v_{k} = dt * sum_{j<=k-1} a_{j+1}.
    r = math.exp(-dt / tau)
    a = 2.0 * (1.0 - r ** (k + 1))
    v = np.concatenate([[0.0], np.cumsum(a)[:-1] * dt])
    np.testing.assert_allclose(res.velocities_mps[:, 0, 1], v, rtol=1e-12, atol=1e-15)
    x = np.concatenate([[0.0], np.cumsum(v[1:]) * dt])
    np.testing.assert_allclose(res.positions_m[:, 0, 1], x, rtol=1e-12, atol=1e-15)


def test_acceleration_cap_applies_to_the_plant() -> None:
    res = run_simulation(load_config(PAPER), dt_s=0.001, duration_s=3.0, accel_limit_mps2=5.0)
    norms = np.linalg.norm(res.accels_mps2, axis=2)
    assert norms.max() <= 5.0 + 1e-9 and norms.max() > 4.9
    assert res.settings["accel_limit_mps2"] == 5.0


def test_reference_controller_matches_the_continuous_loop_at_one_step() -> None:
    """Sampling every dt with no latency is the continuous loop, to rounding. (The trap's
    widened sal zone keeps the law clean at 5 ms, so rounding is not amplified.)"""
    config = load_config(TRAP)
    kw: dict[str, Any] = {"dt_s": 0.005, "duration_s": 20.0, "stop_when_settled": False}
    cont = run_simulation(config, loop=None, **kw)
    samp = run_simulation(
        config, loop=SampledLoop(period_s=0.005, internal_step_s=0.005), **kw,
        controller_factory=lambda law, *, leader_start_m, settings, seed: ReferenceController(
            law, leader_start_m=leader_start_m, period_s=0.005, internal_step_s=0.005,
            seed=seed))
    np.testing.assert_allclose(samp.positions_m, cont.positions_m, rtol=0, atol=1e-9)
    np.testing.assert_allclose(samp.leader_pos_m, cont.leader_pos_m, rtol=0, atol=1e-9)
    np.testing.assert_allclose(samp.accels_mps2, cont.accels_mps2, rtol=0, atol=1e-6)


def test_report_echoes_settings_and_run(tmp_path: Path) -> None:
    r = _cli_report(tmp_path, str(PAPER), "--dt", "0.001", "--duration", "0.5",
                    "--accel-limit", "5", "--seed", "3")
    assert list(r)[:len(METRIC_KEYS)] == list(METRIC_KEYS)
    assert r["variant"] == "improved" and r["settings"]["seed"] == 3
    assert r["settings"]["accel_limit_mps2"] == 5.0 and r["settings"]["loop"] == "continuous"
    assert r["run"]["steps"] == 500 and r["run"]["stopped_early"] is False
    assert r["file"] == str(PAPER)


def test_bad_step_is_a_config_error() -> None:
    config = load_config(PAPER)
    with pytest.raises(ConfigError, match=r"loop period: expected a multiple of dt"):
        run_simulation(config, dt_s=0.003, duration_s=1.0, loop=SampledLoop(period_s=0.02))


def test_cli_rejects_latency_without_a_sampled_loop(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", str(PAPER), "--latency", "0.02", "--no-progress"]) == 2
    assert capsys.readouterr().err == ("gcs-formation: error: --latency: expected --loop-period "
                                       "with --latency (a continuous loop has no latency; got "
                                       "--latency 0.02)\n")


def test_station_controller_sampled_every_step_is_the_continuous_loop() -> None:
    """The station's FormationController (the default sampled-loop controller), ticking every
    dt with no latency, reproduces the continuous loop number for number (to rounding: the
    controller passes an ``active`` mask, the continuous loop does not)."""
    config = load_config(TRAP)
    kw: dict[str, Any] = {"dt_s": 0.005, "duration_s": 20.0, "stop_when_settled": False}
    cont = run_simulation(config, loop=None, **kw)
    samp = run_simulation(config, loop=SampledLoop(period_s=0.005, internal_step_s=0.005), **kw)
    assert samp.settings["controller"] == "FormationController"
    assert samp.loop_closure.any()  # the comparison covers loop-closure draws too
    np.testing.assert_allclose(samp.positions_m, cont.positions_m, rtol=0, atol=1e-12)
    np.testing.assert_allclose(samp.leader_pos_m, cont.leader_pos_m, rtol=0, atol=1e-12)


def test_flight_gain_profile_is_stable_at_50hz_where_the_papers_gains_are_not() -> None:
    """The file's ``gain_profile: flight`` reaches the loop-design flight gains through
    ``FlightConfig.effective_gains`` and the same 20 ms loop (20 ms latency, 50 ms lag, 5 m/s²
    cap) is then smooth."""
    from gcs_formation.control.tuning import flight_gains

    doc_config = load_config(PAPER)
    config = dataclasses.replace(doc_config, control=dataclasses.replace(
        doc_config.control, gain_profile="flight", loop_period_s=0.02, latency_s=0.02,
        plant_lag_s=0.05))
    g = config.effective_gains()
    assert g == flight_gains(period_s=0.02, latency_s=0.02, lag_s=0.05, predict=True,
                             accel_limit_mps2=None, relative_damping=True, base=config.gains)
    res = run_simulation(config, dt_s=0.001, duration_s=10.0, accel_limit_mps2=5.0,
                         stop_when_settled=False)
    assert res.settings["loop"] == "sampled" and res.settings["plant_lag_s"] == 0.05
    m = (res.times_s >= 1.0)
    assert not res.diverged
    assert float(np.median(np.linalg.norm(res.accels_mps2[m], axis=2))) < 2.0


def test_cli_prints_a_table_and_a_progress_bar(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", str(PAPER), "--dt", "0.001", "--duration", "0.5", "--progress"]) == 0
    out, err = capsys.readouterr()
    for key in METRIC_KEYS:
        assert any(line.split()[0] == key for line in out.splitlines())
    assert err.startswith("\r[") and err.endswith("\n")
    assert "    0.5 / 0.5 s simulated" in err


def test_autopilot_profile_and_plant_reach_the_sampled_loop(tmp_path: Path) -> None:
    """``--autopilot px4`` runs the station's PX4 loop settings against the px4 plant model."""
    from gcs_formation.control.tuning import loop_settings

    r = _cli_report(tmp_path, str(PAPER), "--loop-period", "0.02", "--latency", "0.02",
                    "--gain-profile", "flight", "--accel-limit", "5", "--autopilot", "px4",
                    "--duration", "3", "--no-early-stop")
    s = r["settings"]
    assert (s["autopilot"], s["plant"], s["controller"]) == ("px4", "px4", "FormationController")
    assert s["setpoint_form"] == loop_settings(load_config(PAPER), "px4").setpoint_form
    assert s["plant_delay_s"] > 0 and r["peak_accel_mps2"] <= 5.0 + 1e-9
    assert r["run"]["diverged"] is False

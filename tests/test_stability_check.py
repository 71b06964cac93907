"""The one stability check (control/stability.check_stability) and the law under saturation.

Issue 8's cases: Table 1 gains on a realistic vehicle response (the PX4 and ArduPilot plants'
delay and lag stages) are refused before they run, with the reason and gains that pass; the
continuous loop's matrix is exactly the offline engine's step; a loop that is linearly stable
but limit-cycles under the cap is caught; the saturated command keeps the repulsion.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.cli import main
from gcs_formation.config import load_config, parse_config
from gcs_formation.control.law import prioritised_sum
from gcs_formation.control.sampled_loop import (
    continuous_loop_matrix,
    follower_loop_gains,
    saturated_recovery,
    spectral_radius,
)
from gcs_formation.control.stability import check_stability
from gcs_formation.control.tuning import flight_gains
from gcs_formation.errors import SafetyError
from gcs_formation.simulate import run_simulation
from gcs_formation.simulate.plant import PLANTS, Plant, PlantModel

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "vehicles" / "paper-five.yaml"
HEAD_ON = {"name": "head-on", "leader": {"start_m": [0, 0, 0], "target_m": [10, 0, 0]},
           "vehicles": [{"name": f"v{i}", "offset_m": [0, 0.6 * i - 0.9, 0]} for i in range(4)],
           "topology": {"kind": "ring"},
           "obstacles": [{"center_m": [5, 0, 0], "radius_m": 0.5}],
           "limits": {"accel_mps2": 5}}


def test_the_continuous_matrix_is_the_engines_step() -> None:
    """A linear feedback through the offline Plant (delay + lag stages, ideal airframe)
    equals the powers of continuous_loop_matrix, to rounding."""
    kp, kv, dt = 40.0, 9.0, 0.001
    model = PlantModel(name="lags", delay_s=0.05, lag_s=0.08)
    plant = Plant(model, n=1, dt=dt, lag_s=0.0, accel_limit_mps2=None)
    x, v = np.array([[1.0, 0, 0]]), np.zeros((1, 3))
    m = continuous_loop_matrix(kp, kv, dt, (0.05, 0.08))
    z = np.array([1.0, 0.0, 0.0, 0.0])
    for _ in range(800):
        u = -kp * x - kv * v
        plant.step(plant.command(u, v, x), x, v)
        z = m @ z
        assert abs(x[0, 0] - z[0]) < 1e-9 and abs(v[0, 0] - z[1]) < 1e-9


@pytest.mark.parametrize("plant", ["px4", "ardupilot"])
def test_table1_gains_on_a_real_response_are_refused_before_they_run(plant: str) -> None:
    for cfg in (parse_config(HEAD_ON), load_config(PAPER)):
        with pytest.raises(SafetyError) as exc:
            run_simulation(cfg, plant=plant, loop=None, duration_s=60.0)
        text = str(exc.value)
        assert "continuous loop UNSTABLE" in text and "lag=" in text and "refusing" in text
        assert "gain_profile: flight" in text or "Laplacian mode" in text
        # The ideal plant flies the same file (the paper reproduction's loop).
        assert check_stability(cfg, plant=PLANTS["ideal"]).stable


def test_the_suggested_gains_pass_the_check_on_the_real_lags() -> None:
    cfg = load_config(PAPER)
    report = check_stability(cfg, plant=PLANTS["ardupilot"], force=True)
    assert not report.stable and "plant_lag_s:" in report.suggestion
    lag = float(report.suggestion.split("plant_lag_s: ")[1].split(",")[0])
    g = flight_gains(0.001, 0.0, lag, accel_limit_mps2=None, base=cfg.gains,
                     relative_damping=cfg.switches.relative_damping)
    again = check_stability(cfg, gains=g, plant=PLANTS["ardupilot"])
    assert again.stable and again.recovered
    # PX4's slower response: the profile holds the common mode but not the ring's stiffest
    # Laplacian mode, and the refusal says so instead of naming gains that would fail.
    px4 = check_stability(cfg, plant=PLANTS["px4"], force=True)
    assert "Laplacian mode" in px4.suggestion and "ideal model" in px4.suggestion


def test_a_saturated_limit_cycle_is_caught_although_the_linear_loop_is_stable() -> None:
    """k_p 100 s^-2, k_v 40 s^-1 through a 0.2 s lag at 50 Hz: spectral radius < 1, but
    under a 2 m/s^2 cap the loop does not come back from 5 m."""
    g = flight_gains(0.02, 0.0, 0.2, accel_limit_mps2=2.0)
    _, kv = follower_loop_gains(g)
    f = 40.0 / kv
    g = dataclasses.replace(g, alpha=g.alpha * f * f, gamma=g.gamma / f, k1=g.k1 * f * f,
                            k4=g.k4 * f)
    assert spectral_radius(g, 0.02, 0.0, 0.2) < 1.0
    ok, tail = saturated_recovery(g, period_s=0.02, dt_s=0.001, latency_s=0.0, lag_s=0.2,
                                  accel_limit_mps2=2.0, error_m=5.0)
    assert not ok and tail > 0.1
    raw = dict(HEAD_ON, control={"loop_period_s": 0.02, "plant_lag_s": 0.2, "latency_s": 0.0})
    raw["limits"] = {"accel_mps2": 2.0}
    cfg = parse_config(raw)
    with pytest.raises(SafetyError, match="does NOT recover"):
        check_stability(cfg, gains=g)


def test_simulate_refuses_with_one_line_and_runs_with_force(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]
                                                            ) -> None:
    assert main(["simulate", str(PAPER), "--plant", "px4", "--duration", "0.2",
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "continuous loop UNSTABLE" in err and "--force" in err
    report = tmp_path / "r.json"
    assert main(["simulate", str(PAPER), "--plant", "px4", "--duration", "0.2", "--force",
                 "--no-progress", "--report", str(report)]) == 0
    assert "UNSTABLE" in capsys.readouterr().err


def test_prioritised_sum_keeps_the_repulsion_under_the_cap() -> None:
    rng = np.random.default_rng(1)
    rep = rng.normal(size=(2000, 3)) * rng.uniform(0, 8, (2000, 1))
    rest = rng.normal(size=(2000, 3)) * rng.uniform(0, 8, (2000, 1))
    cap = 3.0
    out = prioritised_sum(rep, rest, cap)
    w = rep + rest
    norm_w = np.linalg.norm(w, axis=1)
    assert (np.linalg.norm(out, axis=1) <= cap + 1e-9).all()
    fits = norm_w <= cap
    assert np.allclose(out[fits], w[fits])
    n = rep / np.linalg.norm(rep, axis=1, keepdims=True)
    wn = np.einsum("ij,ij->i", w, n)
    on = np.einsum("ij,ij->i", out, n)
    plain = w * np.minimum(1.0, cap / norm_w)[:, None]
    pn = np.einsum("ij,ij->i", plain, n)
    away = ~fits & (wn > 0)
    # Along the repulsion: what the uncapped law asks, up to the cap; never less than the
    # plain norm cap gives.
    assert np.allclose(on[away], np.minimum(wn[away], cap))
    assert (on[away] >= pn[away] - 1e-9).all()
    # Continuity across the cap's boundary.
    a = np.array([[1.0, 0, 0]])
    for t in (np.array([[0.0, 2.0, 0]]), np.array([[-0.5, 2.0, 0]])):
        just_in = prioritised_sum(a, t * (np.sqrt(9.0 - 1.0) / 2.0) * 0.999999, cap)
        just_out = prioritised_sum(a, t * (np.sqrt(9.0 - 1.0) / 2.0) * 1.000001, cap)
        assert np.abs(just_in - just_out).max() < 1e-4

"""Estimator noise is optional: none reports the truth, sitl adds an EKF-like error."""

from __future__ import annotations

import csv

import pytest

from tests.emulator_process import Client, running_sim_bridge


def reported_on_ground(noise: str, tmp_path) -> tuple[list, list]:
    truth = tmp_path / f"truth-{noise}.csv"
    with running_sim_bridge("--noise", noise, "--truth", str(truth), speedup=4,
                            ready_after_s=0.1) as sb:
        c = Client(sb.url(0))
        c.recv("HEARTBEAT", 10)
        samples = [c.recv("LOCAL_POSITION_NED", 5) for _ in range(60)]
    assert sb.returncode == 0
    with truth.open() as fh:
        rows = list(csv.DictReader(fh))
    return samples, rows


@pytest.mark.parametrize("noise", ["none", "sitl"])
def test_noise_none_reports_truth_and_sitl_does_not(noise, tmp_path):
    samples, rows = reported_on_ground(noise, tmp_path)
    # The vehicle stands on the ground at its origin the whole time (truth is exactly 0).
    assert rows and all(float(r["n_m"]) == 0.0 and float(r["d_m"]) == 0.0 for r in rows)
    worst = max(max(abs(m.x), abs(m.y), abs(m.z), abs(m.vx), abs(m.vy)) for m in samples)
    if noise == "none":
        assert worst == 0.0, worst
    else:
        assert worst > 0.005, worst


def test_bad_noise_value_in_fleet_is_one_line_error(tmp_path):
    import subprocess
    import sys
    f = tmp_path / "fleet.yaml"
    f.write_text("vehicles:\n  - {noise: loud}\n")
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "--fleet", str(f)],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert r.stderr.strip() == (f"sim-bridge: error: {f}: vehicles[0].noise: expected one of "
                                "none, sitl (got 'loud')")

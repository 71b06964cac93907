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

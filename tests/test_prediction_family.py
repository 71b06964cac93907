"""benchmarks/prediction.py: the generated family is reproducible, valid and spans issue 28's
ranges (climbs, spacings, obstacle sizes, leg lengths, off-slot starts); the report compares
SITL with the emulator per file against the bar (30 % or 0.03 m / 0.3 m, same outcome)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import yaml

from gcs_formation.config import load_config

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import prediction


def test_the_family_is_reproducible_valid_and_spread(tmp_path) -> None:
    a = prediction.generate(20, 3, tmp_path / "a")
    b = prediction.generate(20, 3, tmp_path / "b")
    assert [p.read_text() for p in a] == [p.read_text() for p in b]
    assert a[0].read_text() != prediction.generate(1, 4, tmp_path / "c")[0].read_text()
    climbs, legs, radii, spacings, off_slot = [], [], [], [], 0
    for p in a:
        cfg = load_config(p)           # a valid flight file
        raw = yaml.safe_load(p.read_text())
        assert len(cfg.vehicles) == 5 and len(raw["obstacles"]) == 2
        target = raw["leader"]["target_m"]
        climbs.append(target[2])
        legs.append(target[1])
        radii += [o["radius_m"] for o in raw["obstacles"]]
        offs = np.array([v["offset_m"] for v in raw["vehicles"]])
        spacings.append(np.sort(np.abs(offs[:, 0]))[1])
        # offsets permuted: some vehicle's slot is not on its own side of the leader
        homes = np.array([v["start_m"][0] for v in raw["vehicles"]]) - raw["leader"]["start_m"][0]
        off_slot += int(np.any(np.sign(offs[:, 0]) != np.sign(homes)))
    assert min(climbs) < -1.0 and max(climbs) > 3.0
    assert min(legs) < 30 and max(legs) > 40
    assert min(radii) < 1.0 and max(radii) > 1.4
    assert min(spacings) < 1.3 and max(spacings) > 1.7
    assert off_slot >= 10


def test_the_report_judges_each_file_by_the_bar(tmp_path, capsys) -> None:
    def write(name: str, col: str, **m) -> None:
        key = "sitl1" if col == "sitl" else "emulator"
        (tmp_path / f"{name}-ardupilot-{col}.json").write_text(json.dumps({key: m}))

    good = {"post_avoidance_error_mean_m": 0.02, "min_separation_m": 1.1,
            "min_obstacle_clearance_m": 0.5, "arrival_time_s": 100.0, "exit_status": 0}
    write("f1", "sitl", **good)
    write("f1", "emulator", **{**good, "post_avoidance_error_mean_m": 0.045})  # within 0.03 m
    write("f2", "sitl", **good)
    write("f2", "emulator", **{**good, "arrival_time_s": None, "exit_status": 3})
    write("f3", "sitl", **good)
    write("f3", "emulator", **{**good, "min_separation_m": 1.6})            # 45 %, 0.5 m
    assert prediction.report(tmp_path) == 0
    out = capsys.readouterr().out
    lines = {ln.split("-")[0]: ln for ln in out.splitlines() if ln.startswith("f")}
    assert "outside" not in lines["f1"]
    assert "arrived/stopped" in lines["f2"] and "outside" in lines["f2"]
    assert "outside" in lines["f3"]
    assert "1/3 files within the bar" in out

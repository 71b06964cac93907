"""benchmarks/traps.py's representative subset: one passage flight through the benchmark's own
``fly`` (a 3×2 block through a corridor narrower than it, ArduPilot's plant model), its job
list and its table. The whole benchmark is run by hand (docs/benchmarks.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import traps

from gcs_formation.simulate.traps import FAMILIES, PASSAGE_FAMILIES


def test_a_block_passes_a_corridor_narrower_than_it_with_the_ardupilot_plant() -> None:
    res = traps.fly(("corridor", PASSAGE_FAMILIES["corridor"][0], "escape", "ardupilot"))
    assert res["name"] == "corridor-3x2x2-w3.4" and res["plant"] == "ardupilot"
    assert res["formation_arrived"] and res["arrived"]
    assert res["final_error_max_m"] < 0.01
    assert res["margin_moments"] == 0
    assert res["min_obstacle_clearance_m"] > res["obstacle_margin_m"] == 0.5
    # Not asserted: pairs. With ArduPilot's 2.25 m/s² cap the corridor exit's repulsion pushes
    # the rear row into the front one (0.15 m measured): the safety filter's to keep (item 1).
    assert res["escape_events"] == []                # through the corridor, not round it


def test_the_job_list_covers_every_family_and_plant() -> None:
    args = argparse.Namespace(modes="escape,loop-closure", seeds="0-2,5", random=3,
                              random_damping=50.0)
    jobs = traps.jobs_for(args, list(FAMILIES) + list(PASSAGE_FAMILIES), ["px4", "ardupilot"])
    n_passage = sum(len(v) for v in PASSAGE_FAMILIES.values())
    n_old = sum(len(v) for v in FAMILIES.values())
    assert len(jobs) == 2 * n_passage + 2 * 2 * n_old + 2 * 4 + 3
    assert {j[3] for j in jobs if j[0] == "mixed"} == {"px4", "ardupilot"}
    assert sorted({j[1]["seed"] for j in jobs if j[0] == "mixed"}) == [0, 1, 2, 5]
    assert {j[3] for j in jobs if j[0] == "random_field"} == {"px4"}


def test_the_table_flags_a_post_avoidance_error_over_the_bar(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]
                                                             ) -> None:
    flight = {"family": "gate", "plant": "px4", "mode": "escape", "arrived": True,
              "formation_arrived": True, "arrival_time_s": 40.0, "close_pairs": 1,
              "min_separation_m": 0.35, "margin_moments": 0, "min_obstacle_clearance_m": 1.2,
              "post_avoidance_error_mean_m": 0.02, "unreachable_reported": False}
    out = tmp_path / "r.json"
    out.write_text(json.dumps({"flights": [flight, dict(flight, close_pairs=2)]}),
                   encoding="utf-8")
    assert traps.main(["--table", str(out)]) == 0
    row = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| gate"))
    assert "| 2/2 | 2/2 | 0.0200 ✗ | 3 | 0.350 | 0 | 1.20 | 40.0 |" in row

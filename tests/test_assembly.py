"""The slot assignment at the formation's start (issue 22 item 3): the flight file's
``formation`` section, the pure plan (control/assign.py ``plan_assembly``), the offline
simulator's assembly, and the station's, against real emulator processes.

The scene: four vehicles in a line abreast 2 m apart; their homes in a line 4 m behind the
slots, in the reverse order (the file's assignment sends every vehicle across the formation:
straight paths that meet in the middle). With ``assign_slots: auto`` (the default) each
vehicle takes the slot in front of it; with ``fixed`` they meet in the middle (close pairs)
and jam there.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from gcs_formation.config import parse_config
from gcs_formation.control.assign import plan_assembly
from gcs_formation.errors import ConfigError
from gcs_formation.simulate.engine import run_simulation

OFFSETS = [[0.0, -3.0, 0.0], [0.0, -1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 3.0, 0.0]]
#: Homes 4 m behind, reversed: v0's home is in front of v3's slot, and so on.
HOMES = [[-4.0, 3.0, 0.0], [-4.0, 1.0, 0.0], [-4.0, -1.0, 0.0], [-4.0, -3.0, 0.0]]


def shuffled(mode: str | None = None, keep: list[str] | None = None) -> dict[str, Any]:
    raw: dict[str, Any] = {
        "name": "shuffled-homes",
        "leader": {"start_m": [0, 0, 0], "target_m": [4, 0, 0]},
        "vehicles": [{"name": f"v{i}", "offset_m": o, "start_m": h}
                     for i, (o, h) in enumerate(zip(OFFSETS, HOMES, strict=True))],
        "gains": {"alpha5": 10.0},
        "limits": {"accel_mps2": 5.0, "speed_mps": 3.0, "collision_distance_m": 0.4},
        "control": {"variant": "improved", "gain_profile": "flight", "loop_period_s": 0.02,
                    "latency_s": 0.02, "plant_lag_s": 0.05},
        "station": {"rate_hz": 50},
    }
    if mode is not None or keep is not None:
        raw["formation"] = {k: v for k, v in (("assign_slots", mode), ("keep_slots", keep))
                            if v is not None}
    return raw


# ------------------------------------------------------------------------------ the file

def test_the_default_is_auto_and_keep_slots_are_checked() -> None:
    cfg = parse_config(shuffled())
    assert cfg.formation.assign_slots == "auto" and cfg.formation.keep_slots == ()
    assert not cfg.kept_slots().any()
    cfg = parse_config(shuffled("auto", ["v2"]))
    assert cfg.kept_slots().tolist() == [False, False, True, False]
    assert parse_config(shuffled("fixed")).kept_slots().all()


@pytest.mark.parametrize(("formation", "message"), [
    ({"assign_slots": "hungarian"}, "formation.assign_slots: expected one of auto, fixed"),
    ({"keep_slots": ["v9"]}, "formation.keep_slots[0]: expected a vehicle name"),
    ({"keep_slots": ["V1"]}, "did you mean 'v1'?"),
    ({"keep_slots": ["v1", "v1"]}, "formation.keep_slots[1]: expected each vehicle named once"),
    ({"keep_slots": "v1"}, "formation.keep_slots: expected a list"),
    ({"assign_slots": "fixed", "keep_slots": ["v1"]}, "expected no keep_slots with "
                                                     "assign_slots: fixed"),
    ({"assign": "auto"}, "did you mean 'assign_slots'?"),
])
def test_a_bad_formation_section_is_one_clear_error(formation: dict[str, Any],
                                                    message: str) -> None:
    raw = shuffled()
    raw["formation"] = formation
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        parse_config(raw, source="f.yaml")


# ------------------------------------------------------------------------------ the plan

def test_the_plan_uncrosses_the_homes_and_keeps_what_the_file_pins() -> None:
    x, off = np.array(HOMES), np.array(OFFSETS)
    plan = plan_assembly(x, np.zeros(3), off)
    assert plan.slot_of.tolist() == [3, 2, 1, 0] and plan.changed
    assert plan.file_min_separation_m < 1e-9            # the file's straight paths meet
    assert plan.min_separation_m == pytest.approx(2.0)  # parallel paths, 2 m apart
    # v0 pinned to its own slot: the other three share the rest, v0 still crosses them.
    pinned = plan_assembly(x, np.zeros(3), off, keep=np.array([True, False, False, False]))
    assert pinned.slot_of[0] == 0 and sorted(pinned.slot_of.tolist()) == [0, 1, 2, 3]
    # An unknown position keeps its own slot; at the slots the file's assignment stays.
    x_nan = x.copy()
    x_nan[1] = np.nan
    assert plan_assembly(x_nan, np.zeros(3), off).slot_of[1] == 1
    assert not plan_assembly(off, np.zeros(3), off).changed


def test_a_tie_keeps_the_files_assignment() -> None:
    # Two vehicles on the perpendicular bisector of their slots: both assignments cost the same.
    x = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    off = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    assert plan_assembly(x, np.zeros(3), off).slot_of.tolist() == [0, 1]


def test_the_announcement_names_who_moved_and_the_closest_approach() -> None:
    from gcs_formation.station.assembly import describe

    x, off = np.array(HOMES), np.array(OFFSETS)
    names = [f"v{i}" for i in range(4)]
    auto = describe(plan_assembly(x, np.zeros(3), off), names, parse_config(shuffled()))
    assert auto == ("slot assignment (auto): v0 flies v3's slot, v1 flies v2's slot, v2 flies "
                    "v1's slot, v3 flies v0's slot; closest approach on the way 2.00 m (the "
                    "file's assignment: 0.00 m)")
    cfg = parse_config(shuffled("fixed"))
    fixed = describe(plan_assembly(x, np.zeros(3), off, keep=cfg.kept_slots()), names, cfg)
    assert fixed == ("slot assignment (fixed): every vehicle flies its own slot "
                     "(formation.assign_slots: fixed); closest approach on the way 0.00 m, "
                     "under limits.collision_distance_m 0.4 m")


# ------------------------------------------------------------------------------ offline

def _order_flips(pos: np.ndarray) -> int:
    """Pairs whose order across the formation (y) is reversed between the start and the end:
    vehicles that passed each other."""
    y0, y1 = pos[0, :, 1], pos[-1, :, 1]
    i, j = np.triu_indices(len(y0), 1)
    return int((np.sign(y0[i] - y0[j]) != np.sign(y1[i] - y1[j])).sum())


def test_offline_assembly_from_shuffled_homes_never_crosses() -> None:
    runs = {mode: run_simulation(parse_config(shuffled(mode)), duration_s=6.0, dt_s=0.005,
                                 stop_when_settled=False, record_every=2)
            for mode in ("auto", "fixed")}
    auto, fixed = runs["auto"], runs["fixed"]
    rep_a, rep_f = auto.report(), fixed.report()
    sa, sf = rep_a["settings"]["assignment"], rep_f["settings"]["assignment"]
    assert sa["slots"] == {"v0": "v3", "v1": "v2", "v2": "v1", "v3": "v0"} and sa["changed"]
    assert sf["slots"] == {f"v{i}": f"v{i}" for i in range(4)} and not sf["changed"]
    assert sa["file_min_separation_m"] < 1e-9 and sa["min_separation_m"] == pytest.approx(2.0)
    # The offsets flown are the file's, in the assigned order.
    assert np.array_equal(auto.offsets_m, np.array(OFFSETS)[[3, 2, 1, 0]])

    def final_error(r: Any) -> float:
        return float(np.linalg.norm(r.positions_m[-1] - (r.leader_pos_m[-1] + r.offsets_m),
                                    axis=1).max())
    # Auto: nobody passes anybody, no pair ever closer than the collision distance (0.4 m),
    # and the formation is formed.
    assert _order_flips(auto.positions_m) == 0 and rep_a["collisions"] == 0
    assert rep_a["min_separation_m"] > 1.5 and final_error(auto) < 0.15
    # Fixed: the four meet in the middle, pairs come closer than the collision distance and
    # the formation jams there (metres from its slots after 6 s).
    assert rep_f["collisions"] > 0 and rep_f["min_separation_m"] < 0.4
    assert final_error(fixed) > 1.0


# ------------------------------------------------------------------------------ the station

@pytest.mark.slow
def test_the_station_assigns_the_slots_from_where_the_vehicles_are(tmp_path: Path) -> None:
    """``fly`` against a real ``sim-bridge``: three vehicles whose homes are the reverse of
    their slots' order (a and c would cross through b). The station gives a c's slot and c
    a's when the formation starts, says so (its note, the report, the ``--log`` file and the
    ``.tlog``), and assembles and flies with no pair ever near."""
    from gcs_formation.emulator import EmulatorProcess, fleet_for, free_tcp_base, station_urls
    from gcs_formation.flightlog.tlog import rebuild, report_from
    from tests.test_station_flight import DATA, HOME, finish, gcs

    raw = yaml.safe_load(DATA.read_text())
    slots = {"a": [0.0, -2.0, 0.0], "b": [0.0, 0.0, 0.0], "c": [0.0, 2.0, 0.0]}
    homes = {"a": [-3.0, 2.0, 0.0], "b": [-3.0, 0.0, 0.0], "c": [-3.0, -2.0, 0.0]}
    base = free_tcp_base(3)
    urls = station_urls(3, autopilot="ardupilot", tcp_base=base, udp_ports=[0, 0, 0])
    for v, url in zip(raw["vehicles"], urls, strict=True):
        v.update(url=url, autopilot="ardupilot", offset_m=slots[v["name"]],
                 start_m=homes[v["name"]])
    raw["obstacles"] = []
    raw["station"]["stale_after_s"] = 1.0
    path = tmp_path / "flight.yaml"
    path.write_text(yaml.safe_dump(raw))
    fleet = fleet_for(list(homes), list(homes.values()), autopilot="ardupilot", home=HOME,
                      tcp_base=base, udp_ports=[0, 0, 0], speedup=2.0, model="ideal",
                      extra={"ready_after_s": 1.0})
    report, log, tlog = tmp_path / "report.json", tmp_path / "log.npz", tmp_path / "f.tlog"
    with EmulatorProcess(fleet, workdir=tmp_path):
        rc, _, err = finish(gcs("fly", str(path), "--speedup", "2", "--start-alt", "2",
                                "--no-table", "--report", str(report), "--log", str(log),
                                "--tlog", str(tlog), "--duration", "2"), 240)
    assert rc == 0, err[-3000:]
    said = re.search(r"slot assignment \(auto\): a flies c's slot, c flies a's slot; 1 keeps "
                     r"its own; closest approach on the way ([\d.]+) m \(the file's "
                     r"assignment: ([\d.]+) m\)", err)
    assert said is not None, err[-3000:]
    assert float(said[1]) > 1.9 and float(said[2]) < 0.1
    rep = json.loads(report.read_text())
    got = rep["assignment"]
    assert got["slots"] == {"a": "c", "b": "b", "c": "a"} and got["changed"]
    assert got["offsets_m"]["a"] == slots["c"] and got["offsets_m"]["c"] == slots["a"]
    assert got["min_separation_m"] == pytest.approx(2.0, abs=0.1)
    assert got["file_min_separation_m"] < 0.1
    assert rep["collisions"] == 0 and rep["min_separation_m"] > 1.5
    # The formation phase is measured against the slots flown (against the file's, a and c
    # would be 4 m off all along): well under that, whatever the machine's load.
    err_mean = rep["post_avoidance_error_mean_m"]
    assert err_mean is None or err_mean < 1.0, rep["run"]["events"]
    assert rep["run"]["completed"], rep["run"]["events"]
    assert all(v["landed"] == "on_ground" and not v["armed"] for v in rep["run"]["vehicles"])
    with np.load(log) as data:
        assert data["slot_of"].tolist() == [2, 1, 0]
        assert np.array_equal(data["offsets_m"], np.array([slots["c"], slots["b"], slots["a"]]))
    rb = rebuild(tlog)
    assert rb.slot_of == [2, 1, 0]
    again = report_from(rb)
    assert again["collisions"] == 0

"""Flight-file validation: the paper's file loads exactly, bad files give one exact line.

Malformed files go through the real command line (``gcs_formation.cli.main``) so that the test
also proves the exit status (2) and that no traceback is printed.
"""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from gcs_formation.cli import main
from gcs_formation.config import load_config, parse_config
from gcs_formation.control import PAPER_GAINS, Switches
from gcs_formation.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "vehicles" / "paper-five.yaml"
TRAP = ROOT / "vehicles" / "trap.yaml"

BASE: dict[str, Any] = {
    "name": "two",
    "leader": {"start_m": [0, 0, 0], "target_m": [5, 0, 0]},
    "vehicles": [
        {"name": "a", "offset_m": [0, 0, 0], "url": "udpin://0.0.0.0:14540", "sysid": 1},
        {"name": "b", "offset_m": [0, 1, 0], "url": "udpin://0.0.0.0:14540", "sysid": 2},
    ],
    "topology": {"kind": "ring"},
    "gains": {"alpha": 10},
    "obstacles": [{"center_m": [2, 0, 0], "radius_m": 0.5}],
}


def _set(doc: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    """Copy of ``doc`` with ``a.b[1].c`` set to ``value`` (``DELETE`` removes the key)."""
    doc = copy.deepcopy(doc)
    keys: list[Any] = []
    for part in path.split("."):
        if "[" in part:
            name, idx = part[:-1].split("[")
            keys += [name, int(idx)]
        else:
            keys.append(part)
    node: Any = doc
    for key in keys[:-1]:
        if isinstance(key, str) and key not in node:
            node[key] = {}
        node = node[key]
    if value is DELETE:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return doc


DELETE = object()

# (case id, path to change, new value, expected text after "FILE: ")
BAD = [
    ("unknown-top-key", "gain", {"alpha": 1},
     "gain: expected a known key (got 'gain'; did you mean 'gains'?)"),
    ("unknown-gain", "gains.alpah", 1,
     "gains.alpah: expected a known key (got 'alpah'; did you mean 'alpha'?)"),
    ("unknown-key-no-hint", "limits.zzz", 1,
     "limits.zzz: expected one of accel_mps2, speed_mps, collision_distance_m, "
     "obstacle_margin_m (got 'zzz')"),
    ("wrong-type", "gains.alpha", "ten", "gains.alpha: expected a number (got 'ten')"),
    ("bool-is-not-number", "gains.gamma", True, "gains.gamma: expected a number (got true)"),
    ("non-finite", "gains.alpha", float("nan"),
     "gains.alpha: expected a finite number (got nan)"),
    ("infinite-vector", "leader.target_m", [1, float("inf"), 0],
     "leader.target_m[1]: expected a finite number (got inf)"),
    ("negative-gain", "gains.k1", -5, "gains.k1: expected a number >= 0 (got -5)"),
    ("zero-d_o", "gains.d_o", 0, "gains.d_o: expected a number > 0 (got 0)"),
    ("short-vector", "vehicles[1].offset_m", [1, 2],
     "vehicles[1].offset_m: expected a list of 3 numbers (got 2 items)"),
    ("scalar-vector", "vehicles[0].start_m", 3,
     "vehicles[0].start_m: expected a list of 3 numbers (got 3)"),
    ("duplicate-name", "vehicles[1].name", "a",
     "vehicles[1].name: expected a name not used by vehicles[0] (got 'a')"),
    ("duplicate-url-sysid", "vehicles[1].sysid", 1,
     "vehicles[1].sysid: expected a (url, sysid) pair not used by vehicles[0] "
     "(got udpin://0.0.0.0:14540 sysid 1)"),
    ("vehicle-sysid-255", "vehicles[0].sysid", 255,
     "vehicles[0].sysid: expected an integer in 1..254 (got 255)"),
    ("unknown-vehicle-in-edge", "topology", {"edges": [["a", "c"]]},
     "topology.edges[0][1]: expected a vehicle name (got 'c')"),
    ("unknown-leader-link", "topology.leader_links", ["bb"],
     "topology.leader_links[0]: expected a vehicle name (got 'bb'; did you mean 'b'?)"),
    ("no-vehicles", "vehicles", [],
     "vehicles: expected a list of at least 1 vehicle (got an empty list)"),
    ("missing-vehicles", "vehicles", DELETE,
     "vehicles: expected a list of at least 1 vehicle (missing)"),
    ("missing-offset", "vehicles[0].offset_m", DELETE,
     "vehicles[0].offset_m: expected a list of 3 numbers (missing)"),
    ("bad-variant", "control.variant", "fast",
     "control.variant: expected one of paper, improved (got 'fast')"),
    ("bad-setpoint-form", "control.setpoint_form", "pos",
     "control.setpoint_form: expected one of accel, vel_accel, pos_vel_accel (got 'pos')"),
    ("switch-not-bool", "switches.obstacle_gradient", 1,
     "switches.obstacle_gradient: expected true or false (got 1)"),
    ("station-sysid", "station.sysid", 300,
     "station.sysid: expected an integer in 1..255 (got 300)"),
    ("bad-autopilot", "vehicles[0].autopilot", "inav",
     "vehicles[0].autopilot: expected one of px4, ardupilot (got 'inav')"),
    ("geofence-missing", "geofence", {"kind": "box", "min_m": [0, 0, 0]},
     "geofence.max_m: expected a list of 3 numbers (missing)"),
    ("negative-radius", "obstacles[0].radius_m", -1,
     "obstacles[0].radius_m: expected a number >= 0 (got -1)"),
    ("sal-exponent", "gains.a", 2, "gains.a: expected a number in (0, 1] (got 2)"),
    ("origin-latitude", "origin", {"lat_deg": 95, "lon_deg": 8, "alt_m": 400},
     "origin.lat_deg: expected a latitude in -90..90 (got 95)"),
]


def _run_cli(path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    status = main(["simulate", str(path), "--duration", "0.01", "--no-progress"])
    return status, capsys.readouterr().err


@pytest.mark.parametrize(("case", "path", "value", "expected"), BAD, ids=[b[0] for b in BAD])
def test_malformed_file_gives_one_exact_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                             case: str, path: str, value: Any,
                                             expected: str) -> None:
    f = tmp_path / f"{case}.yaml"
    f.write_text(yaml.safe_dump(_set(BASE, path, value), sort_keys=False))
    status, err = _run_cli(f, capsys)
    assert status == 2
    assert err == f"gcs-formation: error: {f}: {expected}\n"


def test_yaml_syntax_error_names_the_line(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "syntax.yaml"
    f.write_text("name: x\nleader:\n  target_m: [1, 2, 3\nvehicles: []\n")
    status, err = _run_cli(f, capsys)
    assert status == 2
    assert err.startswith(f"gcs-formation: error: {f}: line 4, column 9: expected valid YAML (got ")
    assert err.count("\n") == 1


def test_duplicate_key_is_refused_not_silently_overridden(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "dup.yaml"
    f.write_text("vehicles: [{name: a, offset_m: [0, 0, 0]}]\n"
                 "leader: {target_m: [1, 1, 1]}\n"
                 "gains: {alpha: 10, gamma: 2, alpha: 20}\n")
    status, err = _run_cli(f, capsys)
    assert (status, err) == (2, f"gcs-formation: error: {f}: line 3, column 30: expected valid "
                                "YAML (got duplicate key 'alpha')\n")
    # A '<<' merge overridden by an explicit key is YAML's own idiom, not a duplicate.
    f.write_text("vehicles: [{name: a, offset_m: [0, 0, 0]}]\n"
                 "leader: {target_m: [1, 1, 1]}\n"
                 "gains: {<<: {alpha: 10, gamma: 2}, alpha: 20}\n")
    assert load_config(f).gains.alpha == 20


def test_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "nope.yaml"
    status, err = _run_cli(f, capsys)
    assert (status, err) == (2, f"gcs-formation: error: {f}: expected an existing file "
                                "(got no such file)\n")


def test_empty_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "empty.yaml"
    f.write_text("# nothing\n")
    status, err = _run_cli(f, capsys)
    assert (status, err) == (2, f"gcs-formation: error: {f}: expected a mapping of flight "
                                "settings (got an empty file)\n")


def test_console_script_exit_status_and_no_traceback(tmp_path: Path) -> None:
    """The installed entry point (a real process) prints the same line and exits 2."""
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(_set(BASE, "gains.alpha", -1)))
    proc = subprocess.run([sys.executable, "-m", "gcs_formation", "simulate", str(f)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr == (f"gcs-formation: error: {f}: gains.alpha: expected a number >= 0 "
                           "(got -1)\n")
    assert proc.stdout == ""


@pytest.mark.parametrize(("argv", "expected"), [
    (["simulate", str(PAPER), "--dt", "nan"],
     "argument --dt: expected a positive finite number (got 'nan') "
     "(see gcs-formation simulate --help)"),
    (["simulate", str(PAPER), "--seed", "x"],
     "argument --seed: invalid int value: 'x' (see gcs-formation simulate --help)"),
    (["simulate", str(PAPER), "--bogus"],
     "unrecognized arguments: --bogus (see gcs-formation --help)"),
])
def test_bad_flag_is_one_line_not_a_usage_dump(argv: list[str], expected: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "gcs_formation", *argv],
                          capture_output=True, text=True, timeout=60)
    assert (proc.returncode, proc.stdout) == (2, "")
    assert proc.stderr == f"gcs-formation: error: {expected}\n"


def test_paper_file_holds_tables_1_to_3_exactly() -> None:
    c = load_config(PAPER)
    assert c.gains == PAPER_GAINS
    assert c.names == ("leader", "follower1", "follower2", "follower3", "follower4")
    np.testing.assert_array_equal(c.offsets_m, [[0, 0, 0], [0.25, 0, 0.5], [0.5, 0.5, 0],
                                                [0.75, 0, 1], [1, 1, 0]])
    np.testing.assert_array_equal(c.starts_m, c.offsets_m)
    np.testing.assert_array_equal(c.leader_start_m, [0, 0, 0])
    np.testing.assert_array_equal(c.leader_target_m, [19, 19, 19])
    np.testing.assert_array_equal(c.obstacles.centers_m, [[2, 2, 4], [4.5, 4.5, 2], [7, 7.5, 6],
                                                          [10, 10, 11.5], [13, 13.5, 12.5],
                                                          [17, 15, 17]])
    np.testing.assert_array_equal(c.obstacles.radii_m, np.zeros(6))
    ring = np.roll(np.eye(5), 1, axis=1) + np.roll(np.eye(5), -1, axis=1)
    np.testing.assert_array_equal(c.adjacency, ring)
    np.testing.assert_array_equal(c.pinning, np.ones(5))
    assert [v.url for v in c.vehicles] == [f"udpin://0.0.0.0:{14540 + i}" for i in range(5)]
    assert [v.sysid for v in c.vehicles] == [1, 2, 3, 4, 5]
    assert {v.autopilot for v in c.vehicles} == {"px4"}
    assert c.origin is not None and c.origin.lat_deg == 47.397742
    assert c.variant == "improved" and c.switches == Switches.for_variant("improved")
    assert c.station.sysid == 255 and c.station.compid == 190 and c.station.rate_hz == 50


def test_defaults_and_derived_values() -> None:
    c = parse_config(BASE, source="base.yaml")
    np.testing.assert_array_equal(c.vehicles[1].start_m, [0, 1, 0])  # leader start + offset
    assert c.gains.alpha == 10 and c.gains.k1 == PAPER_GAINS.k1       # unspecified: Table 1
    assert c.control.loop_period_s is None and c.control.variant == "improved"
    assert c.limits.accel_mps2 is None and c.limits.collision_distance_m == 0.2
    assert c.station.stale_after_s == 0.5 and c.station.control_socket is None
    assert c.geofence is None
    law = c.law()
    assert law.n == 2 and law.d_safe_m == 0.5


def test_variant_switch_overrides_survive_with_variant() -> None:
    doc = _set(BASE, "switches.relative_damping", False)
    c = parse_config(doc, source="x.yaml")
    assert c.switches.relative_damping is False and c.switches.obstacle_gradient is True
    p = c.with_variant("paper")
    assert p.variant == "paper" and p.control.variant == "paper"
    assert p.switches == Switches.for_variant("paper")  # the override equals the paper value
    doc = _set(BASE, "switches.obstacle_gradient", True)
    assert parse_config(doc, source="x.yaml").with_variant("paper").switches.obstacle_gradient
    with pytest.raises(ConfigError, match=r"control.variant: expected one of paper, improved"):
        c.with_variant("fancy")  # type: ignore[arg-type]


def test_topology_kinds_and_leader_links() -> None:
    doc = copy.deepcopy(BASE)
    doc["vehicles"].append({"name": "c", "offset_m": [1, 0, 0]})
    chain = parse_config(_set(doc, "topology", {"kind": "chain", "leader_links": ["a"]}),
                         source="x")
    np.testing.assert_array_equal(chain.adjacency, [[0, 1, 0], [1, 0, 1], [0, 1, 0]])
    np.testing.assert_array_equal(chain.pinning, [1, 0, 0])
    directed = parse_config(_set(doc, "topology", {"edges": [["a", "b"]], "directed": True,
                                                   "weight": 2.0}), source="x")
    np.testing.assert_array_equal(directed.adjacency, [[0, 2, 0], [0, 0, 0], [0, 0, 0]])


def test_sal_threshold_and_geofence_cylinder() -> None:
    doc = _set(BASE, "control.sal_threshold", 0.1)
    doc = _set(doc, "geofence", {"kind": "cylinder", "radius_m": 50, "min_alt_m": 1,
                                 "max_alt_m": 30})
    c = parse_config(doc, source="x")
    assert c.effective_gains().delta == 0.1 and c.gains.delta == PAPER_GAINS.b
    assert c.geofence is not None and c.geofence.kind == "cylinder"
    assert c.geofence.radius_m == 50 and c.geofence.max_alt_m == 30


def test_trap_file_loads() -> None:
    c = load_config(TRAP)
    assert len(c.obstacles) == 1
    # The obstacle sits on the start-target line: the trap depends on it.
    d = c.leader_target_m - c.leader_start_m
    w = c.obstacles.centers_m[0] - c.leader_start_m
    assert np.linalg.norm(np.cross(d, w)) == 0.0 and 0 < w @ d < d @ d


def test_directory_is_not_a_flight_file(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    status, err = _run_cli(tmp_path, capsys)
    assert (status, err) == (2, f"gcs-formation: error: {tmp_path}: expected a readable UTF-8 "
                                "file (got Is a directory)\n")


def test_top_level_must_be_a_mapping(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "list.yaml"
    f.write_text("- 1\n- 2\n")
    status, err = _run_cli(f, capsys)
    assert (status, err) == (2, f"gcs-formation: error: {f}: expected a mapping "
                                "(got a list of 2 items)\n")

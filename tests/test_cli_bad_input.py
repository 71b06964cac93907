"""Bad input to ``fly``: one clear line naming the problem and where, exit status 2."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from gcs_formation.emulator import free_udp_ports

DATA = Path(__file__).parent / "data" / "station-three.yaml"


def fly(path: Path, *extra: str) -> tuple[int, list[str]]:
    r = subprocess.run([sys.executable, "-m", "gcs_formation", "fly", str(path), "--no-table",
                        *extra], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHONUNBUFFERED="1"))
    lines = [ln for ln in r.stderr.splitlines() if not ln.startswith("gcs-formation: pre-flight")]
    return r.returncode, lines


def write(tmp: Path, mutate) -> Path:
    raw = yaml.safe_load(DATA.read_text())
    ports = free_udp_ports(len(raw["vehicles"]))
    for v, p in zip(raw["vehicles"], ports, strict=True):
        v["url"] = f"udpin://127.0.0.1:{p}"
    raw["station"]["connect_timeout_s"] = 1.5
    mutate(raw)
    path = tmp / "bad.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


@pytest.mark.parametrize(("url", "why"), [
    ("carrier-pigeon://loft:1", "unknown scheme 'carrier-pigeon'"),
    ("udpin://host:notaport", "port 'notaport' is not a number"),
    ("tcp://:99999", "port 99999 is out of range"),
    ("serial://", "must be an absolute path"),
])
def test_unknown_url_scheme_or_malformed_url(tmp_path: Path, url: str, why: str) -> None:
    path = write(tmp_path, lambda r: r["vehicles"][1].update(url=url))
    rc, lines = fly(path)
    assert rc == 2
    assert len(lines) == 1, lines
    # Where (file, key, vehicle), what (the URL and why it is wrong).
    assert lines[0].startswith(f"gcs-formation: error: {path}: vehicles[1].url (b): "), lines
    assert repr(url) in lines[0] and why in lines[0], lines


def test_flying_without_an_acceleration_cap_is_refused(tmp_path: Path) -> None:
    path = write(tmp_path, lambda r: r["limits"].update(accel_mps2=None))
    rc, lines = fly(path)
    assert rc == 2
    assert lines == [f"gcs-formation: error: {path}: limits.accel_mps2: required to fly "
                     "(every setpoint's acceleration is capped at it, e.g. 5.0)"]


def test_unreachable_vehicle_times_out_naming_it(tmp_path: Path) -> None:
    path = write(tmp_path, lambda r: None)  # nobody sends to these ports
    rc, lines = fly(path)
    assert rc == 2
    err = [ln for ln in lines if ln.startswith("gcs-formation: error: ")]
    assert len(err) == 1, lines
    assert "gcs-formation: error: a: no HEARTBEAT from sysid 1" in err[0]
    assert "within 1.5 s" in err[0]


def test_two_vehicles_with_one_sysid_on_one_link(tmp_path: Path) -> None:
    def same(r):
        r["vehicles"][2]["url"] = r["vehicles"][1]["url"]
        r["vehicles"][2]["sysid"] = r["vehicles"][1]["sysid"]
    rc, lines = fly(write(tmp_path, same))
    assert rc == 2
    assert len(lines) == 1, lines
    # The config loader names the file, the key and both vehicles' url/sysid.
    assert lines[0].startswith(f"gcs-formation: error: {tmp_path / 'bad.yaml'}: vehicles[2]")
    assert "sysid 2" in lines[0] and "vehicles[1]" in lines[0]


def test_malformed_yaml(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("name: x\nvehicles: [ {name: a, offset_m: [0, 0\n")
    rc, lines = fly(path)
    assert rc == 2
    assert len(lines) == 1 and lines[0].startswith(f"gcs-formation: error: {path}")


def test_bad_numbers_on_the_command_line(tmp_path: Path) -> None:
    rc, lines = fly(DATA, "--speedup", "0")
    assert rc == 2 and lines == ["gcs-formation: error: --speedup: expected a finite number "
                                 "> 0 (got 0)"]

"""``demo --mqtt``: a local mosquitto is started, the printed ``mosquitto_sub`` line watches
it, and a dashboard receives every vehicle's state at the configured rate during the flight,
every payload valid against the schema (real processes: the demo, sim-bridge, mosquitto)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests.mqtt_helpers import Dashboard, definition_for, validate

DATA = Path(__file__).parent / "data" / "station-three.yaml"
ROOT = "gcs-formation/station-three-ardupilot"
RATE_HZ = 5.0   # station.mqtt.rate_hz's default, station time


@pytest.mark.slow
def test_demo_mqtt_streams_every_vehicle_at_the_rate_and_every_payload_fits_the_schema(
        tmp_path: Path) -> None:
    out = tmp_path / "demo-output"
    # As the station's flight tests: a vehicle is stale after 1 s, not 0.5 s (at --speedup 2
    # that is 0.25 s of wall time, which a loaded shared machine can stall for).
    raw = yaml.safe_load(DATA.read_text())
    raw["station"]["stale_after_s"] = 1.0
    scenario = tmp_path / "station-three.yaml"
    scenario.write_text(yaml.safe_dump(raw))
    p = subprocess.Popen(
        [sys.executable, "-m", "gcs_formation", "demo", "--scenario", str(scenario),
         "--autopilot", "ardupilot", "--model", "ideal", "--speedup", "2", "--start-alt", "2",
         "--output", str(out), "--no-table", "--mqtt"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
        env=dict(os.environ, PYTHONUNBUFFERED="1"))
    err_lines: list[str] = []
    sub_line = None
    assert p.stderr is not None
    for line in p.stderr:
        err_lines.append(line)
        if line.strip().startswith("mosquitto_sub "):
            sub_line = line.strip()
            break
    assert sub_line is not None, "".join(err_lines)[-2000:]
    port = int(re.search(r"-p (\d+)", sub_line).group(1))  # type: ignore[union-attr]
    pw_file = Path(re.search(r'cat (\S+)\)', sub_line).group(1))  # type: ignore[union-attr]
    # One reader per pipe, each in its own thread, until the demo exits.
    rest: list[str] = []
    out_lines: list[str] = []
    pumps = [threading.Thread(target=lambda: rest.extend(p.stderr), daemon=True),  # type: ignore[arg-type]
             threading.Thread(target=lambda: out_lines.extend(p.stdout), daemon=True)]  # type: ignore[arg-type]
    for t in pumps:
        t.start()
    # The printed line, run as the operator would (5 messages, then it exits).
    watch = subprocess.run(["bash", "-c", sub_line + " -C 5 -W 60"], capture_output=True,
                           text=True, timeout=90)
    assert watch.returncode == 0, watch.stderr
    assert len(watch.stdout.strip().splitlines()) == 5
    assert all(line.startswith(ROOT + "/") for line in watch.stdout.strip().splitlines())

    dash = Dashboard(port, pw_file.read_text().strip(), ROOT)
    try:
        p.wait(timeout=240)
    finally:
        if p.poll() is None:
            p.kill()
        dash.close()
    for t in pumps:
        t.join(5)
    err = "".join(err_lines + rest)
    stdout = "".join(out_lines)
    assert p.returncode == 0, err[-3000:]
    assert "landed and disarmed: 3/3" in stdout

    msgs = dash.all()
    assert msgs and not dash.raw_errors
    for topic, data, _, _ in msgs:
        validate(definition_for(ROOT, topic), data)
    for name in ("a", "b", "c"):
        t = np.array([d["t_s"] for d in dash.on(f"state/{name}")])
        assert len(t) > 20, (name, len(t))
        rate = (len(t) - 1) / (t[-1] - t[0])
        print(f"state/{name}: {len(t)} messages over {t[-1] - t[0]:.1f} station s: "
              f"{rate:.3f} Hz (configured {RATE_HZ:g})")
        assert abs(rate - RATE_HZ) <= 0.1 * RATE_HZ, (name, rate)
        assert np.all(np.diff(t) > 0)
    form = dash.on("formation")
    assert {f["phase"] for f in form} >= {"formation", "landing"}
    events = [e["kind"] for e in dash.on("events")]
    assert "mode" in events and "armed" in events and "vehicle_text" in events
    online = dash.on("online")
    assert online[-1]["online"] is False and online[-1]["reason"] == "station stopped"
    # Landed at the end, as the state stream says.
    last = {name: dash.on(f"state/{name}")[-1] for name in ("a", "b", "c")}
    assert all(s["landed"] == "on_ground" for s in last.values()), last

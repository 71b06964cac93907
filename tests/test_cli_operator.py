"""The operator commands against a running ``gcs-formation run`` station (real processes:
sim-bridge, the station, one ``gcs-formation <command>`` process per command)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs_formation.emulator import EmulatorProcess
from tests.test_station_flight import scenario


def op(sock: Path, *args: str, timeout: float = 150) -> tuple[int, str, str]:
    r = subprocess.run([sys.executable, "-m", "gcs_formation", *args, "--socket", str(sock)],
                       capture_output=True, text=True, timeout=timeout,
                       env=dict(os.environ, PYTHONUNBUFFERED="1"))
    return r.returncode, r.stdout, r.stderr


@pytest.mark.slow
def test_operator_commands_against_a_running_station(tmp_path: Path) -> None:
    path, fleet, _ = scenario(tmp_path, n=2)
    sock = tmp_path / "gcs.sock"
    with EmulatorProcess(fleet, workdir=tmp_path):
        station = subprocess.Popen(
            [sys.executable, "-m", "gcs_formation", "run", str(path), "--socket", str(sock),
             "--speedup", "2", "--start-alt", "2", "--no-table"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            deadline = time.monotonic() + 90
            while not sock.exists():
                assert station.poll() is None, station.communicate()[1][-2000:]
                assert time.monotonic() < deadline, "station never served its socket"
                time.sleep(0.2)

            rc, out, _ = op(sock, "status")
            assert rc == 0 and "station: connected" in out
            assert "VEHICLE" in out and "\na " in out and "\nb " in out

            # Refusals carry their reason and exit 1.
            rc, _, err = op(sock, "start")
            assert rc == 1 and "cannot start the formation while connected" in err
            rc, _, err = op(sock, "arm", "--vehicle", "zz")
            assert rc == 1 and "no vehicle named 'zz'" in err

            rc, out, _ = op(sock, "arm")
            assert rc == 0 and "a: ok: armed" in out and "b: ok: armed" in out
            rc, out, err = op(sock, "takeoff")
            assert rc == 0, out + err
            assert "a: ok: at 2.00 m above home" in out or "a: ok: at" in out
            rc, out, err = op(sock, "start")
            assert rc == 0 and "OFFBOARD" not in out and "GUIDED, streaming" in out, out + err
            rc, out, _ = op(sock, "status")
            assert rc == 0 and "station: formation" in out and "loop:" in out
            rc, out, _ = op(sock, "stop")
            assert rc == 0 and "a: ok: holding in formation" in out
            rc, out, _ = op(sock, "land", "--vehicle", "b")
            assert rc == 0 and out.strip() == "b: ok: landing"
            rc, out, _ = op(sock, "rtl", "--vehicle", "a")
            assert rc == 0 and out.strip() == "a: ok: returning to launch"
            rc, out, _ = op(sock, "abort")
            assert rc == 0 and "a: ok: landing" in out
            rc, out, _ = op(sock, "status")
            assert "station: aborted" in out
        finally:
            if station.poll() is None:
                station.send_signal(signal.SIGINT)
            try:
                _, err = station.communicate(timeout=150)
            except subprocess.TimeoutExpired:
                station.kill()
                _, err = station.communicate()
        assert station.returncode in (0, 130), err[-2000:]
    assert not sock.exists()


def test_no_station_running(tmp_path: Path) -> None:
    rc, _, err = op(tmp_path / "none.sock", "status", timeout=60)
    assert rc == 2
    assert err.strip().splitlines() == [
        f"gcs-formation: error: no station is running on {tmp_path / 'none.sock'} "
        "(start one with `gcs-formation run FILE`)"]

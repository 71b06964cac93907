"""The crash-safe flight log (.tlog): written by ``fly``, read by pymavlink's own tools, and
rebuilt into a report by ``gcs-formation report`` — after a SIGKILL in flight too."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs_formation.emulator import EmulatorProcess
from gcs_formation.mavlink.tlog import TlogScan, TlogWriter, read_tlog
from tests.test_station_flight import gcs, scenario


def _report(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gcs_formation", "report", *args],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.slow
def test_sigkill_in_flight_leaves_a_tlog_that_mavlogdump_reads_and_report_rebuilds(
        tmp_path: Path) -> None:
    path, fleet, _ = scenario(tmp_path, autopilot="ardupilot", speedup=1.0)
    tlog = tmp_path / "flight.tlog"
    with EmulatorProcess(fleet, workdir=tmp_path):
        p = gcs("fly", str(path), "--start-alt", "2", "--no-table", "--duration", "30",
                "--tlog", str(tlog))
        assert p.stderr is not None
        started = None
        deadline = time.monotonic() + 120
        for line in p.stderr:
            if "formation started" in line:
                started = time.time()
                break
            assert time.monotonic() < deadline, "no formation within 120 s"
        assert started is not None, "fly ended before the formation started"
        time.sleep(4.0)
        killed_at = time.time()
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
    assert p.returncode == -signal.SIGKILL
    # pymavlink's own tool reads it: telemetry, the station's setpoints, events, reference.
    dump = shutil.which("mavlogdump.py")
    assert dump is not None, "mavlogdump.py comes with pymavlink"
    r = subprocess.run([sys.executable, dump, "--types",
                        "LOCAL_POSITION_NED,SET_POSITION_TARGET_LOCAL_NED,STATUSTEXT,DEBUG_VECT",
                        str(tlog)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    for what in ("LOCAL_POSITION_NED", "SET_POSITION_TARGET_LOCAL_NED", "formation started",
                 "name : tick"):
        assert what in r.stdout, what
    # ... and so does mavutil.mavlink_connection(file).
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(tlog))
    count = 0
    while (m := mlog.recv_match(type="LOCAL_POSITION_NED")) is not None:
        count += 1
        last_t = m._timestamp
    assert count > 200
    assert last_t > killed_at - 1.0  # at most the last second lost
    # The report, from the log alone, covers the flight up to the last second.
    out = tmp_path / "rebuilt.json"
    r = _report(str(tlog), "--report", str(out), "--plot", str(tmp_path / "rebuilt.png"))
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    info = rep["tlog"]
    assert info["last_tick_unix_s"] > killed_at - 1.0, (info, killed_at)
    assert rep["run"]["samples"] > 50 * 3  # > 3 s of 50 Hz ticks
    assert rep["run"]["formation_time_s"] > 3.0
    assert rep["collisions"] == 0 and rep["min_separation_m"] > 1.0
    assert any("formation started" in e for e in rep["run"]["events"])
    assert (tmp_path / "rebuilt.png").stat().st_size > 10_000
    assert "arrival_time_s" in r.stdout  # the metrics table


def test_tlog_records_round_trip_and_a_cut_tail_is_skipped(tmp_path: Path) -> None:
    from gcs_formation.mavlink.codec import mav
    from gcs_formation.mavlink.tlog import join_blob

    path = tmp_path / "x.tlog"
    w = TlogWriter(path, flush_s=3600)
    blob = b'{"a": 1}' * 300
    w.blob(blob)
    w.event("short")
    w.event("a station event that is much longer than the fifty characters of one text")
    w.vector("tick", 123_456, 1.0, 2.0, 3.0)
    frame = mav.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(mav.MAVLink(None, 7, 1))
    w.record(frame)
    assert path.stat().st_size > 0  # the blob is flushed at once (the header must survive)
    w.close()
    good = path.read_bytes()
    path.write_bytes(good + good[:20])  # a record cut by a crash
    scan = TlogScan()
    msgs = list(read_tlog(path, scan=scan))
    assert scan.truncated_tail and scan.undecodable == 0
    chunks = {m.fields["seqnr"]: bytes(m.fields["data"]) for m in msgs
              if m.type == "ENCAPSULATED_DATA"}
    assert join_blob(chunks) == blob
    texts = [m.fields for m in msgs if m.type == "STATUSTEXT"]
    assert texts[0]["text"] == "short" and texts[0]["id"] == 0
    long = [t for t in texts if t["id"] != 0]
    assert [t["chunk_seq"] for t in long] == [0, 1]
    assert "".join(t["text"] for t in long).startswith("a station event that is much")
    vec = next(m for m in msgs if m.type == "DEBUG_VECT")
    assert (vec.sysid, vec.compid, vec.fields["time_usec"]) == (255, 190, 123_456)
    hb = next(m for m in msgs if m.type == "HEARTBEAT")
    assert hb.sysid == 7 and not hb.signed


def test_report_refuses_what_is_not_a_station_log(tmp_path: Path) -> None:
    r = _report(str(tmp_path / "nope.tlog"))
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"gcs-formation: error: {tmp_path / 'nope.tlog'}: no such flight log"]
    from gcs_formation.mavlink.codec import mav

    other = tmp_path / "qgc.tlog"
    w = TlogWriter(other)
    w.record(mav.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(mav.MAVLink(None, 1, 1)))
    w.close()
    r = _report(str(other))
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1
    assert "not a gcs-formation flight log" in r.stderr

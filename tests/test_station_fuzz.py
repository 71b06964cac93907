"""The station's parser under fuzz: while it flies, and at the codec (docs/flight-log.md and
``benchmarks/fuzz_station.py`` for the 100,000-frame run)."""

from __future__ import annotations

from pathlib import Path

import pytest

from gcs_formation.mavlink.codec import PeerCodec, mav
from tests.station_fuzz import KINDS, StationFuzzer, fly_fuzzed


@pytest.mark.slow
def test_station_keeps_flying_while_its_links_are_fuzzed(tmp_path: Path) -> None:
    run = fly_fuzzed(tmp_path, frames=4000, duration_s=12.0)
    assert not run["hung"], run["stderr"][-3000:]
    assert run["returncode"] == 0, run["stderr"][-3000:]
    assert "Traceback" not in run["stderr"]
    assert run["injected"] > 2000
    rep = run["report"]
    assert rep["run"]["completed"], rep["run"]["events"]
    assert rep["collisions"] == 0 and rep["min_separation_m"] > 1.0
    assert rep["post_avoidance_error_mean_m"] < 0.3  # the clean bound of this PX4 flight
    assert all(v["landed"] == "on_ground" and not v["armed"] for v in rep["run"]["vehicles"])
    assert not rep["link"]["stale_events"] and not rep["safety"]["events"]
    links = rep["link"]["links"].values()
    assert sum(s["corrupt_frames"] for s in links) > 500
    assert sum(s["invalid_frames"] for s in links) > 100  # the NaN telemetry, dropped


def test_codec_survives_every_kind_and_a_junk_tail_does_not_eat_the_next_datagram() -> None:
    fz = StationFuzzer(7, 1, {1, 2, 3})
    enc = mav.MAVLink(None, 1, 1)
    real = bytes(mav.MAVLink_local_position_ned_message(5, 1.0, 2.0, -3.0, 0, 0, 0).pack(enc))
    codec = PeerCodec(255, 190)
    got = 0
    for kind in KINDS:
        for _ in range(300):
            for m in codec.decode(fz.frame(kind), datagram=True):
                got += m.get_type() == "LOCAL_POSITION_NED" and m.x == 1.0
            # After any junk, the next datagram's real frame is read.
            before = got
            for m in codec.decode(real, datagram=True):
                got += m.get_type() == "LOCAL_POSITION_NED" and m.x == 1.0
            assert got == before + 1, kind
    assert codec.stats.corrupt_frames > 1000 and codec.stats.invalid_frames > 0
    # A frame split across two datagrams (some serial bridges) still decodes.
    codec = PeerCodec(255, 190)
    assert codec.decode(real[:10], datagram=True) == []
    assert [m.get_type() for m in codec.decode(real[10:], datagram=True)] == [
        "LOCAL_POSITION_NED"]

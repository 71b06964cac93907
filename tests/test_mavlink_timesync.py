"""``Vehicle.round_trip_s`` (TIMESYNC) against a real ``sim-bridge``: it measures the link's
round trip, which the station halves into the latency it compensates (docs/station.md)."""

from __future__ import annotations

from emulator_process import running_sim_bridge
from test_mavlink_peer import aio

from gcs_formation.mavlink import Link, Vehicle


@aio
async def test_round_trip_measures_the_links_latency() -> None:
    # 60 ms each way, ±5 ms: the fastest of five exchanges is 110..130 ms plus the machine's
    # own scheduling (which only adds).
    with running_sim_bridge("--latency", "0.06", "--jitter", "0.005", vehicles=1,
                            speedup=1.0, ready_after_s=0.1) as sb:
        async with Link(sb.url(0)) as link, Vehicle(link, 1, name="uav1") as v:
            await v.connect(timeout_s=20)
            rtt = await v.round_trip_s(count=5, timeout_s=1.0)
    assert rtt is not None and 0.11 <= rtt < 0.3, rtt


@aio
async def test_round_trip_is_none_when_nothing_answers() -> None:
    with running_sim_bridge("--loss-in", "1.0", vehicles=1, speedup=1.0,
                            ready_after_s=0.1) as sb:
        async with Link(sb.url(0)) as link, Vehicle(link, 1, name="uav1") as v:
            await v.connect(timeout_s=20, request_streams=False)
            assert await v.round_trip_s(count=2, timeout_s=0.2) is None

"""The station's clock and fixed-rate scheduler: no drift, overruns counted, time scaling."""

from __future__ import annotations

import asyncio
import time

import pytest

from gcs_formation.errors import GcsError
from gcs_formation.station.clock import FixedRate, StationClock


def test_speedup_scales_station_time() -> None:
    clock = StationClock(speedup=20.0)
    w0, s0 = time.monotonic(), clock.now_s()
    asyncio.run(clock.sleep(1.0))  # one station second = 50 ms wall
    w1, s1 = time.monotonic(), clock.now_s()
    assert s1 - s0 >= 1.0
    assert (s1 - s0) == pytest.approx(20.0 * (w1 - w0), rel=0.05)
    # A monotonic stamp converts onto the same scale.
    assert clock.from_monotonic(w1) == pytest.approx(s1, abs=0.05)
    assert clock.to_wall_s(2.0) == pytest.approx(0.1)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_speedup_and_period_refused(bad: float) -> None:
    with pytest.raises(GcsError):
        StationClock(speedup=bad)
    with pytest.raises(GcsError):
        FixedRate(StationClock(), bad)


def test_ticks_stay_on_the_grid_and_overruns_are_counted() -> None:
    period = 0.01
    sched = FixedRate(StationClock(), period)
    seen = []

    async def body() -> None:
        async for tk in sched.ticks():
            seen.append(tk)
            if len(seen) == 10:
                time.sleep(4 * period)  # noqa: ASYNC251 -- a tick that blocks the loop: the next one is late
            if len(seen) >= 40:
                return

    asyncio.run(body())
    t0 = seen[0].scheduled_s
    for tk in seen:
        # The slot is computed from the start time, never accumulated: exact grid, no drift.
        assert tk.scheduled_s == pytest.approx(t0 + tk.index * period, abs=1e-9)
        assert tk.started_s >= tk.scheduled_s - 1e-9
        assert tk.started_s - tk.scheduled_s < period  # after skipping, never a whole period late
    indices = [tk.index for tk in seen]
    assert indices == sorted(set(indices))
    assert sched.stats.overruns >= 1
    assert sched.stats.skipped >= 3  # 4 periods blocked: at least 3 slots missed
    assert indices[-1] >= len(seen) - 1 + 3
    summary = sched.stats.summary()
    assert summary["ticks"] == len(seen)
    assert summary["overruns"] == sched.stats.overruns
    assert summary["achieved_rate_hz"] > 0


def test_scaled_clock_ticks_at_the_station_period() -> None:
    """At speedup 10 a 0.05 s station period is 5 ms of wall time; slots are in station time."""
    clock = StationClock(speedup=10.0)
    sched = FixedRate(clock, 0.05)
    w = []

    async def body() -> None:
        async for tk in sched.ticks():
            w.append((time.monotonic(), tk))
            if len(w) >= 21:
                return

    asyncio.run(body())
    (w0, k0), (w1, k1) = w[0], w[-1]
    station_span = k1.scheduled_s - k0.scheduled_s
    assert station_span == pytest.approx(0.05 * (k1.index - k0.index))
    assert w1 - w0 >= station_span / 10.0 - 1e-3  # never faster than the scaled schedule

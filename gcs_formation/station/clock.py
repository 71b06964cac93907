"""The station's clock and its fixed-rate scheduler.

Why a clock of its own: the bundled emulator can run K times faster than real time
(``sim-bridge --speedup K``). For the formation loop to see the same dynamics, the station's
clock must run K times faster too: one *station second* is ``1/K`` wall seconds. Everything the
station schedules or compares (the loop period, telemetry ages, the staleness limit, mission
timeouts) is in station seconds; ``speedup = 1`` is real time and the only value for real
vehicles.

Station time is derived from ``time.monotonic()`` (never the wall clock, which can jump):
``t = K · (monotonic() − monotonic_at_start)``. The MAVLink layer stamps every received message
with ``time.monotonic()``; :meth:`StationClock.from_monotonic` converts such a stamp.

The scheduler wakes tick ``k`` at ``t0 + k·T`` computed from the start time (not by adding
``T`` to the previous wake-up), so rounding and late wake-ups never accumulate into drift. A
tick that starts after the next one was due is an *overrun*; the missed ticks are skipped (not
run back to back), and the schedule stays aligned to ``t0 + k·T``.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field

import numpy as np

from gcs_formation.errors import GcsError


class StationClock:
    """Monotonic station time in seconds, running ``speedup`` times faster than real time."""

    def __init__(self, speedup: float = 1.0, *, monotonic: Callable[[], float] = time.monotonic):
        if not (math.isfinite(speedup) and speedup > 0):
            raise GcsError(f"speedup must be a finite number > 0 (got {speedup!r})")
        self.speedup = float(speedup)
        self._monotonic = monotonic
        self._mono0 = monotonic()

    def now_s(self) -> float:
        """Station seconds since this clock was created."""
        return (self._monotonic() - self._mono0) * self.speedup

    def from_monotonic(self, mono_s: float) -> float:
        """Convert a ``time.monotonic()`` stamp (e.g. a telemetry receive time) to station time."""
        return (mono_s - self._mono0) * self.speedup

    def to_wall_s(self, station_s: float) -> float:
        """A station-time duration in real seconds (for ``asyncio`` timeouts)."""
        return station_s / self.speedup

    async def sleep(self, station_s: float) -> None:
        """Sleep for a station-time duration."""
        await asyncio.sleep(max(0.0, station_s) / self.speedup)

    async def sleep_until(self, station_t: float) -> None:
        """Sleep until the station clock reads ``station_t`` (returns at once if past)."""
        delay = station_t - self.now_s()
        if delay > 0:
            await asyncio.sleep(delay / self.speedup)


@dataclass
class TickStats:
    """What the scheduler measured, all in station seconds.

    ``lateness_s`` holds, per tick, how late it started against its slot ``t0 + k·T`` (the
    loop's jitter); ``busy_s`` how long the caller's work took (the loop's cost), recorded
    by :meth:`record_busy`. Bounded ring buffers (the newest ``keep`` values) so that a station
    left running for hours does not grow without limit.
    """

    period_s: float
    keep: int = 200_000
    ticks: int = 0
    overruns: int = 0
    skipped: int = 0
    first_tick_s: float | None = None
    last_tick_s: float | None = None
    _lateness: list[float] = field(default_factory=list)
    _busy: list[float] = field(default_factory=list)

    def record_tick(self, lateness_s: float, now_s: float) -> None:
        self.ticks += 1
        if self.first_tick_s is None:
            self.first_tick_s = now_s
        self.last_tick_s = now_s
        self._push(self._lateness, lateness_s)

    def record_busy(self, busy_s: float) -> None:
        self._push(self._busy, busy_s)

    def _push(self, buf: list[float], value: float) -> None:
        buf.append(value)
        if len(buf) > self.keep:
            del buf[: len(buf) - self.keep]

    @property
    def achieved_rate_hz(self) -> float:
        """Ticks per station second between the first and the last tick."""
        if self.ticks < 2 or self.first_tick_s is None or self.last_tick_s is None:
            return 0.0
        span = self.last_tick_s - self.first_tick_s
        return (self.ticks - 1) / span if span > 0 else 0.0

    def summary(self) -> dict[str, float | int]:
        """JSON-ready figures: rate, overruns, lateness (jitter) and busy-time percentiles."""
        late = np.asarray(self._lateness, dtype=float)
        busy = np.asarray(self._busy, dtype=float)

        def pct(a: np.ndarray, q: float) -> float:
            return float(np.percentile(a, q)) if a.size else 0.0

        return {
            "period_s": self.period_s,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "skipped_ticks": self.skipped,
            "achieved_rate_hz": self.achieved_rate_hz,
            "jitter_mean_s": float(late.mean()) if late.size else 0.0,
            "jitter_p99_s": pct(late, 99),
            "jitter_max_s": float(late.max()) if late.size else 0.0,
            "tick_time_mean_s": float(busy.mean()) if busy.size else 0.0,
            "tick_time_p50_s": pct(busy, 50),
            "tick_time_p99_s": pct(busy, 99),
            "tick_time_max_s": float(busy.max()) if busy.size else 0.0,
        }


@dataclass
class AgeStats:
    """Telemetry age at use (station seconds), over active members and ticks."""

    keep: int = 500_000
    _chunks: list[np.ndarray] = field(default_factory=list)
    _count: int = 0

    def add(self, ages: np.ndarray) -> None:
        # One array per tick, not a float per vehicle (200 vehicles: 10,000 a second).
        a = np.array(ages, dtype=float)
        self._chunks.append(a)
        self._count += a.size
        while self._chunks and self._count - self._chunks[0].size >= self.keep:
            self._count -= self._chunks.pop(0).size

    @property
    def samples(self) -> list[float]:
        return self._all().tolist()

    def _all(self) -> np.ndarray:
        a = np.concatenate(self._chunks) if self._chunks else np.zeros(0)
        return a[-self.keep:]

    def summary(self) -> dict[str, float]:
        a = self._all()
        if not a.size:
            return {"telemetry_age_mean_s": 0.0, "telemetry_age_p99_s": 0.0,
                    "telemetry_age_max_s": 0.0}
        return {"telemetry_age_mean_s": float(a.mean()),
                "telemetry_age_p99_s": float(np.percentile(a, 99)),
                "telemetry_age_max_s": float(a.max())}


@dataclass(frozen=True)
class Tick:
    """One tick of the fixed-rate loop: its index, its slot and when it actually started."""

    index: int
    scheduled_s: float
    started_s: float


class FixedRate:
    """Ticks at ``t0 + k·period_s`` on a :class:`StationClock`, with no drift.

    ``async for tick in FixedRate(clock, 0.02).ticks(): ...``. The caller's work runs between
    iterations; if it (or the event loop) makes a tick start later than its successor's slot,
    that counts one overrun and the slots that were missed are skipped.
    """

    def __init__(self, clock: StationClock, period_s: float, *, keep: int = 200_000):
        if not (math.isfinite(period_s) and period_s > 0):
            raise GcsError(f"loop period must be a finite number > 0 s (got {period_s!r})")
        self.clock = clock
        self.period_s = float(period_s)
        self.stats = TickStats(period_s=self.period_s, keep=keep)
        self._t0: float | None = None

    async def ticks(self) -> AsyncIterator[Tick]:
        clock, period = self.clock, self.period_s
        t0 = self._t0 = clock.now_s()
        k = 0
        while True:
            slot = t0 + k * period
            await clock.sleep_until(slot)
            now = clock.now_s()
            lateness = now - slot
            if lateness >= period:
                # Started after the next slot was due: count it, skip what was missed, stay on
                # the grid t0 + k*T rather than re-anchoring (which would drift).
                missed = int(lateness // period)
                self.stats.overruns += 1
                self.stats.skipped += missed
                k += missed
                slot = t0 + k * period
                lateness = now - slot
            self.stats.record_tick(lateness, now)
            yield Tick(index=k, scheduled_s=slot, started_s=now)
            k += 1

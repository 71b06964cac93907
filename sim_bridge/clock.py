"""Simulated time: K times wall time (``--speedup K``), starting at 0 when the process starts.

Every timestamp, interval and timeout in sim_bridge is in sim seconds; only the asyncio sleeps
and timers convert back to wall seconds (divide by K).
"""

from __future__ import annotations

import time


class SimClock:
    """Monotonic simulated clock. ``now()`` is sim seconds since start."""

    def __init__(self, speedup: float = 1.0) -> None:
        if not speedup > 0:
            raise ValueError(f"speedup must be > 0 (got {speedup})")
        self.speedup = float(speedup)
        self._t0 = time.monotonic()
        self.sim_s = 0.0  # advanced by the physics loop in fixed steps

    def wall_target_s(self) -> float:
        """Sim time the wall clock says we should have reached."""
        return (time.monotonic() - self._t0) * self.speedup

    def now(self) -> float:
        """Current sim time (the physics loop's time, so all parts agree on one value)."""
        return self.sim_s

    def slip(self, sim_s: float) -> None:
        """Let the wall clock fall behind by ``sim_s`` of sim time (the loop could not keep up:
        sim time runs slower rather than jumping)."""
        self._t0 += sim_s / self.speedup

    def to_wall(self, sim_dt_s: float) -> float:
        """A sim-time interval as wall seconds."""
        return sim_dt_s / self.speedup

    def wall_of(self, sim_t_s: float) -> float:
        """The monotonic wall time at which sim time ``sim_t_s`` is due."""
        return self._t0 + sim_t_s / self.speedup

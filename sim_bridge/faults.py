"""Link and estimate faults, per vehicle, seeded: wrappers, never part of the physics.

All times are sim seconds since start. Loss is drawn per MAVLink frame (a UDP datagram or one
frame parsed from the TCP stream), so a TCP byte stream is never corrupted by a "loss".
Latency + jitter delays each frame by ``latency_s + U(-jitter_s, +jitter_s)`` (never below 0)
while keeping the order of frames (a frame never overtakes the previous one in its direction).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True, kw_only=True)
class FaultSpec:
    """Faults of one vehicle. Defaults mean "no fault".

    loss_in / loss_out: probability in [0, 1] of dropping a frame towards / from the vehicle.
    latency_s, jitter_s: added one-way delay and its uniform spread (each direction).
    cut_at_s / restore_at_s: the link carries nothing in [cut_at_s, restore_at_s).
    freeze_at_s / freeze_for_s: the reported position/velocity estimate stays at its value of
    freeze_at_s for freeze_for_s seconds (inf = for ever); the true state moves on.
    """

    loss_in: float = 0.0
    loss_out: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    cut_at_s: float | None = None
    restore_at_s: float | None = None
    freeze_at_s: float | None = None
    freeze_for_s: float = math.inf

    def validate(self) -> list[tuple[str, str]]:
        """Problems as (key, message); empty when valid."""
        bad = []
        for name in ("loss_in", "loss_out"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                bad.append((name, f"expected a probability in [0, 1] (got {v})"))
        for name in ("latency_s", "jitter_s", "freeze_for_s"):
            v = getattr(self, name)
            if not (v >= 0.0) or (math.isinf(v) and name != "freeze_for_s"):
                bad.append((name, f"expected a finite number >= 0 (got {v})"))
        for name in ("cut_at_s", "restore_at_s", "freeze_at_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0.0):
                bad.append((name, f"expected a time >= 0 in seconds (got {v})"))
        if self.restore_at_s is not None and self.cut_at_s is None:
            bad.append(("restore_at_s", "needs cut_at_s"))
        if (self.restore_at_s is not None and self.cut_at_s is not None
                and self.restore_at_s <= self.cut_at_s):
            bad.append(("restore_at_s", "must be after cut_at_s"))
        return bad

    @property
    def active(self) -> bool:
        return self != FaultSpec()

    @classmethod
    def keys(cls) -> list[str]:
        return [f.name for f in fields(cls)]


class FaultInjector:
    """Decides, per frame, drop or deliver-after-delay; and whether the estimate is frozen."""

    def __init__(self, spec: FaultSpec, seed: int) -> None:
        self.spec = spec
        self._rng = np.random.default_rng(seed)
        self._last_due = {"in": 0.0, "out": 0.0}

    def link_up(self, now_s: float) -> bool:
        s = self.spec
        if s.cut_at_s is None or now_s < s.cut_at_s:
            return True
        return s.restore_at_s is not None and now_s >= s.restore_at_s

    def delay_or_drop(self, direction: str, now_s: float) -> float | None:
        """Sim-seconds delay for a frame going ``direction`` ('in' | 'out'), or None to drop it."""
        s = self.spec
        if not self.link_up(now_s):
            return None
        loss = s.loss_in if direction == "in" else s.loss_out
        if loss > 0.0 and self._rng.random() < loss:
            return None
        if s.latency_s == 0.0 and s.jitter_s == 0.0:
            return 0.0
        d = s.latency_s
        if s.jitter_s > 0.0:
            d += self._rng.uniform(-s.jitter_s, s.jitter_s)
        due = max(now_s + max(d, 0.0), self._last_due[direction])
        self._last_due[direction] = due
        return due - now_s

    def frozen(self, now_s: float) -> bool:
        s = self.spec
        return s.freeze_at_s is not None and s.freeze_at_s <= now_s < s.freeze_at_s + s.freeze_for_s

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

#: Keys that are a time (sim s) or None (the fault is off).
TIME_KEYS = ("cut_at_s", "restore_at_s", "freeze_at_s", "jump_at_s", "leave_mode_at_s",
             "battery_at_s")
#: Durations that may be ``inf`` (for ever).
FOR_EVER_KEYS = ("freeze_for_s", "jump_for_s")


@dataclass(frozen=True, kw_only=True)
class FaultSpec:
    """Faults of one vehicle. Defaults mean "no fault".

    loss_in / loss_out: probability in [0, 1] of dropping a frame towards / from the vehicle.
    latency_s, jitter_s: added one-way delay and its uniform spread (each direction).
    cut_at_s / restore_at_s: the link carries nothing in [cut_at_s, restore_at_s).
    freeze_at_s / freeze_for_s: the reported position/velocity estimate stays at its value of
    freeze_at_s for freeze_for_s seconds (inf = for ever); the true state moves on.
    jump_at_s / jump_for_s, jump_north_m / jump_east_m: the reported position is offset by
    (north, east) metres from jump_at_s for jump_for_s seconds (inf = for ever), as after a GPS
    glitch that the estimator took in; the autopilot still flies on the true state.
    leave_mode_at_s: the first time the vehicle is in its setpoint mode (PX4 OFFBOARD, ArduPilot
    GUIDED) at or after this time it leaves it for its hold mode (PX4 AUTO.LOITER, ArduPilot
    LOITER), as when a pilot flips the mode switch: from then on it ignores setpoints.
    wind_north_mps / wind_east_mps, gust_std_mps: steady wind (the air's velocity, NED) and
    gusts (rms per horizontal axis, physics ``Environment``), from the start, one gust field
    for the whole fleet (seeded by the fleet's seed); they act through the model's drag
    (nothing on the ``ideal`` model, which has none).
    battery_at_s / battery_pct: the battery's remaining charge drops to battery_pct at
    battery_at_s (a failing cell); before, it drains while armed (``vehicle.BATTERY_DRAIN``).
    home_up_m: the HOME_POSITION the vehicle reports lies home_up_m above where it stands
    (altitude + home_up_m, local z - home_up_m; the EKF origin is unchanged) until it first
    arms, when it is set where it stands: the home PX4's commander leaves after a flight
    (its in-flight home-altitude correction moves it by steps of over 1 m, and a disarmed
    vehicle is re-homed only once 1.5 m away; measured on PX4 SIH, docs/sitl.md).
    """

    loss_in: float = 0.0
    loss_out: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    cut_at_s: float | None = None
    restore_at_s: float | None = None
    freeze_at_s: float | None = None
    freeze_for_s: float = math.inf
    jump_at_s: float | None = None
    jump_for_s: float = math.inf
    jump_north_m: float = 0.0
    jump_east_m: float = 0.0
    leave_mode_at_s: float | None = None
    wind_north_mps: float = 0.0
    wind_east_mps: float = 0.0
    gust_std_mps: float = 0.0
    battery_at_s: float | None = None
    battery_pct: float = 0.0
    home_up_m: float = 0.0

    def validate(self) -> list[tuple[str, str]]:
        """Problems as (key, message); empty when valid."""
        bad = []
        for name in ("loss_in", "loss_out"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                bad.append((name, f"expected a probability in [0, 1] (got {v})"))
        for name in ("latency_s", "jitter_s", "freeze_for_s", "jump_for_s", "gust_std_mps"):
            v = getattr(self, name)
            if not (v >= 0.0) or (math.isinf(v) and name not in FOR_EVER_KEYS):
                bad.append((name, f"expected a finite number >= 0 (got {v})"))
        for name in ("jump_north_m", "jump_east_m", "wind_north_mps", "wind_east_mps",
                     "home_up_m"):
            v = getattr(self, name)
            if not math.isfinite(v):
                bad.append((name, f"expected a finite number (got {v})"))
        if not (0.0 <= self.battery_pct <= 100.0):
            bad.append(("battery_pct", f"expected a percentage in [0, 100] (got "
                                       f"{self.battery_pct})"))
        for name in TIME_KEYS:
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
    def wind(self) -> bool:
        """Whether the vehicle flies in wind or gusts (its physics environment changes)."""
        return bool(self.wind_north_mps or self.wind_east_mps or self.gust_std_mps)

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
        self._left_mode = False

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

    def jump_ned_m(self, now_s: float) -> tuple[float, float] | None:
        """The (north, east) offset of the reported position at ``now_s``, or None."""
        s = self.spec
        if s.jump_at_s is not None and s.jump_at_s <= now_s < s.jump_at_s + s.jump_for_s:
            return s.jump_north_m, s.jump_east_m
        return None

    def leave_mode_due(self, now_s: float) -> bool:
        """True once, at the first call at or after ``leave_mode_at_s`` (the caller asks only
        while the vehicle is in its setpoint mode)."""
        s = self.spec
        if s.leave_mode_at_s is None or now_s < s.leave_mode_at_s or self._left_mode:
            return False
        self._left_mode = True
        return True

    def battery_cap_pct(self, now_s: float) -> float | None:
        """The most the battery can hold from now on (the failed cell), or None."""
        s = self.spec
        return s.battery_pct if s.battery_at_s is not None and now_s >= s.battery_at_s else None

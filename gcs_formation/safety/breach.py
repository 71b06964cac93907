"""What the safety supervisor reports: :class:`Breach`, the event kinds and their responses,
and the per-element debounce the supervisor and the flight-wide watch share.

Pure (numpy only). The policy these kinds implement is written down in docs/safety.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

#: Kinds that escalate (the configured action, then the second action).
BREACH_KINDS = ("separation", "obstacle", "speed", "formation_error", "geofence")
#: What each other kind does: ``out`` takes the vehicle out of the formation like a stale one
#: (the formation holds; it is commanded to hover, except after ``mode``: its new mode is in
#: charge); ``land_vehicle`` takes it out and lands it; ``hold_formation`` holds the whole
#: formation; ``land`` lands every vehicle.
RESPONSES = {"tracking": "out", "mode": "out", "jump": "out", "frozen": "out",
             "battery_low": "land_vehicle",
             "leader_stall": "hold_formation", "operator_lost": "land"}
#: Kinds that take one vehicle out of the formation (like staleness), without escalating.
OUT_KINDS = tuple(k for k, r in RESPONSES.items() if r in ("out", "land_vehicle"))

EPS = 1e-9


@dataclass(frozen=True)
class Breach:
    """One breach (or out-of-formation event) as it started.

    ``vehicles`` / ``indices``: who (two for ``separation``). ``value``: the measured figure
    (m, m/s; for ``mode`` 0), ``bound``: the limit it broke (the speed bound includes the
    margin). ``t_s``: station time. ``text``: the one-line account, names and figures.
    """

    kind: str
    vehicles: tuple[str, ...]
    indices: tuple[int, ...]
    value: float
    bound: float
    t_s: float
    text: str
    obstacle: int | None = None
    mode: str | None = None

    @property
    def escalates(self) -> bool:
        return self.kind in BREACH_KINDS

    @property
    def response(self) -> str:
        """What a non-escalating event does (``RESPONSES``); ``escalate`` for a breach."""
        return "escalate" if self.escalates else RESPONSES[self.kind]

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind, "vehicles": list(self.vehicles),
                               "value": self.value, "bound": self.bound, "t_s": self.t_s,
                               "text": self.text}
        if self.obstacle is not None:
            out["obstacle"] = self.obstacle
        if self.mode is not None:
            out["mode"] = self.mode
        return out


def norm(a: np.ndarray) -> np.ndarray:
    """Row norms over the last axis (cheaper than ``np.linalg.norm`` on small arrays)."""
    return np.sqrt((a * a).sum(axis=-1))


class Debounce:
    """Per-element debounce and report-once latch over a boolean array of fixed shape.

    Start times are +inf when not running, so ``now - since`` is -inf there. Nominal flight
    has nothing true and nothing pending: that case costs one ``any()``.
    """

    def __init__(self, shape: tuple[int, ...]):
        self.since = np.full(shape, np.inf)      # first tick of the current run of trues
        self.clear = np.full(shape, np.inf)      # first tick of the current run of falses
        self.reported = np.zeros(shape, dtype=bool)
        self._none = np.zeros(shape, dtype=bool)
        self._idle = True                        # no run of trues, nothing reported

    def update(self, now_s: float, cond: np.ndarray, hold_s: float, clear_s: float
               ) -> np.ndarray:
        """Elements whose breach starts now (held ``hold_s``, not reported since cleared)."""
        if self._idle and not cond.any():
            return self._none
        self.since[cond & np.isinf(self.since)] = now_s
        self.since[~cond] = np.inf
        fire = cond & ~self.reported & (now_s - self.since >= hold_s - EPS)
        self.reported |= fire
        self.clear[~self.reported | cond] = np.inf
        self.clear[self.reported & ~cond & np.isinf(self.clear)] = now_s
        rearm = self.reported & ~cond & (now_s - self.clear >= clear_s - EPS)
        self.reported[rearm] = False
        self.clear[rearm] = np.inf
        self._idle = not (self.reported.any() or cond.any())
        return fire

    def forget(self, index: Any) -> None:
        self.since[index] = np.inf
        self.clear[index] = np.inf
        self.reported[index] = False
        self._idle = not (self.reported.any() or np.isfinite(self.since).any())

"""The safety policy's flight-wide checks (docs/safety.md), beside the supervisor's limits.

Pure (numpy; no I/O, no clock): :meth:`FlightWatch.check` is called by
``supervisor.Supervisor.check`` once per tick with what the loop measured and returns the
:class:`~gcs_formation.safety.breach.Breach` es that start on that tick:

``geofence``
    a flown vehicle's measured position outside ``geofence:`` for ``debounce_s`` (a breach:
    it escalates like a separation). The controller only clips what it *sends* into the
    fence; a vehicle blown or flown out of it shows here.
``jump``
    a new sample of a flown vehicle whose position moved more than ``jump_max_m`` farther
    than its velocities explain since its previous sample (``|Δp − ½(v₀ + v₁)Δt|``, Δt on the
    vehicle's own clock): a GPS glitch or an estimator reset. Fires on that sample (a jump is
    one discrete event); the vehicle leaves the formation and is commanded to hover, because
    the law would otherwise pull it — and its real airframe — toward where its estimate went.
``frozen``
    a flown vehicle's new samples repeat its position and velocity bit for bit while that
    velocity would have moved it more than ``FROZEN_MIN_M``: a real estimate never repeats
    exactly while it moves, a stuck estimator (or a stuck telemetry path) does. Out of the
    formation, commanded to hover (on ``jump_max_m``'s switch: both are estimate faults).
``battery_low``
    a flown vehicle reports less than ``battery_low_pct`` % (debounced): it leaves the
    formation and lands.
``leader_stall``
    the leader reference, released and not at its target, came less than
    ``STALL_PROGRESS_M`` closer to the target in ``leader_stall_s``: the formation is stuck
    (a local minimum the loop-closure force did not leave): it holds.
``operator_lost``
    no operator heartbeat on the control socket for ``operator_timeout_s`` while flying:
    every vehicle lands.

Shapes as in the supervisor: (n, 3) ENU common-frame positions / velocities, (n,) masks.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np

from gcs_formation.config import SafetyConfig
from gcs_formation.safety.breach import EPS, Breach, Debounce, norm

#: ``leader_stall``: the reference must come at least this much closer to its target (m).
STALL_PROGRESS_M = 0.1
#: ``jump``: samples farther apart than this on the vehicle's clock are not compared (after a
#: gap the velocity no longer tells where the vehicle should be).
JUMP_MAX_GAP_S = 1.0
#: ``frozen``: how far (m) the repeated velocity must have carried the vehicle.
FROZEN_MIN_M = 0.1


class FlightWatch:
    """The checks of the module docstring for ``names`` (n vehicles); ``geofence``: the
    flight file's (``config.Geofence`` or None), in the frame of the positions."""

    def __init__(self, names: Sequence[str], *, config: SafetyConfig,
                 geofence: Any = None):
        self.names = tuple(names)
        n = len(self.names)
        self.config = config
        self.geofence = geofence
        self._fence = Debounce((n,))
        self._battery = Debounce((n,))
        self._prev_t = np.full(n, np.nan)
        self._prev_pos = np.zeros((n, 3))
        self._prev_vel = np.zeros((n, 3))
        self._same_since = np.full(n, np.nan)     # sample time of the first repeat
        self._frozen_reported = np.zeros(n, dtype=bool)
        self._leader: deque[tuple[float, float]] = deque()
        self._stall_reported = False
        self._operator_reported = False

    def forget(self, index: int) -> None:
        self._fence.forget(index)
        self._battery.forget(index)
        self._prev_t[index] = np.nan
        self._same_since[index] = np.nan
        self._frozen_reported[index] = False

    def check(self, now_s: float, pos: np.ndarray, vel: np.ndarray, flown: np.ndarray, *,
              sample_s: np.ndarray | None = None, battery_pct: np.ndarray | None = None,
              leader_pos_m: np.ndarray | None = None, target_m: np.ndarray | None = None,
              released: bool = False, operator_age_s: float | None = None) -> list[Breach]:
        """``sample_s`` (n,): each state's time on its vehicle's clock (NaN: unknown);
        ``battery_pct`` (n,) (NaN: not reported); ``leader_pos_m`` / ``target_m`` (3,) the
        leader reference and its target, ``released``: the reference is free to move (not
        held); ``operator_age_s``: seconds since the operator's last heartbeat (None: not
        watched)."""
        out: list[Breach] = []
        if self.geofence is not None:
            out += self._check_fence(now_s, pos, flown)
        if self.config.jump_max_m is not None and sample_s is not None:
            out += self._check_jump(now_s, pos, vel, flown, np.asarray(sample_s, dtype=float))
        if self.config.battery_low_pct is not None and battery_pct is not None:
            out += self._check_battery(now_s, np.asarray(battery_pct, dtype=float), flown)
        if self.config.leader_stall_s is not None and leader_pos_m is not None \
                and target_m is not None:
            out += self._check_stall(now_s, np.asarray(leader_pos_m, dtype=float),
                                     np.asarray(target_m, dtype=float), released)
        if self.config.operator_timeout_s is not None and operator_age_s is not None:
            out += self._check_operator(now_s, operator_age_s)
        return out

    def _check_fence(self, now_s: float, pos: np.ndarray, flown: np.ndarray) -> list[Breach]:
        from gcs_formation.control.limits import fence_distance

        finite = np.isfinite(pos).all(axis=1)
        depth = np.full(len(pos), -np.inf)
        if finite.any():
            dist, _ = fence_distance(pos[finite], self.geofence)
            depth[finite] = -dist.min(axis=1)     # > 0 outside, by that much
        cfg = self.config
        fire = self._fence.update(now_s, flown & (depth > 0), cfg.debounce_s, cfg.clear_s)
        return [Breach("geofence", (self.names[int(v)],), (int(v),), float(depth[v]), 0.0,
                       now_s, f"{self.names[int(v)]} {depth[v]:.2f} m outside the geofence "
                              f"({self.geofence.kind})")
                for v in np.flatnonzero(fire)]

    def _check_jump(self, now_s: float, pos: np.ndarray, vel: np.ndarray, flown: np.ndarray,
                    sample_s: np.ndarray) -> list[Breach]:
        bound = self.config.jump_max_m
        assert bound is not None
        new = np.isfinite(sample_s) & (sample_s != self._prev_t)
        dt = sample_s - self._prev_t
        comparable = new & flown & np.isfinite(dt) & (dt > 0) & (dt <= JUMP_MAX_GAP_S)
        out: list[Breach] = []
        if comparable.any():
            expected = self._prev_pos + 0.5 * (self._prev_vel + vel) * dt[:, None]
            err = norm(pos - expected)
            for v in np.flatnonzero(comparable & (err > bound)):
                name = self.names[int(v)]
                out.append(Breach(
                    "jump", (name,), (int(v),), float(err[v]), float(bound), now_s,
                    f"{name}'s position jumped {err[v]:.2f} m in {dt[v]:.3f} s beyond what its "
                    f"velocity explains (> safety.jump_max_m {bound:g} m): GPS glitch or "
                    "estimator reset"))
        out += self._check_frozen(now_s, pos, vel, flown, sample_s, new)
        self._prev_t = np.where(new, sample_s, self._prev_t)
        self._prev_pos[new] = pos[new]
        self._prev_vel[new] = vel[new]
        return out

    def _check_frozen(self, now_s: float, pos: np.ndarray, vel: np.ndarray,
                      flown: np.ndarray, sample_s: np.ndarray, new: np.ndarray
                      ) -> list[Breach]:
        same = new & np.isfinite(self._prev_t) & (pos == self._prev_pos).all(axis=1) \
            & (vel == self._prev_vel).all(axis=1)
        moved = new & ~same
        self._same_since[moved] = np.nan
        self._frozen_reported[moved] = False
        start = same & np.isnan(self._same_since)
        self._same_since[start] = self._prev_t[start]
        span = sample_s - self._same_since
        carried = norm(vel) * np.where(np.isfinite(span), span, 0.0)
        fire = same & flown & ~self._frozen_reported & (carried > FROZEN_MIN_M)
        self._frozen_reported |= fire
        return [Breach("frozen", (self.names[int(v)],), (int(v),), float(span[v]),
                       FROZEN_MIN_M, now_s,
                       f"{self.names[int(v)]}'s estimate is frozen: the same position and "
                       f"velocity ({norm(vel)[v]:.2f} m/s) for {span[v]:.2f} s")
                for v in np.flatnonzero(fire)]

    def _check_battery(self, now_s: float, pct: np.ndarray, flown: np.ndarray
                       ) -> list[Breach]:
        bound = self.config.battery_low_pct
        assert bound is not None
        cfg = self.config
        low = flown & np.isfinite(pct) & (pct < bound)
        fire = self._battery.update(now_s, low, cfg.debounce_s, cfg.clear_s)
        return [Breach("battery_low", (self.names[int(v)],), (int(v),), float(pct[v]),
                       float(bound), now_s,
                       f"{self.names[int(v)]} battery at {pct[v]:.0f} % (< "
                       f"safety.battery_low_pct {bound:g} %)")
                for v in np.flatnonzero(fire)]

    def _check_stall(self, now_s: float, leader: np.ndarray, target: np.ndarray,
                     released: bool) -> list[Breach]:
        window = self.config.leader_stall_s
        assert window is not None
        dist = float(np.linalg.norm(leader - target))
        hist = self._leader
        if not released or dist <= STALL_PROGRESS_M:
            hist.clear()
            self._stall_reported = False
            return []
        hist.append((now_s, dist))
        while len(hist) > 1 and hist[1][0] <= now_s - window + EPS:
            hist.popleft()
        t0, d0 = hist[0]
        if self._stall_reported or now_s - t0 < window - EPS or d0 - dist >= STALL_PROGRESS_M:
            return []
        self._stall_reported = True
        return [Breach("leader_stall", (), (), d0 - dist, STALL_PROGRESS_M, now_s,
                       f"the leader reference came {d0 - dist:.3f} m closer to its target in "
                       f"{window:g} s (< {STALL_PROGRESS_M:g} m; safety.leader_stall_s), "
                       f"{dist:.2f} m from it: the formation is stuck")]

    def _check_operator(self, now_s: float, age_s: float) -> list[Breach]:
        bound = self.config.operator_timeout_s
        assert bound is not None
        if age_s <= bound:
            self._operator_reported = False
            return []
        if self._operator_reported:
            return []
        self._operator_reported = True
        return [Breach("operator_lost", tuple(self.names), tuple(range(len(self.names))),
                       float(age_s), float(bound), now_s,
                       f"no operator heartbeat for {age_s:.1f} s (> safety.operator_timeout_s "
                       f"{bound:g} s)")]

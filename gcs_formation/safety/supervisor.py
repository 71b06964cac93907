"""The safety supervisor: the flight's limits checked against what the station measures.

Pure logic (numpy; no I/O, no clock, no asyncio). :meth:`Supervisor.check` is called once per
loop tick with the measured state and returns the breaches that *start* on that tick;
:meth:`Supervisor.decide` picks the action for them; the formation loop
(``gcs_formation.station.loop``) applies it and the station commands the vehicles. Why here and
not in the controller: the controller's clamps bound what is *sent*; on real vehicles what is
flown differs (ArduCopter SITL flew 0.34 m apart with a 1 m collision distance, 2 m inside an
obstacle, 5.4 m/s under a 5 m/s cap, and one vehicle ignored its setpoints after leaving
GUIDED), and only measurements show that.

Arrays: ENU common frame of the flight (the scenario moved up by the start altitude: the
obstacles must be given in that frame too, as ``core.shifted_law`` does), (n, 3) float, one
row per vehicle, metres and m/s. Times: station seconds.

Checks, over the vehicles the station is flying (``active``: in the formation and streamed)
whose telemetry is fresh (``known``):

``separation``
    two vehicles closer than ``collision_distance_m`` centre to centre; every pair with at
    least one vehicle in the formation (a vehicle already out still has a body).
``obstacle``
    a vehicle closer to an obstacle's centre than its radius (the paper's point obstacles,
    radius 0, can never be entered).
``speed``
    a vehicle's measured speed above ``speed_limit_mps × (1 + speed_margin)``.
``formation_error``
    a vehicle farther than ``formation_error_max_m`` from its slot (leader reference +
    offset); off by default.
``tracking``
    a vehicle whose position stops following its setpoints: farther than
    ``tracking_error_max_m`` from the position setpoint last sent to it (the measurement moved
    along its velocity to the setpoint's time) on every tick for ``tracking_timeout_s``, *and*
    in that time its slot moved at least twice that bound while the vehicle covered less than
    a tenth of the slot's distance. Why the
    second part: the station's model-based position setpoint never leads the measurement by
    more than the controller's model radius (``LoopSettings.model_radius_m``, 0.5 m), so a
    vehicle that merely lags (PX4 SIH tracks a trajectory ≈ 0.5 s late: at 1 m/s that is the
    whole radius) sits at the same distance as one that stopped; the lagging one moves as far
    as its slot, the stopped one does not (nor does an emulator that falls behind real time
    on an overloaded machine stop its vehicles). The bound must be below the model radius to
    ever fire; while the formation holds (slots at rest) nothing can be told and nothing
    fires.
``mode``
    a vehicle that was seen in its autopilot's setpoint mode (PX4 OFFBOARD, ArduPilot GUIDED)
    while flown and now is not: its setpoints are ignored from now on. Fires at the first tick
    that sees it (a HEARTBEAT's mode is a discrete report, not a noisy sample); the station
    calls :meth:`Supervisor.expect_mode_change` before it changes a mode itself (land, RTL).

The first four are *breaches*: they escalate (``action`` for the first, ``second_action`` for
every later one; breaches that start on the same tick are one incident). ``tracking`` and
``mode`` take the vehicle out of the formation, like a stale one, without escalating.

Debounce: a condition is a breach once it has held on every tick for ``debounce_s`` (default
0.1 s: 6 consecutive ticks at 50 Hz, where one telemetry sample is used by one or two ticks),
so one noisy sample never fires. An ongoing breach is reported once; it is reported again only
after it has been clear on every tick for ``clear_s`` (default 1 s).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from gcs_formation.config import SafetyConfig
from gcs_formation.control.forces import pairs_within
from gcs_formation.safety.breach import BREACH_KINDS, EPS, OUT_KINDS, RESPONSES, Breach
from gcs_formation.safety.breach import Debounce as _Debounce
from gcs_formation.safety.breach import norm as _norm
from gcs_formation.safety.watch import FlightWatch

__all__ = ["BREACH_KINDS", "OUT_KINDS", "RESPONSES", "Breach", "Supervisor"]

_EPS = EPS
#: ``tracking``: a vehicle far from its setpoint "stopped following" if it covered less than
#: this fraction of the distance its slot covered over ``tracking_timeout_s``.
TRACKING_PROGRESS = 0.1


class Supervisor:
    """The checks of the module docstring for ``names`` (n vehicles).

    ``offsets_m`` (n, 3): formation offsets (slots = leader reference + offsets).
    ``obstacle_centers_m`` (m, 3), ``obstacle_radii_m`` (m,): in the frame of the positions.
    ``collision_distance_m``, ``speed_limit_mps`` (None: no speed check): the flight's limits.
    ``config``: the flight file's ``safety:`` section.
    """

    def __init__(self, names: Sequence[str], *, offsets_m: np.ndarray,
                 collision_distance_m: float, speed_limit_mps: float | None,
                 obstacle_centers_m: np.ndarray | None = None,
                 obstacle_radii_m: np.ndarray | None = None,
                 config: SafetyConfig | None = None, geofence: Any = None,
                 target_m: np.ndarray | None = None):
        self.names = tuple(names)
        n = len(self.names)
        self.offsets_m = np.asarray(offsets_m, dtype=float).reshape(n, 3)
        self.collision_distance_m = float(collision_distance_m)
        self.speed_limit_mps = None if speed_limit_mps is None else float(speed_limit_mps)
        centers = (np.zeros((0, 3)) if obstacle_centers_m is None
                   else np.asarray(obstacle_centers_m, dtype=float).reshape(-1, 3))
        radii = (np.zeros(len(centers)) if obstacle_radii_m is None
                 else np.asarray(obstacle_radii_m, dtype=float).reshape(-1))
        # Point obstacles (radius 0) cannot be entered: leave them out of the per-tick cost.
        keep = radii > 0
        self._obstacle_index = np.flatnonzero(keep)
        self.obstacle_centers_m = centers[keep]
        self.obstacle_radii_m = radii[keep]
        self.config = config if config is not None else SafetyConfig()
        self._iu = np.triu_indices(n, k=1)
        self._separation = _Debounce((len(self._iu[0]),))
        self._obstacle = _Debounce((n, len(self.obstacle_radii_m)))
        self._speed = _Debounce((n,))
        self._formation = _Debounce((n,))
        self._tracking = _Debounce((n,))
        self._far_since = np.full(n, np.inf)
        self._track_hist: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self._mode_armed = np.zeros(n, dtype=bool)
        self._mode_expected = np.zeros(n, dtype=bool)
        self.incidents = 0
        self.history: list[Breach] = []
        #: The policy's flight-wide checks (geofence, jumps, battery, leader stall, operator).
        self.watch = FlightWatch(self.names, config=self.config, geofence=geofence)
        self.target_m = None if target_m is None else np.asarray(target_m, dtype=float)

    @property
    def speed_bound_mps(self) -> float | None:
        """The measured speed above which a vehicle is in breach (limit + margin)."""
        if self.speed_limit_mps is None:
            return None
        return self.speed_limit_mps * (1.0 + self.config.speed_margin)

    # ------------------------------------------------------------------ the checks

    def check(self, now_s: float, pos_m: np.ndarray, vel_mps: np.ndarray, active: np.ndarray,
              *, known: np.ndarray | None = None, slots_m: np.ndarray | None = None,
              setpoint_pos_m: np.ndarray | None = None,
              setpoint_dt_s: np.ndarray | None = None, mode_ok: np.ndarray | None = None,
              modes: Sequence[str | None] | None = None, sample_s: np.ndarray | None = None,
              battery_pct: np.ndarray | None = None, leader_pos_m: np.ndarray | None = None,
              released: bool = False, operator_age_s: float | None = None) -> list[Breach]:
        """The breaches that start at ``now_s``.

        ``pos_m``/``vel_mps`` (n, 3) measured; ``active`` (n,) the vehicles the station flies;
        ``known`` (n,) fresh telemetry (default: all); ``slots_m`` (n, 3) where each should be
        (None: no formation-error or tracking check this tick); ``setpoint_pos_m`` (n, 3) the
        position setpoint last sent (NaN rows: none sent) and ``setpoint_dt_s`` (n,) its time
        minus the measurement's (the measurement is moved by ``vel × dt`` to compare like with
        like; None: 0); ``mode_ok`` (n,) the last HEARTBEAT shows the setpoint mode (None: not
        known), ``modes`` the mode names (for the text).
        """
        cfg = self.config
        pos = np.asarray(pos_m, dtype=float)
        vel = np.asarray(vel_mps, dtype=float)
        act = np.asarray(active, dtype=bool)
        ok = np.isfinite(pos).all(axis=1) & np.isfinite(vel).all(axis=1)
        if known is not None:
            ok &= np.asarray(known, dtype=bool)
        flown = act & ok
        out: list[Breach] = []
        out += self._check_separation(now_s, pos, act, ok)
        out += self._check_obstacles(now_s, pos, flown)
        out += self._check_speed(now_s, vel, flown)
        if cfg.formation_error_max_m is not None and slots_m is not None:
            out += self._check_formation(now_s, pos, np.asarray(slots_m, dtype=float), flown)
        if (cfg.tracking_error_max_m is not None and setpoint_pos_m is not None
                and slots_m is not None):
            at = pos if setpoint_dt_s is None else (
                pos + vel * np.asarray(setpoint_dt_s, dtype=float).reshape(-1, 1))
            out += self._check_tracking(now_s, pos, at, np.asarray(setpoint_pos_m, dtype=float),
                                        np.asarray(slots_m, dtype=float), flown)
        if mode_ok is not None:
            out += self._check_mode(now_s, np.asarray(mode_ok, dtype=bool), act, modes)
        out += self.watch.check(now_s, pos, vel, flown, sample_s=sample_s,
                                battery_pct=battery_pct, leader_pos_m=leader_pos_m,
                                target_m=self.target_m, released=released,
                                operator_age_s=operator_age_s)
        self.history.extend(out)
        return out

    def _check_separation(self, now_s: float, pos: np.ndarray, act: np.ndarray,
                          ok: np.ndarray) -> list[Breach]:
        n = len(pos)
        if n < 2:
            return []
        bound = self.collision_distance_m
        # The pairs closer than the bound, found by neighbour search (not all n² distances:
        # 200 vehicles are 19,900 pairs); the debounce still runs over every pair's index.
        idx = np.flatnonzero(ok)
        lo, hi = pairs_within(pos[idx], bound)
        lo, hi = idx[lo], idx[hi]
        flown = act[lo] | act[hi]
        lo, hi = lo[flown], hi[flown]
        close = np.zeros(n * (n - 1) // 2, dtype=bool)
        close[lo * (2 * n - lo - 1) // 2 + (hi - lo - 1)] = True
        fire = self._separation.update(now_s, close, self.config.debounce_s,
                                       self.config.clear_s)
        if not fire.any():
            return []
        out = []
        i, j = self._iu
        for k in np.flatnonzero(fire):
            a, b = int(i[k]), int(j[k])
            na, nb = self.names[a], self.names[b]
            dk = float(_norm(pos[a] - pos[b]))
            out.append(Breach(
                "separation", (na, nb), (a, b), dk, bound, now_s,
                f"{na} and {nb} {dk:.2f} m apart (< limits.collision_distance_m "
                f"{bound:g} m)"))
        return out

    def _check_obstacles(self, now_s: float, pos: np.ndarray, flown: np.ndarray
                         ) -> list[Breach]:
        if not len(self.obstacle_radii_m):
            return []
        d = _norm(pos[:, None, :] - self.obstacle_centers_m[None, :, :])
        r = self.obstacle_radii_m[None, :]
        fire = self._obstacle.update(now_s, flown[:, None] & (d < r), self.config.debounce_s,
                                     self.config.clear_s)
        if not fire.any():
            return []
        out = []
        for v, o in zip(*np.nonzero(fire), strict=True):
            name, k = self.names[int(v)], int(self._obstacle_index[o])
            depth = float(r[0, o] - d[v, o])
            out.append(Breach(
                "obstacle", (name,), (int(v),), float(d[v, o]), float(r[0, o]), now_s,
                f"{name} {depth:.2f} m inside obstacle {k} ({d[v, o]:.2f} m from its centre "
                f"< radius {r[0, o]:g} m)", obstacle=k))
        return out

    def _per_vehicle(self, kind: str, debounce: _Debounce, cond: np.ndarray,
                     value: np.ndarray, bound: float, now_s: float,
                     text: Callable[[str, float], str]) -> list[Breach]:
        """One breach per vehicle whose ``cond`` has held for ``debounce_s`` (reported once)."""
        fire = debounce.update(now_s, cond, self.config.debounce_s, self.config.clear_s)
        return [Breach(kind, (self.names[int(v)],), (int(v),), float(value[v]), bound, now_s,
                       text(self.names[int(v)], float(value[v])))
                for v in np.flatnonzero(fire)]

    def _check_speed(self, now_s: float, vel: np.ndarray, flown: np.ndarray) -> list[Breach]:
        bound = self.speed_bound_mps
        if bound is None:
            return []
        speed = _norm(vel)
        return self._per_vehicle(
            "speed", self._speed, flown & (speed > bound), speed, bound, now_s,
            lambda name, x: f"{name} at {x:.2f} m/s > {bound:.3g} m/s (limits.speed_mps "
                            f"{self.speed_limit_mps:g} + {100 * self.config.speed_margin:g} %)")

    def _check_formation(self, now_s: float, pos: np.ndarray, slots: np.ndarray,
                         flown: np.ndarray) -> list[Breach]:
        bound = self.config.formation_error_max_m
        assert bound is not None
        err = _norm(pos - slots)
        return self._per_vehicle(
            "formation_error", self._formation, flown & np.isfinite(err) & (err > bound), err,
            bound, now_s,
            lambda name, x: f"{name} {x:.2f} m from its slot (> safety.formation_error_max_m "
                            f"{bound:g} m)")

    def _check_tracking(self, now_s: float, pos: np.ndarray, at: np.ndarray, sp: np.ndarray,
                        slots: np.ndarray, flown: np.ndarray) -> list[Breach]:
        cfg = self.config
        bound = cfg.tracking_error_max_m
        timeout = cfg.tracking_timeout_s
        assert bound is not None
        # The window: the newest sample at least ``timeout`` old (positions and slots then).
        hist = self._track_hist
        hist.append((now_s, pos.copy(), slots.copy()))
        while len(hist) > 1 and hist[1][0] <= now_s - timeout + _EPS:
            hist.popleft()
        t0, pos0, slots0 = hist[0]
        err = _norm(sp - at)
        far = flown & np.isfinite(err) & (err > bound)
        self._far_since[far & np.isinf(self._far_since)] = now_s
        self._far_since[~far] = np.inf
        moved = _norm(pos - pos0)
        slot_moved = _norm(slots - slots0)
        long_far = far & (now_s - self._far_since >= timeout - _EPS)
        # Only a slot that moved well beyond the bound tells a stopped vehicle from a wandering
        # one (PX4 SIH's own hold wanders 0.4 m: docs/sitl.md).
        stopped = ((now_s - t0 >= timeout - _EPS) & (slot_moved >= 2.0 * bound)
                   & (moved < TRACKING_PROGRESS * slot_moved))
        fire = self._tracking.update(now_s, long_far & stopped, 0.0, cfg.clear_s)
        if not fire.any():
            return []
        out = []
        for v in np.flatnonzero(fire):
            name = self.names[int(v)]
            out.append(Breach(
                "tracking", (name,), (int(v),), float(err[v]), bound, now_s,
                f"{name} not following its setpoints: {err[v]:.2f} m from its position "
                f"setpoint for {timeout:g} s (> safety.tracking_error_max_m {bound:g} m), "
                f"moved {moved[v]:.2f} m while its slot moved {slot_moved[v]:.2f} m"))
        return out

    def _check_mode(self, now_s: float, mode_ok: np.ndarray, act: np.ndarray,
                    modes: Sequence[str | None] | None) -> list[Breach]:
        self._mode_armed |= act & mode_ok & ~self._mode_expected
        left = act & self._mode_armed & ~mode_ok
        out = []
        for v in np.flatnonzero(left):
            name = self.names[int(v)]
            mode = modes[int(v)] if modes is not None else None
            self._mode_armed[v] = False
            out.append(Breach(
                "mode", (name,), (int(v),), 0.0, 0.0, now_s,
                f"{name} left its setpoint mode (now {mode or 'unknown'}): it ignores the "
                "setpoints streamed to it", mode=mode))
        return out

    # ------------------------------------------------------------------ decisions

    def expect_mode_change(self, index: int) -> None:
        """The station is about to change vehicle ``index``'s mode itself (land, RTL, hold):
        not a breach. The watch stays off for it until it leaves the formation (:meth:`forget`)
        or :meth:`mode_change_done`: the command may take a while on a slow link, and the
        vehicle must not be re-armed by the heartbeats that still show OFFBOARD/GUIDED."""
        self._mode_armed[index] = False
        self._mode_expected[index] = True

    def mode_change_done(self, index: int) -> None:
        """The station's mode change is over (or failed): watch vehicle ``index`` again."""
        self._mode_expected[index] = False

    def forget(self, index: int) -> None:
        """Vehicle ``index`` left the formation: drop its pending timers."""
        self._mode_armed[index] = False
        self._mode_expected[index] = False
        self._speed.forget(index)
        self._formation.forget(index)
        self._tracking.forget(index)
        self._far_since[index] = np.inf
        self.watch.forget(index)

    def decide(self, breaches: Sequence[Breach]) -> str | None:
        """The action for the escalating breaches of one tick (one incident): ``action`` for
        the first incident, ``second_action`` for every later one; None if none escalates."""
        if not any(b.escalates for b in breaches):
            return None
        self.incidents += 1
        cfg = self.config
        return cfg.action if self.incidents == 1 else cfg.second_action


def safety_summary(cfg: SafetyConfig, sup: Supervisor | None) -> dict[str, Any]:
    """The report's ``safety`` key: the supervisor's settings (``cfg``, the flight file's
    ``safety``) and every event of ``sup`` (None: no supervisor was built)."""
    return {"action": cfg.action, "second_action": cfg.second_action,
            "debounce_s": cfg.debounce_s, "clear_s": cfg.clear_s,
            "speed_margin": cfg.speed_margin,
            "speed_bound_mps": sup.speed_bound_mps if sup is not None else None,
            "formation_error_max_m": cfg.formation_error_max_m,
            "tracking_error_max_m": cfg.tracking_error_max_m,
            "tracking_timeout_s": cfg.tracking_timeout_s,
            "incidents": sup.incidents if sup is not None else 0,
            "events": [b.as_dict() for b in sup.history] if sup is not None else []}

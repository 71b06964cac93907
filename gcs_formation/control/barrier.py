"""Safety filter between the law and the setpoint: control barrier functions for double
integrators with bounded acceleration (Wang, Ames and Egerstedt, "Safety barrier
certificates for collision-free multirobot systems", IEEE T-RO 2017), in discrete time.

Why a filter and not a stronger repulsion: the law's repulsions are gains (their range and
strength trade against formation-keeping) and nothing in the law *promises* a distance. The
filter changes the command only where the promise is at stake, and by as little as it can.

**What it keeps.** Every pair (i, j) at least ``D_ij = collision_distance_m + e_i + e_j``
apart and every vehicle at least ``M_i = obstacle_margin_m + e_i`` from every obstacle
surface, where ``e_i`` (``tracking_margin_m``) is how far vehicle i's autopilot may stray from
the state it is told to track (measured: docs/control.md "Safety filter"). The state filtered
is the one the vehicles track (the per-vehicle models with ``law_input: model``): the filter
is a promise about the true vehicles when they track within ``e_i`` and respond within
``reaction_s`` (τ_i, plus the link's age).

**The barrier.** For a pair, d = |p_i − p_j|, n = (p_i − p_j)/d, range rate ṙ = n·(v_i − v_j),
s = d − D_ij, relative braking A = a_i + a_j (each vehicle's ``brake_mps2``, within its cap).
The pair is safe while it can still stop before D_ij after a reaction time τ:
s ≥ ṙ²/(2A) + τ·|ṙ| for ṙ < 0 (Wang et al.'s h_ij = sqrt(2A·s) + ṙ ≥ 0 for τ = 0). The
command u is held for one period T, so with w = n·(u_i − u_j) the range rate at the next tick
is y = ṙ + w·T and s moves by ½T(ṙ + y); keeping the next state safe is y ≥ y_min with

    y_min = A·τ' − sqrt(max(0, A²τ'² + 2A·q)),  τ' = τ + T/2,  q = s + ½T·ṙ,

capped at ``recovery_mps`` (inside D_ij, q < 0, it asks the pair to separate at about
−q/τ', no faster than that). So each pair is one linear constraint n·u_i − n·u_j ≥ w_min =
(y_min − ṙ)/T, each (vehicle, obstacle) one n·u_i ≥ w_min (n away from the centre, A = a_i).
Full braking (w = A) keeps a safe state safe (the stopping margin s − ṙ²/2A − τ|ṙ| grows by
τ·A·T per tick), so one constraint alone is always feasible within the braking budget; the
distance along n after one period under a constant command is never less than the 1-D
prediction used here (the tangential motion only adds range).

**The projection.** min Σ|u_i − u_nom,i|² subject to every constraint and |u_i| ≤ cap_i: a
small QP, solved by projected ascent on its dual (the inner minimisation over each vehicle's
ball is a projection), vectorised over all constraints, pair constraints shared between the
two vehicles by the solution itself. When the nominal command meets every constraint it is
returned as it is (u == u_nom, bit for bit). Only pairs and obstacles that the nominal command
could bring into play within one period are formed (a range from the fleet's relative speeds
and the commands' size), so a spread fleet costs a pair search and a few array operations.

**Infeasible.** A state already past its braking point (closing too fast to stop within the
budget, or already inside its distance) and constraints still unmet after the iterations
(a vehicle squeezed between an obstacle and a neighbour with no braking left) are served as
far as the caps allow: the solver's command brakes each such pair (or vehicle) along its line
as hard as the other constraints let it. Their vehicles are listed in the result with the
figures of their worst constraint.

Pure numpy: no I/O, no clock. Arrays (n, 3) ENU SI units.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .forces import Obstacles, pairs_within

__all__ = ["BarrierReport", "BarrierSettings", "BrakeEntry", "FilterResult", "predicts_response",
           "response_offsets", "safety_filter"]

#: The solver aims this far (m/s²) inside each constraint and accepts what it reaches, so a
#: constraint is met exactly when the solver stops.
TIGHTEN_MPS2 = 1e-3
#: Residual (m/s²) under which a row counts as met when the solver stops.
RESIDUAL_TOL_MPS2 = 0.05
#: A constraint that asks for all the caps can give asks for this much less (a share), so the
#: projection onto the balls reaches it instead of approaching it for ever.
CAP_SHARE_SLACK = 0.01


def _per_vehicle(name: str, value: float | tuple[float, ...], n: int, *, positive: bool
                 ) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)).copy() \
        if not isinstance(value, tuple) or len(value) == n else None
    if arr is None:
        raise ValueError(f"barrier: {name}: expected one value or {n} (got {len(value)})")
    bad = ~np.isfinite(arr) | ((arr <= 0) if positive else (arr < 0))
    if bad.any():
        raise ValueError(f"barrier: {name}: expected a finite number "
                         f"{'> 0' if positive else '>= 0'} (got {arr[bad][0]!r})")
    return arr


@dataclass(frozen=True, kw_only=True)
class BarrierSettings:
    """The filter's parameters (units in the names; per-vehicle ones: one value or one per
    vehicle). See the module docstring and docs/control.md "Safety filter"."""

    collision_distance_m: float
    obstacle_margin_m: float
    #: e_i: how far the vehicle may stray from the state it tracks (m).
    tracking_margin_m: float | tuple[float, ...] = 0.0
    #: τ_i: how late the vehicle responds to a change of command (s); the link's age is added.
    reaction_s: float | tuple[float, ...] = 0.0
    #: a_i: the braking the barrier counts on (m/s²), never more than the vehicle's cap.
    brake_mps2: float | tuple[float, ...] = 2.0
    #: The vehicle's own response (docs/control.md "Safety filter", "The response"): how
    #: long its present acceleration carries on before a new command acts (s; 0: no
    #: prediction) and how fast its autopilot may change an acceleration (jerk limit, m/s³;
    #: 0: none). With either set, the rows also count where each vehicle will be and how
    #: fast it will close once that acceleration has run out (``response_offsets``).
    response_s: float | tuple[float, ...] = 0.0
    response_jerk_mps3: float | tuple[float, ...] = 0.0
    #: Fastest separation asked of a pair (or vehicle and obstacle) already too close (m/s).
    recovery_mps: float = 0.2
    max_iterations: int = 60

    def __post_init__(self) -> None:
        for name in ("collision_distance_m", "obstacle_margin_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not math.isfinite(float(value)) or value < 0:
                raise ValueError(f"barrier: {name}: expected a number >= 0 (got {value!r})")
        if not (math.isfinite(self.recovery_mps) and self.recovery_mps > 0):
            raise ValueError(f"barrier: recovery_mps: expected a number > 0 "
                             f"(got {self.recovery_mps!r})")
        if int(self.max_iterations) < 1:
            raise ValueError("barrier: max_iterations: expected >= 1")
        for name, positive in (("tracking_margin_m", False), ("reaction_s", False),
                               ("brake_mps2", True), ("response_s", False),
                               ("response_jerk_mps3", False)):
            value = getattr(self, name)
            _per_vehicle(name, value, len(value) if isinstance(value, tuple) else 1,
                         positive=positive)


@functools.lru_cache(maxsize=16)
def _vehicle_arrays(s: BarrierSettings, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(e, τ, a) per vehicle, (n,) each, read-only: built once per settings and fleet size
    (the settings are frozen; this is most of a quiet tick's cost otherwise)."""
    out = (_per_vehicle("tracking_margin_m", s.tracking_margin_m, n, positive=False),
           _per_vehicle("reaction_s", s.reaction_s, n, positive=False),
           _per_vehicle("brake_mps2", s.brake_mps2, n, positive=True))
    for arr in out:
        arr.flags.writeable = False
    return out


def predicts_response(s: BarrierSettings) -> bool:
    """True when ``s`` asks for the vehicles' response to be predicted (``response_offsets``)."""
    return any(float(np.max(np.asarray(v))) > 0 for v in (s.response_s, s.response_jerk_mps3))


def response_offsets(s: BarrierSettings, x: np.ndarray, v: np.ndarray, accel: np.ndarray,
                     model_x: np.ndarray, model_v: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(offset_m, offset_mps) (n, 3) for ``safety_filter``: where each vehicle (measured at
    ``x``, ``v`` with acceleration ``accel``, all (n, 3)) will be, and how fast it will move,
    when the acceleration it has now has run out, relative to its model (``model_x``,
    ``model_v``).

    An autopilot does not drop an acceleration at once: it carries on for ``response_s``
    and then, jerk-limited at J (``response_jerk_mps3``), ramps down over |a|/J, which adds
    a·t_p to the velocity with t_p = response_s + |a|/(2J) (and ½·a·t_p² to the position).
    A vehicle that accelerates toward a neighbour while its model already brakes closes
    faster than either state shows (the ArduPilot plant: a pair 0.8 m apart, models
    separating, vehicles closing at 1.25 m/s 0.4 s later); these offsets let the rows see it.
    """
    n = x.shape[0]
    t0 = _per_vehicle("response_s", s.response_s, n, positive=False)
    jerk = _per_vehicle("response_jerk_mps3", s.response_jerk_mps3, n, positive=False)
    amag = np.sqrt(np.einsum("ij,ij->i", accel, accel))
    ramp = np.where(jerk > 0, amag / (2.0 * np.where(jerk > 0, jerk, 1.0)), 0.0)
    tp = (t0 + ramp)[:, None]
    return (x + 0.5 * accel * tp * tp - model_x, v + accel * tp - model_v)


@dataclass(frozen=True)
class BrakeEntry:
    """One vehicle the filter could not serve: its worst unmet constraint. ``other`` is the
    partner vehicle's index or None for an obstacle (``obstacle`` its index); ``distance_m``
    centre to centre (pair) or to the surface (obstacle); ``closing_mps`` > 0 approaching;
    ``deficit_mps2`` how much acceleration was missing."""

    vehicle: int
    other: int | None
    obstacle: int | None
    distance_m: float
    closing_mps: float
    deficit_mps2: float


@dataclass(frozen=True)
class BarrierReport:
    """What the filter did in one tick. ``braked``: vehicles it made brake (infeasible), one
    entry each; ``changed``: how many vehicles' commands it modified; ``constraints``: how
    many it formed; ``iterations`` of the solver."""

    braked: tuple[BrakeEntry, ...] = ()
    changed: int = 0
    constraints: int = 0
    iterations: int = 0


@dataclass(frozen=True)
class FilterResult:
    """``accel_mps2`` (n, 3) the filtered command; ``report`` what was done."""

    accel_mps2: np.ndarray
    report: BarrierReport


def _y_min(q: np.ndarray, a: np.ndarray, tau: np.ndarray, recovery: float) -> np.ndarray:
    """Most negative range rate allowed at the next tick (m/s), see the module docstring."""
    at = a * tau
    return np.minimum(at - np.sqrt(np.maximum(0.0, at * at + 2.0 * a * q)), recovery)


_FIELDS = ("ia", "ib", "normal", "w", "dist", "closing", "obstacle", "brake", "inside")


@dataclass
class _Constraints:
    """Rows: n_k·u_ia − n_k·u_ib ≥ w_k (ib = −1: an obstacle, no second vehicle)."""

    ia: np.ndarray
    ib: np.ndarray
    normal: np.ndarray
    w: np.ndarray
    dist: np.ndarray
    closing: np.ndarray
    obstacle: np.ndarray
    brake: np.ndarray
    inside: np.ndarray


def _pair_rows(x: np.ndarray, v: np.ndarray, off: np.ndarray | None,
               off_v: np.ndarray | None, idx: np.ndarray,
               s: BarrierSettings, e: np.ndarray, tau: np.ndarray, brake: np.ndarray,
               period: float, u_bound: float) -> _Constraints | None:
    xs, vs = x[idx], v[idx]
    if len(idx) < 2:
        return None
    # Pairs that the worst command could make binding this period (never more than that):
    # closing speeds are bounded through the spread of velocities about their mean.
    dev = float(np.sqrt(((vs - vs.mean(axis=0)) ** 2).sum(axis=1)).max())
    if off_v is not None:
        dev += float(np.sqrt(np.einsum("ij,ij->i", off_v[idx], off_v[idx])).max())
    c = 2.0 * dev + 2.0 * u_bound * period
    a_min = 2.0 * float(brake[idx].min())
    tp = float(tau[idx].max()) + 0.5 * period
    e_off = 0.0 if off is None else float(np.sqrt(np.einsum("ij,ij->i", off, off)).max())
    reach = (s.collision_distance_m + 2.0 * (float(e[idx].max()) + e_off)
             + c * c / (2.0 * a_min) + tp * c + 0.5 * period * 2.0 * dev + 1e-6)
    pi, pj = pairs_within(xs, reach)
    if len(pi) == 0:
        return None
    i, j = idx[pi], idx[pj]
    dp = x[i] - x[j]
    d = np.sqrt(np.einsum("ij,ij->i", dp, dp))
    zero = d < 1e-9
    nrm = np.where(zero[:, None], np.array([0.0, 0.0, 1.0]), dp / np.where(zero, 1.0, d)[:, None])
    rdot = np.einsum("ij,ij->i", nrm, v[i] - v[j])
    if off_v is not None:
        # The vehicles closing faster than the states filtered: brake for that.
        rdot = np.minimum(rdot, rdot + np.einsum("ij,ij->i", nrm, off_v[i] - off_v[j]))
    a = brake[i] + brake[j]
    q = d - s.collision_distance_m - e[i] - e[j] + 0.5 * period * rdot
    if off is not None:
        # Where the vehicles are closer along the line than the states filtered.
        q -= np.maximum(0.0, -np.einsum("ij,ij->i", nrm, off[i] - off[j]))
    y = _y_min(q, a, np.maximum(tau[i], tau[j]) + 0.5 * period, s.recovery_mps)
    return _Constraints(i, j, nrm, (y - rdot) / period, d, -rdot, np.full(len(i), -1), a,
                        q < 0)


def _obstacle_rows(x: np.ndarray, v: np.ndarray, off: np.ndarray | None,
                   off_v: np.ndarray | None, idx: np.ndarray,
                   obstacles: Obstacles, s: BarrierSettings, e: np.ndarray, tau: np.ndarray,
                   brake: np.ndarray, period: float, u_bound: float) -> _Constraints | None:
    centers, radii = obstacles.centers_m, obstacles.radii_m
    if len(idx) == 0 or len(radii) == 0:
        return None
    xs = x[idx]
    speed = np.sqrt(np.einsum("ij,ij->i", v[idx], v[idx]))
    if off_v is not None:
        speed = speed + np.sqrt(np.einsum("ij,ij->i", off_v[idx], off_v[idx]))
    c = speed + u_bound * period
    tp = tau[idx] + 0.5 * period
    reach = (s.obstacle_margin_m + e[idx] + c * c / (2.0 * brake[idx]) + tp * c
             + 0.5 * period * speed + 1e-6)
    if off is not None:
        reach = reach + np.sqrt(np.einsum("ij,ij->i", off[idx], off[idx]))
    rows_i, rows_k = [], []
    # Chunks over obstacles keep the (n, m) temporaries bounded for large scenes.
    step = max(1, 2_000_000 // max(1, len(idx)))
    for k0 in range(0, len(radii), step):
        cc = centers[k0:k0 + step]
        dd = np.sqrt(((xs[:, None, :] - cc[None]) ** 2).sum(axis=2)) - radii[k0:k0 + step]
        vi, ok = np.nonzero(dd <= reach[:, None])
        rows_i.append(vi)
        rows_k.append(ok + k0)
    vi = np.concatenate(rows_i)
    if len(vi) == 0:
        return None
    i, k = idx[vi], np.concatenate(rows_k)
    dp = x[i] - centers[k]
    dc = np.sqrt(np.einsum("ij,ij->i", dp, dp))
    zero = dc < 1e-9
    nrm = np.where(zero[:, None], np.array([0.0, 0.0, 1.0]), dp / np.where(zero, 1.0, dc)[:, None])
    d = dc - radii[k]
    rdot = np.einsum("ij,ij->i", nrm, v[i])
    if off_v is not None:
        rdot = np.minimum(rdot, rdot + np.einsum("ij,ij->i", nrm, off_v[i]))
    q = d - s.obstacle_margin_m - e[i] + 0.5 * period * rdot
    if off is not None:
        q -= np.maximum(0.0, -np.einsum("ij,ij->i", nrm, off[i]))
    y = _y_min(q, brake[i], tau[i] + 0.5 * period, s.recovery_mps)
    return _Constraints(i, np.full(len(i), -1), nrm, (y - rdot) / period, d, -rdot, k, brake[i],
                        q < 0)


def _join(parts: list[_Constraints | None]) -> _Constraints | None:
    got = [p for p in parts if p is not None]
    if not got:
        return None
    if len(got) == 1:
        return got[0]
    return _Constraints(*(np.concatenate([getattr(p, f) for p in got])
                          for f in _FIELDS))


def _achieved(con: _Constraints, u: np.ndarray) -> np.ndarray:
    got = np.einsum("ij,ij->i", con.normal, u[con.ia])
    pair = con.ib >= 0
    if pair.any():
        got[pair] -= np.einsum("ij,ij->i", con.normal[pair], u[con.ib[pair]])
    return got


def _ball(z: np.ndarray, cap: np.ndarray | None) -> np.ndarray:
    if cap is None:
        return z
    norm = np.sqrt(np.einsum("ij,ij->i", z, z))
    scale = np.minimum(1.0, cap / np.where(norm > 0, norm, 1.0))
    return z * scale[:, None]


def _solve(con: _Constraints, u_nom: np.ndarray, cap: np.ndarray | None, iterations: int
           ) -> tuple[np.ndarray, np.ndarray, int]:
    """Projected dual ascent (Jacobi, a step each row can take alone divided by how many rows
    share its busiest vehicle, which keeps the simultaneous update convergent)."""
    n = u_nom.shape[0]
    pair = con.ib >= 0
    deg = np.bincount(con.ia, minlength=n) + np.bincount(con.ib[pair], minlength=n)
    share = np.maximum(deg[con.ia], np.where(pair, deg[np.maximum(con.ib, 0)], 0))
    step = 1.0 / (np.where(pair, 2.0, 1.0) * share)
    target = con.w + TIGHTEN_MPS2
    lam = np.zeros(len(con.w))
    u = u_nom
    it = 0
    while it < iterations:
        it += 1
        lam = np.maximum(0.0, lam + step * (target - _achieved(con, u)))
        push = con.normal * lam[:, None]
        z = u_nom.copy()
        for ax in range(3):
            z[:, ax] += np.bincount(con.ia, weights=push[:, ax], minlength=n)
            if pair.any():
                z[:, ax] -= np.bincount(con.ib[pair], weights=push[pair, ax], minlength=n)
        u = _ball(z, cap)
        if (con.w - _achieved(con, u)).max() <= 0.0:
            break
    return u, con.w - _achieved(con, u), it


def safety_filter(u_nom: np.ndarray, x: np.ndarray, v: np.ndarray, *, settings: BarrierSettings,
                  period_s: float, obstacles: Obstacles | None = None,
                  cap_mps2: np.ndarray | None = None, active: np.ndarray | None = None,
                  extra_reaction_s: np.ndarray | None = None,
                  offset_m: np.ndarray | None = None,
                  offset_mps: np.ndarray | None = None) -> FilterResult:
    """The command closest to ``u_nom`` (n, 3) m/s² that keeps the barrier constraints for the
    state ``x`` (n, 3) m, ``v`` (n, 3) m/s held for ``period_s`` s.

    ``cap_mps2`` (n,) each vehicle's acceleration cap (None: none; the braking counted on is
    ``min(brake_mps2, cap)``); ``active`` (n,) vehicles in the loop (others are left as they
    are and ignored); ``extra_reaction_s`` (n,) added to each ``reaction_s`` (the link's age);
    ``offset_m`` (n, 3) where each vehicle is now relative to the state filtered (its
    measured tracking error): a pair (or a vehicle and an obstacle) already closer along
    their line than the states filtered has that much less room; ``offset_mps`` (n, 3) the
    same for velocities: where the vehicles close faster than the states filtered, the
    constraint is formed with the faster closing speed.
    Raises ``ValueError`` on non-finite input of an active vehicle.
    """
    u_nom = np.asarray(u_nom, dtype=np.float64)
    n = u_nom.shape[0]
    x = np.asarray(x, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    act = np.ones(n, dtype=bool) if active is None else np.asarray(active, dtype=bool)
    off = off_v = None
    if offset_m is not None:
        off = np.where(act[:, None], np.asarray(offset_m, dtype=np.float64), 0.0)
    if offset_mps is not None:
        off_v = np.where(act[:, None], np.asarray(offset_mps, dtype=np.float64), 0.0)
    checks = [("u_nom", u_nom), ("x", x), ("v", v)]
    checks += [(k, a) for k, a in (("offset_m", off), ("offset_mps", off_v)) if a is not None]
    for name, arr in checks:
        if arr.shape != (n, 3):
            raise ValueError(f"barrier: {name}: expected shape ({n}, 3), got {arr.shape}")
        if not np.isfinite(arr[act]).all():
            raise ValueError(f"barrier: {name}: non-finite value for an active vehicle")
    if not (math.isfinite(period_s) and period_s > 0):
        raise ValueError(f"barrier: period_s: expected a number > 0 (got {period_s!r})")
    s = settings
    e, tau, brake = _vehicle_arrays(s, n)
    if extra_reaction_s is not None:
        tau = tau + np.where(act, np.asarray(extra_reaction_s, dtype=np.float64), 0.0)
    cap = None
    if cap_mps2 is not None:
        cap = np.asarray(cap_mps2, dtype=np.float64).reshape(n)
        brake = np.minimum(brake, cap)
    idx = np.flatnonzero(act)
    # Rows are formed for the largest command the law gives. (Forming them for the caps,
    # what the solver may give, cost more and flew worse: more coupled rows, more unmet.)
    u_bound = float(np.sqrt(np.einsum("ij,ij->i", u_nom[idx], u_nom[idx])).max()) \
        if len(idx) else 0.0
    con = _join([_pair_rows(x, v, off, off_v, idx, s, e, tau, brake, period_s, u_bound),
                 None if obstacles is None else
                 _obstacle_rows(x, v, off, off_v, idx, obstacles, s, e, tau, brake, period_s,
                                u_bound)])
    if con is None:
        return FilterResult(u_nom, BarrierReport())
    # Rows the worst command could not break are dropped; the rest stay in the problem (a
    # satisfied row still binds once another row moves its vehicles).
    bound = np.where(con.ib >= 0, 2.0, 1.0) * u_bound
    keep = con.w > -bound - 1e-9
    if not keep.any():
        return FilterResult(u_nom, BarrierReport())
    con = _Constraints(*(getattr(con, f)[keep] for f in _FIELDS))
    # A state past its braking point asks for more than its braking budget; it is reported.
    # Already inside the distance, it separates at the braking budget (no jolt); still outside
    # but closing too fast, it gets what the caps can give (a little less, which the solver
    # reaches in finite steps).
    over = con.w - con.brake
    unsafe = over > 1e-9
    con.w = np.where(con.inside, np.minimum(con.w, con.brake), con.w)
    if cap is not None:
        most = cap[con.ia] + np.where(con.ib >= 0, cap[np.maximum(con.ib, 0)], 0.0)
        con.w = np.minimum(con.w, most * (1.0 - CAP_SHARE_SLACK) - TIGHTEN_MPS2)
    if (con.w - _achieved(con, u_nom)).max() <= 0.0:
        return FilterResult(u_nom, BarrierReport(constraints=len(con.w)))
    # The solve runs over the vehicles the rows touch only (renumbered), not the fleet.
    who = np.unique(np.concatenate([con.ia, con.ib[con.ib >= 0]]))
    local = np.full(n, -1)
    local[who] = np.arange(len(who))
    sub = _Constraints(local[con.ia], np.where(con.ib >= 0, local[np.maximum(con.ib, 0)], -1),
                       con.normal, con.w, con.dist, con.closing, con.obstacle, con.brake,
                       con.inside)
    u_sub, resid, iterations = _solve(sub, u_nom[who], None if cap is None else cap[who],
                                      int(s.max_iterations))
    u = u_nom.copy()
    u[who] = u_sub
    braked: dict[int, BrakeEntry] = {}
    # A residual this small is a solver's, not a conflict: over one period it is well under
    # a millimetre per second of range rate.
    unmet = resid > RESIDUAL_TOL_MPS2
    bad = np.flatnonzero(unmet | unsafe)
    if len(bad):
        # What the solver reached is the least-violating command within the caps: along
        # each unmet row's line it brakes the pair (or the vehicle) as hard as the other rows
        # and the caps let it. It stays; the vehicles are reported.
        deficit = np.where(unmet, resid, 0.0) + np.maximum(over, 0.0)
        for k in bad[np.argsort(-deficit[bad])]:
            for veh, other in ((int(con.ia[k]), int(con.ib[k])), (int(con.ib[k]), int(con.ia[k]))):
                if veh < 0 or veh in braked:
                    continue
                braked[veh] = BrakeEntry(
                    vehicle=veh, other=None if other < 0 else other,
                    obstacle=None if con.obstacle[k] < 0 else int(con.obstacle[k]),
                    distance_m=float(con.dist[k]), closing_mps=float(con.closing[k]),
                    deficit_mps2=float(deficit[k]))
    changed = int((u[idx] != u_nom[idx]).any(axis=1).sum())
    return FilterResult(u, BarrierReport(braked=tuple(braked[k] for k in sorted(braked)),
                                         changed=changed, constraints=len(con.w),
                                         iterations=iterations))


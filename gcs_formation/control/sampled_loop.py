"""The loop math under the flight gains and the pre-flight check: pure numpy, no profiles.

**The follower's linearised error loop.** Per axis, for one follower in sal's linear zone
(|E_x| ≤ δ, |E_v| ≤ δ) and one Laplacian mode λ (λ = 0 is the whole formation moving together,
the common mode)::

    ë = −k_p·e − k_v·ė        k_p = pinning·α/δ^(1−a) + k1·α2 + λ
                              k_v = pinning·α·γ/δ^(1−a) + k4·α5 + γ·λ

(sal's slope p/δ^(1−a); F_b = α2·d·n toward the slot is −α2·e outside its d_bmin dead zone;
the damping k4·F_k is −k4·α5·ė with relative damping and a loop gain of k4·α5 either way;
the consensus sum is L ⊗ (e + γė)). ``follower_loop_gains`` returns (k_p, k_v) for a gain set.

**The sampled loop** (``spectral_radius``): the plant is a double integrator behind one or more
first-order lags (the vehicle's acceleration response, τ); every T the controller reads a state
that is L old, optionally predicts it forward by its age with the last command
(x + v·L + ½·u_prev·L², v + u_prev·L, exactly what ``FormationController`` does), computes
u = −k_p·ê − k_v·ê̇ and holds it (ZOH) until the next tick. With L = m·T + r the state is the
plant as it was L ago and the last m + 1 commands, and the map over one period is exact (ZOH
discretisation by matrix exponential over r and T − r) for any L. ρ < 1 means the error
decays, ρ ≥ 1 that it does not.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .gains import Gains

__all__ = [
    "DAMPING_RATIO",
    "continuous_loop_matrix",
    "follower_loop_gains",
    "laplacian_modes",
    "max_stable_kv",
    "max_stable_latency",
    "sampled_loop_matrix",
    "saturated_recovery",
    "spectral_radius",
    "spectral_radius_kpkv",
]


#: Damping ratio of ë + k_v ė + k_p e = 0 that fixes k_p from k_v (k_p = k_v²/(4ζ²)).
DAMPING_RATIO = 2.0


# ---------------------------------------------------------------------------------------------
# Linearisation of the law
# ---------------------------------------------------------------------------------------------

def follower_loop_gains(gains: Gains, *, pinning: float = 1.0, laplacian_eig: float = 0.0
                        ) -> tuple[float, float]:
    """(k_p s⁻², k_v s⁻¹) of one follower's linearised error loop in sal's linear zone.

    ``pinning`` is the vehicle's link weight to the leader reference, ``laplacian_eig`` the
    Laplacian mode (0 = the common mode). See the module docstring for the formula.
    """
    slope = gains.delta ** (gains.a - 1.0)
    kp = pinning * gains.alpha * slope + gains.k1 * gains.alpha2 + laplacian_eig
    kv = pinning * gains.alpha * gains.gamma * slope + gains.k4 * gains.alpha5 \
        + gains.gamma * laplacian_eig
    return float(kp), float(kv)


def laplacian_modes(adjacency: np.ndarray | None) -> tuple[float, ...]:
    """Distinct real parts of the Laplacian's eigenvalues (0 always included), ascending.

    With every vehicle pinned equally the error dynamics decouple into these modes; the largest
    one is the stiffest.
    """
    if adjacency is None:
        return (0.0,)
    a = np.array(adjacency, dtype=np.float64)
    np.fill_diagonal(a, 0.0)
    lap = np.diag(a.sum(axis=1)) - a
    eig = np.linalg.eigvals(lap).real if lap.size else np.zeros(0)
    vals = sorted({0.0, *(round(float(e), 9) for e in eig)})
    return tuple(vals)


# ---------------------------------------------------------------------------------------------
# The sampled loop
# ---------------------------------------------------------------------------------------------

def _expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring a Taylor series (small matrices only)."""
    norm = float(np.abs(m).sum(axis=1).max()) if m.size else 0.0
    s = max(0, math.ceil(math.log2(norm)) + 1) if norm > 0.5 else 0
    a = m / (2.0**s)
    term = np.eye(m.shape[0])
    out = term.copy()
    for k in range(1, 20):
        term = term @ a / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def _plant(lags_s: Sequence[float], h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation over h of e'' = a_n, a_k' = (a_{k-1} − a_k)/τ_k, a_0 = u."""
    lags = [float(t) for t in lags_s if t > 0]
    ns = 2 + len(lags)
    a = np.zeros((ns, ns))
    b = np.zeros(ns)
    a[0, 1] = 1.0
    if not lags:
        b[1] = 1.0
    else:
        a[1, 2] = 1.0
        for k, tau in enumerate(lags):
            row = 2 + k
            a[row, row] = -1.0 / tau
            if k == len(lags) - 1:
                b[row] = 1.0 / tau
            else:
                a[row, row + 1] = 1.0 / tau
    # The lag chain is ordered output-first: a[2] drives ė, a[last] receives u.
    aug = np.zeros((ns + 1, ns + 1))
    aug[:ns, :ns] = a * h
    aug[:ns, ns] = b * h
    e = _expm(aug)
    return e[:ns, :ns], e[:ns, ns]


def _lags(lag_s: float | Sequence[float]) -> tuple[float, ...]:
    if isinstance(lag_s, (int, float)):
        return (float(lag_s),)
    return tuple(float(t) for t in lag_s)


def sampled_loop_matrix(kp: float, kv: float, period_s: float, latency_s: float,
                        lag_s: float | Sequence[float], *, predict: bool = True) -> np.ndarray:
    """The one-period transition matrix of the linearised sampled error loop (per axis).

    Latency L = m·T + r (0 <= r < T). State at tick k: the plant (e, ė, lag states) as it
    was at t_k − L (what the tick measures) and the last m + 1 commands u_{k−1} … u_{k−m−1}.
    The tick predicts the measurement forward by L when ``predict`` (with u_prev = u_{k−1}),
    sets u_k = −kp·ê − kv·ê̇; the measured state then moves on by one period: r seconds under
    u_{k−m−1} and T − r under u_{k−m} (commands are held between ticks). Exact for any L.
    """
    if not period_s > 0:
        raise ValueError(f"period_s: expected > 0, got {period_s}")
    if latency_s < 0:
        raise ValueError(f"latency_s: expected >= 0, got {latency_s}")
    T = float(period_s)
    m = math.floor(latency_s / T + 1e-9)
    r = max(0.0, latency_s - m * T)
    lags = _lags(lag_s)
    phi_r, gam_r = _plant(lags, r)
    phi_q, gam_q = _plant(lags, T - r)
    ns = phi_r.shape[0]
    nu = m + 1
    dim = ns + nu
    age = float(latency_s) if predict else 0.0
    # u_k as a row over z = [p, u_{k-1}, ..., u_{k-m-1}].
    k_row = np.zeros(dim)
    k_row[0] = -kp
    k_row[1] = -kp * age - kv
    k_row[ns] += -0.5 * kp * age * age - kv * age
    out = np.zeros((dim, dim))
    # Commands shift: new u_{k} on top.
    out[ns, :] = k_row
    for j in range(1, nu):
        out[ns + j, ns + j - 1] = 1.0
    # Measured plant state one period on.
    u_old = np.zeros(dim)
    u_old[ns + m] = 1.0                      # u_{k-m-1}
    u_new = k_row if m == 0 else np.eye(dim)[ns + m - 1]   # u_{k-m}
    out[:ns, :ns] = phi_q @ phi_r
    out[:ns, :] += np.outer(phi_q @ gam_r, u_old) + np.outer(gam_q, u_new)
    return out


def spectral_radius_kpkv(kp: float, kv: float, period_s: float, latency_s: float,
                         lag_s: float | Sequence[float], *, predict: bool = True) -> float:
    """Spectral radius of the sampled loop for explicit loop gains (k_p s⁻², k_v s⁻¹)."""
    m = sampled_loop_matrix(kp, kv, period_s, latency_s, lag_s, predict=predict)
    return float(np.max(np.abs(np.linalg.eigvals(m))))


def spectral_radius(gains: Gains, period_s: float, latency_s: float,
                    lag_s: float | Sequence[float], *, predict: bool = True,
                    pinning: float = 1.0, adjacency: np.ndarray | None = None) -> float:
    """Spectral radius of the linearised sampled error dynamics of ``gains`` (< 1 is stable).

    ``period_s`` T, ``latency_s`` L (the telemetry age at use), ``lag_s`` the vehicle's
    acceleration lag τ (or several cascaded lags, s). The worst of the Laplacian modes of
    ``adjacency`` (default: the common mode only) is returned.
    """
    worst = 0.0
    for lam in laplacian_modes(adjacency):
        kp, kv = follower_loop_gains(gains, pinning=pinning, laplacian_eig=lam)
        worst = max(worst, spectral_radius_kpkv(kp, kv, period_s, latency_s, lag_s,
                                                predict=predict))
    return worst


def max_stable_kv(period_s: float, latency_s: float, lag_s: float | Sequence[float], *,
                  predict: bool = True, damping_ratio: float = DAMPING_RATIO,
                  kv_hi: float = 2000.0) -> float:
    """Largest k_v (with k_p = k_v²/(4ζ²)) for which the sampled loop is stable (bisection)."""
    def rho(kv: float) -> float:
        return spectral_radius_kpkv(kv * kv / (4 * damping_ratio**2), kv, period_s, latency_s,
                                    lag_s, predict=predict)

    lo, hi = 0.0, 1.0
    while rho(hi) < 1.0 and hi < kv_hi:
        lo, hi = hi, hi * 2.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if rho(mid) < 1.0:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-3 * max(hi, 1.0):
            break
    return lo


def max_stable_latency(kp: float, kv: float, period_s: float,
                       lag_s: float | Sequence[float], *, predict: bool = True,
                       limit_s: float = 1.0) -> float:
    """Largest telemetry age (s, up to ``limit_s``) at which these loop gains stay stable.

    Bisection on ρ (the loop is assumed to lose stability once as the latency grows, which
    holds for these second-order loops); 0 if even a fresh sample is unstable.
    """
    def stable(lat: float) -> bool:
        return spectral_radius_kpkv(kp, kv, period_s, lat, lag_s, predict=predict) < 1.0

    if not stable(0.0):
        return 0.0
    if stable(limit_s):
        return limit_s
    lo, hi = 0.0, limit_s
    while hi - lo > 1e-4:
        mid = 0.5 * (lo + hi)
        if stable(mid):
            lo = mid
        else:
            hi = mid
    return lo


def continuous_loop_matrix(kp: float, kv: float, dt_s: float,
                           lag_s: float | Sequence[float]) -> np.ndarray:
    """The one-step map of the offline continuous loop (per axis), exactly as
    ``simulate.engine`` integrates it: u = −k_p·e − k_v·ė from the state at the step's start,
    each lag stage y += (u − y)·(1 − e^(−dt/τ)) (cascaded, in order), then the semi-implicit
    Euler v += a·dt, x += v·dt. State z = [e, ė, stages...]."""
    lags = [float(t) for t in _lags(lag_s) if t > 0]
    g = [-math.expm1(-dt_s / t) for t in lags]
    ns = 2 + len(lags)
    m = np.zeros((ns, ns))
    u_row = np.zeros(ns)
    u_row[0], u_row[1] = -kp, -kv
    prev = u_row
    for k, gk in enumerate(g):
        row = np.zeros(ns)
        row[2 + k] = 1.0 - gk
        row += gk * prev
        m[2 + k] = row
        prev = row
    a_row = prev                       # what reaches the airframe this step
    m[1] = np.eye(ns)[1] + dt_s * a_row
    m[0] = np.eye(ns)[0] + dt_s * m[1]
    return m


def _law_1d(gains: Gains, e: float, de: float, lam: float = 0.0) -> float:
    """The follower's common-mode law on one axis (plus Laplacian mode ``lam``), no repulsion."""
    def sal1(x: float, p: float) -> float:
        return p * x * max(abs(x), gains.delta) ** (gains.a - 1.0)

    return -(sal1(e, gains.alpha) + sal1(de, gains.alpha * gains.gamma)
             + gains.k1 * gains.alpha2 * e * (abs(e) >= gains.d_bmin)
             + gains.k4 * gains.alpha5 * de + lam * (e + gains.gamma * de))


def saturated_recovery(gains: Gains, *, period_s: float | None, dt_s: float, latency_s: float,
                       lag_s: float | Sequence[float], accel_limit_mps2: float | None,
                       predict: bool = True, error_m: float = 1.0,
                       duration_s: float = 30.0) -> tuple[bool, float]:
    """Fly the follower's own law (sal, F_b, damping; one axis, no repulsion) from a slot
    error of ``error_m`` through the plant's lags, the loop's sampling and latency and the
    acceleration cap; return (recovered, the largest |e| over the last quarter of the run).

    This is the large-signal half of the check: the linear analysis holds in sal's linear
    zone only, and a saturated loop behind a lag can limit-cycle although it is linearly
    stable. Recovered: the error ends below 1 % of the start (or 1 mm) and stays there.
    """
    h = min(dt_s, 0.001) if period_s is None else min(0.001, period_s)
    every = 1 if period_s is None else max(1, round(period_s / h))
    delay = round(latency_s / h)
    lags = [float(t) for t in _lags(lag_s) if t > 0]
    gs = [-math.expm1(-h / t) for t in lags]
    stages = [0.0] * len(lags)
    e, de = float(error_m), 0.0
    hist = [(e, de)] * (delay + 1)
    u = u_prev = 0.0
    n = max(1, round(duration_s / h))
    tail = 0.0
    cap = math.inf if accel_limit_mps2 is None else float(accel_limit_mps2)
    for k in range(n):
        hist.append((e, de))
        if k % every == 0:
            me, mde = hist[-1 - delay]
            if predict and latency_s > 0:
                me, mde = me + mde * latency_s + 0.5 * u_prev * latency_s ** 2, \
                    mde + u_prev * latency_s
            u_prev = u
            u = max(-cap, min(cap, _law_1d(gains, me, mde)))
        if len(hist) > delay + 2:
            hist.pop(0)
        a = u
        for i, gk in enumerate(gs):
            stages[i] += (a - stages[i]) * gk
            a = stages[i]
        de += a * h
        e += de * h
        if not (math.isfinite(e) and abs(e) < 1e6):
            return False, math.inf
        if k >= 0.75 * n:
            tail = max(tail, abs(e))
    return tail <= max(0.01 * abs(error_m), 1e-3), tail

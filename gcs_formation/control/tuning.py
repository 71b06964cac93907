"""Gains for closing the loop at the link rate, and the stability check of the sampled loop.

Why this module exists (ERRATA.md §1, DESIGN.md "Closing the loop at the link rate"): in sal's
linear zone the paper's gains give each follower a position gain of ≈ 1131 s⁻² and a velocity
gain of ≈ 1943 s⁻¹. Sampled every 20 ms, delayed by tens of ms and fed to a vehicle that lags
its acceleration command by ≈ 0.05 s, that loop is violently unstable. The flight path
therefore uses its own gain set, derived here from the loop period T, the telemetry latency L
and the vehicle's lag τ (never hand-picked), and the operator is told the spectral radius of
the linearised sampled loop before take-off.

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

**The flight profile** (``flight_gains``): the targets for the common mode are

    k_v* = min(KV_T_PRODUCT / T, k_v,max(T, L, τ) / GAIN_MARGIN)
    k_p* = k_v*² / (4·ζ²)  with ζ = DAMPING_RATIO

where k_v,max is the largest stable velocity gain of the sampled loop (bisection on ρ). At
T = 0.02 s that is k_v* = 12 s⁻¹ and k_p* = 9 s⁻² (the DESIGN.md study's 8–12 s⁻¹ and 6–10 s⁻²,
k_v·T = 0.24). They are then split between the paper's terms: a share ``SAL_SHARE`` goes to
sal (bounded beyond δ, so large errors do not saturate the cap), the rest to the linear F_b
(k1·α2) and the relative damping (k4·α5). δ is chosen so that sal's position term reaches
half the acceleration cap at the edge of its linear zone. The leader reference's gains
(α1, α4, α5, α6, d_tmin, d_o, η, r_goal) stay the paper's: the reference is integrated at a
fine internal step, so the reference path is the paper's at any loop rate. The obstacle
weight k3 is scaled by the ratio of the flight to the paper restoring force at a 1 m
deformation (the paper's deformation while avoiding is ≈ 1.4 m), which keeps the avoidance
geometry (force balance) of the paper. The inter-vehicle repulsion is set by
k2·α3 = REPULSION_RATIO·k_p (the same geometric scaling gives a closest pair of 0.233 m,
below the 0.25 m target; measured in docs/loop-design.md). d_bmin is 0 in flight.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gcs_formation.errors import SafetyError

from .controller import LoopSettings
from .gains import PAPER_GAINS, Gains

__all__ = [
    "DAMPING_RATIO",
    "DEFAULT_ACCEL_LIMIT_MPS2",
    "DEFAULT_SETPOINT_FORM",
    "FLIGHT_PROFILE",
    "FLIGHT_SETPOINT_FORMS",
    "GAIN_MARGIN",
    "INTEGRAL_TIME_S",
    "KV_T_PRODUCT",
    "LOOP_PROFILES",
    "MODEL_PROFILE",
    "REPULSION_RATIO",
    "SAL_SHARE",
    "FlightProfile",
    "StabilityReport",
    "check_stability",
    "continuous_loop_matrix",
    "flight_gains",
    "follower_loop_gains",
    "gains_for_config",
    "laplacian_modes",
    "loop_settings",
    "max_stable_kv",
    "max_stable_latency",
    "plant_lags",
    "sampled_loop_matrix",
    "saturated_recovery",
    "spectral_radius",
    "spectral_radius_kpkv",
]

#: Velocity gain × period of the flight profile (a discrete velocity-loop pole at 1 − 0.24).
KV_T_PRODUCT = 0.24
#: The flight velocity gain is at most the stability limit divided by this (≈ 8 dB).
GAIN_MARGIN = 2.5
#: Damping ratio of ë + k_v ė + k_p e = 0 that fixes k_p from k_v (k_p = k_v²/(4ζ²)).
DAMPING_RATIO = 2.0
#: Share of k_p and k_v carried by the (bounded) sal terms; the rest is linear (F_b, damping).
SAL_SHARE = 0.5
#: k2·α3 = this × k_p: the inter-vehicle repulsion's scale (m/s²) in units of the position gain.
#: Measured (docs/loop-design.md): the geometric scaling used for k3 would give k2·α3 ≈ 0.16·k_p
#: and a closest pair of 0.233 m in the paper scenario; 1.0 gives ≈ 0.36 m.
REPULSION_RATIO = 1.0
#: Integral time (s) of the optional integral action: k_i = k_p / INTEGRAL_TIME_S.
INTEGRAL_TIME_S = 2.0
#: Acceleration cap assumed when sizing δ if the config gives none (m/s²).
DEFAULT_ACCEL_LIMIT_MPS2 = 5.0


@dataclass(frozen=True, kw_only=True)
class FlightProfile:
    """The constants of the flight gain profile (see the module docstring); all documented."""

    name: str = "flight"
    kv_t_product: float = KV_T_PRODUCT
    gain_margin: float = GAIN_MARGIN
    damping_ratio: float = DAMPING_RATIO
    sal_share: float = SAL_SHARE
    deformation_ref_m: float = 1.0
    repulsion_ratio: float = REPULSION_RATIO


FLIGHT_PROFILE = FlightProfile()
#: The profile when the law runs on the ideal model (``LoopSettings.law_input == "model"``):
#: that loop has no latency and no lag, and ζ = 1.5 (k_p = 16 s⁻² at k_v = 12 s⁻¹) recovers
#: the formation faster after avoidance (docs/loop-design.md, "damping ratio").
MODEL_PROFILE = FlightProfile(name="flight-model", damping_ratio=1.5)


#: The loop chosen per autopilot by measurement against the calibrated emulator models
#: (docs/loop-design.md, ``python3 benchmarks/loop_design.py``): which setpoint form to send,
#: what the law is evaluated on (``LoopSettings.law_input``) and whether the controller adds
#: integral action. The station builds its ``LoopSettings`` from these (``loop_settings``).
LOOP_PROFILES: dict[str, dict[str, Any]] = {
    # PX4 flies acceleration-only setpoints open loop (0.1 s delay + 0.15 s lag into 1 /s
    # drag): the ground-station loop is unstable there at k_v = 12 s^-1. Its position loop
    # tracks an ideal model well once the drag is fed forward (SIH_KDV / SIH_MASS = 1 /s).
    "px4": {"setpoint_form": "pos_vel_accel", "law_input": "model", "integral": False,
            "drag_ff_per_s": 1.0},
    # ArduPilot jerk-limits (5 m/s^3) every acceleration it is given: a loop closed through
    # that diverges; its own kinematic target + position loop tracks the ideal model.
    # Drag feed-forward makes it worse (its target integrates the extra acceleration).
    # GUIDED feeds the setpoint through a kinematic shaper (AP_Math/control.cpp
    # shape_pos_vel_accel_xy): its correction toward our target is capped at WPNAV_ACCEL
    # (2.5 m/s^2), the feed-forward passes on top, and the total is rate-limited at
    # PSC_JERK_XY (5 m/s^3). A model saturating at 3 m/s^2 in bang-bang reversals needs far
    # more jerk than that: ArduCopter SITL lagged, the model radius dragged the models back,
    # and the chevron limit-cycled from the start (1.7 m error, a vehicle inside an
    # obstacle). Capped at 90 % of WPNAV_ACCEL the gather converges and the flight holds
    # 0.067 m (docs/sitl.md). The station reads WPNAV_ACCEL from each vehicle; this is its
    # default (AC_WPNav.cpp WPNAV_ACCELERATION, 250 cm/s^2), used when the read fails.
    "ardupilot": {"setpoint_form": "pos_vel_accel", "law_input": "model", "integral": False,
                  "drag_ff_per_s": 0.0, "guidance_accel_mps2": 2.5},
}
#: Share of an autopilot's own guidance acceleration limit (``guidance_accel_mps2``,
#: ArduPilot's WPNAV_ACCEL) that its model may ask for.
GUIDANCE_ACCEL_SHARE = 0.9
#: Setpoint form per autopilot (the station's ``FLIGHT_SETPOINT_FORMS`` lookup).
DEFAULT_SETPOINT_FORM: dict[str, str] = {k: v["setpoint_form"] for k, v in LOOP_PROFILES.items()}
FLIGHT_SETPOINT_FORMS = DEFAULT_SETPOINT_FORM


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


# ---------------------------------------------------------------------------------------------
# The flight profile
# ---------------------------------------------------------------------------------------------

def _sal_shape(x: float, a: float, delta: float) -> float:
    """sal(x, 1, a, δ) for x >= 0."""
    return x * delta ** (a - 1.0) if x <= delta else x**a


def flight_gains(period_s: float, latency_s: float, lag_s: float | Sequence[float], *,
                 predict: bool = True, accel_limit_mps2: float | None = None,
                 relative_damping: bool = True, base: Gains = PAPER_GAINS,
                 profile: FlightProfile = FLIGHT_PROFILE) -> Gains:
    """The flight gain set for a loop of period T, latency L and vehicle lag τ.

    Derivation in the module docstring. ``base`` supplies the leader reference's gains and the
    thresholds (d_tmin, d_bmin, d_safe, d_o, η, r_goal, a), kept as they are. With
    ``relative_damping`` False (the paper's −α5·v_i, which fights tracking) the damping share
    goes to sal so the follower's damping term does not drag every vehicle behind its slot.
    """
    if not period_s > 0:
        raise SafetyError(f"control.loop_period_s: expected > 0 s, got {period_s}")
    kv_cap = profile.kv_t_product / period_s
    kv_max = max_stable_kv(period_s, latency_s, lag_s, predict=predict,
                           damping_ratio=profile.damping_ratio)
    kv = min(kv_cap, kv_max / profile.gain_margin)
    kp = kv * kv / (4.0 * profile.damping_ratio**2)
    share_p = profile.sal_share
    share_v = profile.sal_share if relative_damping else 1.0
    kp_sal, kv_sal = share_p * kp, share_v * kv
    limit = DEFAULT_ACCEL_LIMIT_MPS2 if accel_limit_mps2 is None else accel_limit_mps2
    a = base.a
    # sal's position term is kp_sal·δ at the edge of its linear zone: make that half the cap.
    delta = 0.5 * limit / kp_sal
    alpha = kp_sal * delta ** (1.0 - a)
    gamma = kv_sal / kp_sal
    k1 = (1.0 - share_p) * kp / base.alpha2
    k4 = (1.0 - share_v) * kv / base.alpha5
    e_ref = profile.deformation_ref_m
    paper_restoring = base.k1 * base.alpha2 * e_ref + base.alpha * _sal_shape(e_ref, base.a,
                                                                           base.delta)
    flight_restoring = k1 * base.alpha2 * e_ref + alpha * _sal_shape(e_ref, a, delta)
    scale = flight_restoring / paper_restoring
    # d_bmin = 0: F_b's dead zone would drop half of k_p inside it (a slower, discontinuous
    # loop right where the accuracy target lives).
    return dataclasses.replace(base, alpha=alpha, gamma=gamma, sal_delta=delta, k1=k1, k4=k4,
                               d_bmin=0.0, k2=profile.repulsion_ratio * kp / base.alpha3,
                               k3=base.k3 * scale)


def gains_for_config(config: object, settings: LoopSettings | None = None) -> Gains:
    """The Gains a flight should use: the config's own, or the flight profile for its loop.

    ``config`` is a ``FlightConfig``: when ``config.control.gain_profile == "flight"`` the
    gains come from ``flight_gains(loop_period_s, latency_s, plant_lag_s, predict=...,
    accel_limit_mps2=limits.accel_mps2, relative_damping=switches.relative_damping,
    base=config.gains)`` (the config layer's ``effective_gains()``, which also applies
    ``control.sal_threshold``); otherwise ``config.gains`` unchanged.

    ``settings`` with ``law_input == "model"``: the law's loop is the ideal model sampled at
    ``settings.period_s``, with no latency and no vehicle lag, so the flight profile is derived
    for L = 0, τ = 0 and with ``MODEL_PROFILE`` (ζ = 1.5: a stiffer position gain, which that
    loop affords; measured in docs/loop-design.md).
    """
    control = config.control  # type: ignore[attr-defined]
    flight = getattr(control, "gain_profile", "config") == "flight"
    if flight and settings is not None and settings.law_input == "model":
        limits = getattr(config, "limits", None)
        g = flight_gains(settings.period_s, 0.0, 0.0, predict=settings.predict,
                         accel_limit_mps2=getattr(limits, "accel_mps2", None),
                         relative_damping=bool(config.switches.relative_damping),  # type: ignore[attr-defined]
                         base=config.gains, profile=MODEL_PROFILE)  # type: ignore[attr-defined]
        threshold = getattr(control, "sal_threshold", None)
        return g if threshold is None else dataclasses.replace(g, sal_delta=threshold)
    effective = getattr(config, "effective_gains", None)
    if callable(effective):
        # One source of truth: the config layer applies the profile (and sal_threshold).
        return effective()
    if not flight:
        return config.gains  # type: ignore[attr-defined]
    period = control.loop_period_s
    if period is None:
        raise SafetyError("control.gain_profile: 'flight' needs control.loop_period_s "
                          "(the flight profile is derived from the loop period)")
    limits = getattr(config, "limits", None)
    return flight_gains(period, control.latency_s, control.plant_lag_s,
                        predict=bool(getattr(control, "predict", True)),
                        accel_limit_mps2=getattr(limits, "accel_mps2", None),
                        relative_damping=bool(config.switches.relative_damping),  # type: ignore[attr-defined]
                        base=config.gains)  # type: ignore[attr-defined]


def loop_settings(config: object, autopilot: str | Sequence[str] | None = None, *,
                  gains: Gains | None = None,
                  guidance_accel_mps2: Sequence[float | None] | None = None) -> LoopSettings:
    """The ``LoopSettings`` a flight of ``config`` runs with: the station and the simulator.

    Period: ``control.loop_period_s`` (else ``1 / station.rate_hz``); ``predict``, the limits
    and the geofence from the file. ``autopilot`` ("px4" | "ardupilot", or one per vehicle
    for a mixed fleet) applies that autopilot's measured profile (``LOOP_PROFILES``: setpoint
    form, law input, integral action, drag feed-forward, the acceleration its own guidance
    follows); None keeps the file's ``control.setpoint_form`` with the law on the
    measurements. A mixed fleet gets each vehicle's drag feed-forward and acceleration cap
    (the setpoint form and law input must agree, as they do). ``guidance_accel_mps2`` (one per
    vehicle, None = the profile's default): the guidance acceleration limit read from each
    vehicle (ArduPilot's WPNAV_ACCEL); its model is capped at ``GUIDANCE_ACCEL_SHARE`` of it.
    Integral action, where a
    profile asks for it, is k_i = k_p / ``INTEGRAL_TIME_S`` with k_p from ``gains`` (default
    ``gains_for_config(config)``).
    """
    control = config.control  # type: ignore[attr-defined]
    limits = getattr(config, "limits", None)
    period = control.loop_period_s
    if period is None:
        station = getattr(config, "station", None)
        period = 1.0 / float(getattr(station, "rate_hz", 50.0))
    form = control.setpoint_form
    law_input = "measured"
    ki = 0.0
    drag: float | tuple[float, ...] = 0.0
    accel = getattr(limits, "accel_mps2", None)
    caps: tuple[float, ...] | None = None
    per_vehicle = [autopilot] if isinstance(autopilot, str) or autopilot is None \
        else list(autopilot)
    if per_vehicle and per_vehicle[0] is not None:
        for ap in per_vehicle:
            if ap not in LOOP_PROFILES:
                raise SafetyError(f"autopilot: expected one of {', '.join(LOOP_PROFILES)} "
                                  f"(got {ap!r})")
        profs = [LOOP_PROFILES[ap] for ap in per_vehicle]
        prof = profs[0]
        for key in ("setpoint_form", "law_input", "integral"):
            if any(p.get(key) != prof.get(key) for p in profs):
                raise SafetyError(f"a mixed fleet needs one {key} for every autopilot "
                                  f"({', '.join(sorted(set(per_vehicle)))} differ)")
        form, law_input = prof["setpoint_form"], prof["law_input"]
        # The autopilot's own guidance acceleration limit bounds what its model may ask.
        read = list(guidance_accel_mps2) if guidance_accel_mps2 is not None else []
        if read and len(read) != len(profs):
            raise SafetyError(f"guidance_accel_mps2: expected {len(profs)} values, one per "
                              f"vehicle (got {len(read)})")
        own = []
        for k, p in enumerate(profs):
            g = read[k] if read and read[k] is not None else p.get("guidance_accel_mps2")
            own.append(GUIDANCE_ACCEL_SHARE * float(g) if g is not None else math.inf)
        if len(set(per_vehicle)) == 1 and len(set(own)) == 1:
            drag = float(prof.get("drag_ff_per_s", 0.0))
            if math.isfinite(own[0]):
                accel = own[0] if accel is None else min(float(accel), own[0])
        else:
            drag = tuple(float(p.get("drag_ff_per_s", 0.0)) for p in profs)
            file_cap = math.inf if accel is None else float(accel)
            if any(math.isfinite(c) and c < file_cap for c in own):
                caps = tuple(min(c, file_cap) for c in own)
        if prof.get("integral"):
            g = gains_for_config(config) if gains is None else gains
            ki = follower_loop_gains(g)[0] / INTEGRAL_TIME_S
    return LoopSettings(period_s=float(period), predict=bool(getattr(control, "predict", True)),
                        setpoint_form=form, law_input=law_input,
                        accel_limit_mps2=accel, vehicle_accel_limit_mps2=caps,
                        speed_limit_mps=getattr(limits, "speed_mps", None),
                        integral_gain_s3=ki, drag_ff_per_s=drag,
                        geofence=getattr(config, "geofence", None))


# ---------------------------------------------------------------------------------------------
# The pre-flight check
# ---------------------------------------------------------------------------------------------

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


@dataclass(frozen=True)
class StabilityReport:
    """What the station prints before take-off, and ``simulate`` before it runs.

    ``spectral_radius`` of the worst Laplacian mode; ``kp``/``kv`` the common-mode loop gains;
    ``kv_max`` the largest stable velocity gain at this T, L, τ (same k_p/k_v law);
    ``gain_margin`` = kv_max / kv (> 1 stable); ``stable`` ρ < 1 and the saturated recovery;
    ``verdict`` one line; ``max_latency_s`` the largest telemetry age these gains survive
    (common mode, up to 1 s); ``loop`` "sampled" or "continuous"; ``recovered`` whether the
    large-signal run under the cap came back (``recovery_tail_m`` its residual);
    ``suggestion`` the gains that would be stable for this loop (when it is not).
    """

    spectral_radius: float
    kp: float
    kv: float
    kv_max: float
    gain_margin: float
    period_s: float
    latency_s: float
    lag_s: float
    predict: bool
    stable: bool
    verdict: str
    max_latency_s: float = math.inf
    loop: str = "sampled"
    lags_s: tuple[float, ...] = ()
    recovered: bool = True
    recovery_tail_m: float = 0.0
    suggestion: str = ""


def plant_lags(config: object, plant: object = None) -> tuple[float, ...]:
    """The vehicle's acceleration lags (s) for the check: ``plant``'s first-order stages
    (any object with ``delay_s`` and ``lag_s``, e.g. a ``simulate.plant.PlantModel``; ``lag_s``
    None means the file's ``control.plant_lag_s``), or the file's ``control.plant_lag_s``."""
    lag = float(config.control.plant_lag_s)  # type: ignore[attr-defined]
    if plant is None:
        return (lag,)
    own = getattr(plant, "lag_s", None)
    return tuple(t for t in (float(getattr(plant, "delay_s", 0.0)),
                             lag if own is None else float(own)) if t > 0) or (0.0,)


def _mode_radius(gains: Gains, lam: float, *, continuous: bool, step: float, latency: float,
                 lags: tuple[float, ...], predict: bool) -> float:
    """Spectral radius of one Laplacian mode's loop: the continuous engine's step at ``step``
    (= dt), or the sampled loop at period ``step`` with its latency."""
    kp, kv = follower_loop_gains(gains, laplacian_eig=lam)
    if continuous:
        return float(np.max(np.abs(np.linalg.eigvals(
            continuous_loop_matrix(kp, kv, step, lags)))))
    return spectral_radius_kpkv(kp, kv, step, latency, lags, predict=predict)


def _suggest(config: object, *, step: float, continuous: bool, latency: float,
             lags: tuple[float, ...], predict: bool, cap: float | None, dt_s: float,
             period: float | None, adjacency: Any) -> str:
    """The flight profile's gains for this loop, written as the file's keys, checked to pass.

    The file describes the vehicle by one lag (``control.plant_lag_s``); the profile derived
    for the sum of the real lags may still fail on the real chain, so the lag given to it
    grows until the gains pass both parts of the check on the real chain."""
    lag_eq = max(sum(lags), 1e-3)
    modes = laplacian_modes(adjacency)
    common_ok: float | None = None
    worst_mode = 0.0

    def rho_of(fg: Gains, lam: float) -> float:
        return _mode_radius(fg, lam, continuous=continuous, step=step, latency=latency,
                            lags=lags, predict=predict)

    for _ in range(12):
        try:
            fg = flight_gains(step, latency, lag_eq, predict=predict, accel_limit_mps2=cap,
                              relative_damping=bool(config.switches.relative_damping),  # type: ignore[attr-defined]
                              base=config.gains)  # type: ignore[attr-defined]
        except (SafetyError, ValueError):
            break
        recovers = all(
            saturated_recovery(fg, period_s=period, dt_s=dt_s, latency_s=latency, lag_s=lags,
                               accel_limit_mps2=cap, predict=predict, error_m=e0)[0]
            for e0 in (1.0, 5.0))
        if recovers and rho_of(fg, 0.0) < 1.0:
            bad = [lam for lam in modes if rho_of(fg, lam) >= 1.0]
            if not bad:
                fkp, fkv = follower_loop_gains(fg)
                keys = f"gain_profile: flight, plant_lag_s: {lag_eq:.3g}"
                if continuous:
                    keys += f", loop_period_s: {step:g}"
                return (f"gains that are stable for this loop: control: {{{keys}}} "
                        f"(k_p={fkp:.3g} s^-2, k_v={fkv:.3g} s^-1: alpha={fg.alpha:.4g}, "
                        f"gamma={fg.gamma:.4g}, sal_delta={fg.delta:.4g}, k1={fg.k1:.4g}, "
                        f"k4={fg.k4:.4g})")
            common_ok = common_ok or lag_eq
            worst_mode = max(worst_mode, max(bad))
        lag_eq *= 1.5
    if common_ok is not None:
        return (f"the flight profile stabilises the formation's common mode here "
                f"(control.gain_profile: flight, plant_lag_s: {common_ok:.3g}) but not the "
                f"consensus term's Laplacian mode {worst_mode:g} of this topology through these "
                "lags: fly the law on the ideal model (the station's autopilot profiles, "
                "simulate --autopilot) or use a sparser topology")
    return "no stable flight profile found for this loop"


def check_stability(config: object, *, gains: Gains | None = None, force: bool = False,
                    settings: LoopSettings | None = None, plant: object = None,
                    dt_s: float = 0.001, period_s: float | Any | None = ...,
                    latency_s: float | None = None,
                    accel_limit_mps2: float | Any | None = ...) -> StabilityReport:
    """The one stability check of every loop the product runs; raises SafetyError if the loop
    cannot be stable (``force`` returns the report instead, for an operator who insists).

    The loop: sampled at ``settings.period_s`` (the station's), else at ``period_s`` (``...``:
    the file's ``control.loop_period_s``), else continuous at ``dt_s`` (the offline
    simulator's step). The vehicle: ``plant`` (a ``simulate.plant`` model: its delay and lag
    stages, see ``plant_lags``) or the file's ``control.plant_lag_s``; ``latency_s`` (default
    the file's) for a sampled loop. With ``settings.law_input == "model"`` the law's loop is the
    ideal model sampled at T (no latency, no lag: the autopilot closes the vehicle's loop
    onboard). Two parts, both must pass: the linearised loop in sal's linear zone (spectral
    radius of the exact one-period map, every Laplacian mode) and a large-signal run of the
    follower's own law from 1 m and 5 m errors through the lags and the acceleration cap
    (``accel_limit_mps2``; ``...``: the settings' or the file's). When it fails the verdict
    names the flight profile's gains for the same loop, which pass.
    """
    control = config.control  # type: ignore[attr-defined]
    g = gains_for_config(config, settings) if gains is None else gains
    if settings is not None:
        period = settings.period_s
    elif period_s is ...:
        period = control.loop_period_s
    else:
        period = period_s
    latency = float(control.latency_s if latency_s is None else latency_s)
    lags = plant_lags(config, plant)
    predict = bool(getattr(control, "predict", True)) if settings is None else settings.predict
    on_model = settings is not None and settings.law_input == "model"
    if on_model:
        latency, lags = 0.0, (0.0,)
    if accel_limit_mps2 is ...:
        limits = getattr(config, "limits", None)
        cap = (settings.accel_limit_mps2 if settings is not None
               else getattr(limits, "accel_mps2", None))
    else:
        cap = accel_limit_mps2
    kp, kv = follower_loop_gains(g)
    adjacency = getattr(config, "adjacency", None)
    continuous = period is None
    if continuous:
        latency = 0.0
    step = float(dt_s if period is None else period)
    rho = max(_mode_radius(g, lam, continuous=continuous, step=step, latency=latency,
                           lags=lags, predict=predict) for lam in laplacian_modes(adjacency))
    ratio = kp / kv**2 if kv > 0 else 0.0
    zeta = 1.0 / math.sqrt(4 * ratio) if ratio > 0 else DAMPING_RATIO
    kv_max = max_stable_kv(step, latency, lags, predict=predict, damping_ratio=zeta)
    margin = kv_max / kv if kv > 0 else math.inf
    recovered, tail = True, 0.0
    if rho < 1.0:
        for e0 in (1.0, 5.0):
            ok, res = saturated_recovery(g, period_s=period, dt_s=dt_s, latency_s=latency,
                                         lag_s=lags, accel_limit_mps2=cap, predict=predict,
                                         error_m=e0)
            tail = max(tail, res)
            recovered = recovered and ok
    stable = rho < 1.0 and recovered
    max_lat = math.inf if (on_model or continuous) else max_stable_latency(
        kp, kv, period, lags, predict=predict)
    word = "stable" if stable else "UNSTABLE"
    kind = "continuous loop" if continuous else "sampled loop"
    where = " (law on the ideal model)" if on_model else ""
    lag_txt = "+".join(f"{t:g}" for t in lags)
    at = f"dt={dt_s:g} s" if continuous else f"T={period:g} s, L={latency:g} s"
    cap_txt = "no cap" if cap is None else f"cap {cap:g} m/s^2"
    tail_txt = "" if (on_model or continuous) else f", stable up to L={max_lat:.3g} s"
    sat = "" if rho >= 1.0 else (
        f"; from 1 m and 5 m errors under {cap_txt}: "
        + ("recovers" if recovered else f"does NOT recover (residual {tail:.3g} m)"))
    verdict = (f"{kind} {word}{where}: spectral radius {rho:.3f} at {at}, lag={lag_txt} s "
               f"(k_p={kp:.3g} s^-2, k_v={kv:.3g} s^-1, gain margin {margin:.2f}x{tail_txt})"
               f"{sat}")
    suggestion = ""
    if not stable:
        suggestion = _suggest(config, step=step, continuous=continuous, latency=latency,
                              lags=lags, predict=predict, cap=cap, dt_s=dt_s,
                              period=period, adjacency=adjacency)
    report = StabilityReport(rho, kp, kv, kv_max, margin, float(step), latency,
                             float(sum(lags)), predict, stable, verdict, max_lat,
                             loop="continuous" if continuous else "sampled", lags_s=lags,
                             recovered=recovered, recovery_tail_m=tail, suggestion=suggestion)
    if not stable and not force:
        raise SafetyError(f"{verdict}; refusing to run it; {suggestion} (or --force)")
    return report

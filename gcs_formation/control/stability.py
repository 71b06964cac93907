"""The pre-flight check: the spectral radius of every loop the flight closes, and how the
formation recovers from a large error under the acceleration cap (what the station prints
before take-off and ``simulate`` before it runs; docs/loop-design.md "The stability check")."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from gcs_formation.errors import SafetyError

from .controller import LoopSettings
from .gains import Gains
from .sampled_loop import (
    DAMPING_RATIO,
    continuous_loop_matrix,
    follower_loop_gains,
    laplacian_modes,
    max_stable_kv,
    max_stable_latency,
    saturated_recovery,
    spectral_radius_kpkv,
)
from .tuning import (
    flight_gains,
    gains_for_config,
)

__all__ = [
    "StabilityReport",
    "check_stability",
    "plant_lags",
]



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

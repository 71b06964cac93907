"""Gains for closing the loop at the link rate: the flight profile and the loop per autopilot.

Why this module exists (ERRATA.md §1, DESIGN.md "Closing the loop at the link rate"): in sal's
linear zone the paper's gains give each follower a position gain of ≈ 1131 s⁻² and a velocity
gain of ≈ 1943 s⁻¹. Sampled every 20 ms, delayed by tens of ms and fed to a vehicle that lags
its acceleration command by ≈ 0.05 s, that loop is violently unstable. The flight path
therefore uses its own gain set, derived here from the loop period T, the telemetry latency L
and the vehicle's lag τ (never hand-picked), and the operator is told the spectral radius of
the linearised sampled loop before take-off.

The loop math (the follower's linearised error loop, the sampled loop and its spectral
radius) is in :mod:`.sampled_loop`; the pre-flight check built on it in :mod:`.stability`.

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

from gcs_formation.errors import SafetyError

from .barrier import BarrierSettings
from .controller import LoopSettings
from .followers import FollowerEscapeSettings
from .gains import PAPER_GAINS, Gains
from .passage import PassageSettings
from .sampled_loop import (
    DAMPING_RATIO,
    follower_loop_gains,
    laplacian_modes,
    max_stable_kv,
    max_stable_latency,
    sampled_loop_matrix,
    spectral_radius,
    spectral_radius_kpkv,
)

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
    "barrier_settings",
    "command_speed",
    "flight_gains",
    "follower_loop_gains",
    "gains_for_config",
    "laplacian_modes",
    "loop_settings",
    "max_stable_kv",
    "max_stable_latency",
    "reference_bounds",
    "sampled_loop_matrix",
    "spectral_radius",
    "spectral_radius_kpkv",
]

#: Velocity gain × period of the flight profile (a discrete velocity-loop pole at 1 − 0.24).
KV_T_PRODUCT = 0.24
#: The flight velocity gain is at most the stability limit divided by this (≈ 8 dB).
GAIN_MARGIN = 2.5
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
            "drag_ff_per_s": 1.0,
            # The safety filter's budget (benchmarks/barrier_budget.py, PX4's plant model):
            # braking at 2 m/s^2 from v it stops <= 0.047 m + 0.15 s * v past its model.
            # The tracking margin is SITL's, not the model's: on the long leg PX4 SIH's
            # estimate passed 0.18 m closer to obstacle 1 than its setpoint (1.169 -> 0.989 m
            # against a 1.0 m margin; its lag, and the 0.07-0.09 m its estimate wanders).
            "brake_mps2": 2.0, "tracking_margin_m": 0.15, "reaction_s": 0.15,
            # Its speed overshoot over a model that reaches a speed v at 5 m/s^2 and holds it
            # (benchmarks/barrier_budget.py --speed): peak <= (1 + 0.15) v + 0.04 m/s.
            "speed_overshoot": (0.15, 0.04)},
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
                  "drag_ff_per_s": 0.0, "guidance_accel_mps2": 2.5,
                  # Safety filter budget (benchmarks/barrier_budget.py, ArduPilot's plant
                  # model): braking at 1 m/s^2 it stops <= 0.049 m + 0.07 s * v past its model
                  # after a gentle ramp, but <= 0.037 m + 0.75 s * v after a step to its
                  # 2.25 m/s^2 cap (1.16 m at 1.5 m/s): its jerk-limited target (PSC_JERK_XY
                  # 5 m/s^3) carries an acceleration on. The response is also predicted
                  # (delay 0.048 s + lag 0.073 s, then a ramp at 5 m/s^3; docs/control.md
                  # "The response").
                  "brake_mps2": 1.0, "tracking_margin_m": 0.05, "reaction_s": 0.75,
                  "response_s": 0.12, "response_jerk_mps3": 5.0,
                  # Speed overshoot at its 2.25 m/s^2 model cap: peak <= v + 0.72 m/s.
                  "speed_overshoot": (0.0, 0.72)},
}
#: The safety filter's braking without an autopilot profile (m/s²; capped by the vehicle's cap).
BARRIER_BRAKE_MPS2 = 2.0
#: Share of an autopilot's own guidance acceleration limit (``guidance_accel_mps2``,
#: ArduPilot's WPNAV_ACCEL) that its model may ask for.
GUIDANCE_ACCEL_SHARE = 0.9
#: The leader reference's speed bound as a share of the vehicles' command speed: the rest is
#: the followers' headroom to catch up with their slots after a deformation. Measured on
#: ``vehicles/chevron-long.yaml`` (offline, the station's loop, docs/control.md "The long
#: leg"): unbounded, the reference cruised at up to 13 m/s and the formation trailed it by
#: 27 m; at 0.8 with pacing (floor 0.5) the post-avoidance error fell 0.74 -> 0.12 m (PX4).
#: Unbounded, ArduCopter SITL's reference ran 62 m in 10 s and the formation trailed it by
#: 32 m (docs/control.md): every fleet with a speed limit is bounded and paced.
REFERENCE_SPEED_SHARE = 0.8
#: The reference's acceleration bound as a share of the command's cap (the slowest vehicle's):
#: a reference that speeds up or slows down faster than the vehicles can leaves them behind.
REFERENCE_ACCEL_SHARE = 0.5
#: Setpoint form per autopilot (the station's ``FLIGHT_SETPOINT_FORMS`` lookup).
DEFAULT_SETPOINT_FORM: dict[str, str] = {k: v["setpoint_form"] for k, v in LOOP_PROFILES.items()}
FLIGHT_SETPOINT_FORMS = DEFAULT_SETPOINT_FORM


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
    cmd_speed = command_speed(getattr(limits, "speed_mps", None), per_vehicle)
    ref_speed, ref_accel = reference_bounds(cmd_speed, accel if caps is None else min(caps))
    return LoopSettings(period_s=float(period), predict=bool(getattr(control, "predict", True)),
                        setpoint_form=form, law_input=law_input,
                        accel_limit_mps2=accel, vehicle_accel_limit_mps2=caps,
                        speed_limit_mps=getattr(limits, "speed_mps", None),
                        integral_gain_s3=ki, drag_ff_per_s=drag,
                        geofence=getattr(config, "geofence", None),
                        command_speed_mps=cmd_speed,
                        reference_speed_mps=ref_speed, reference_accel_mps2=ref_accel,
                        barrier=barrier_settings(config, per_vehicle),
                        passage=_passage_settings(config),
                        follower_escape=_follower_settings(config))


def reference_bounds(command_speed_mps: float | None, accel_cap_mps2: float | None
                     ) -> tuple[float | None, float | None]:
    """(speed m/s, acceleration m/s²) the leader reference is held to: shares
    ``REFERENCE_SPEED_SHARE`` of the command speed and ``REFERENCE_ACCEL_SHARE`` of the
    acceleration cap, so that the followers have room to catch up (both None without a speed
    limit: the paper's reference, which the demo and the reproduction fly, is left alone).
    The controller paces the speed bound (``LoopSettings.pace_*``) and slows it in time to
    stop on the target (``limits.stopping_speed``)."""
    if command_speed_mps is None:
        return None, None
    accel = None if accel_cap_mps2 is None or not math.isfinite(accel_cap_mps2) \
        else REFERENCE_ACCEL_SHARE * float(accel_cap_mps2)
    return REFERENCE_SPEED_SHARE * float(command_speed_mps), accel


def command_speed(limit_mps: float | None, autopilots: Sequence[str | None]) -> float | None:
    """The speed to command so that no vehicle's true speed exceeds ``limit_mps``: each
    autopilot overshoots a model that reaches a speed v and holds it, up to
    (1 + ratio)·v + offset (``LOOP_PROFILES[...]["speed_overshoot"]``, measured on its plant
    model); the fleet gets the smallest (never below half the limit). None: no limit, or no
    autopilot profile (the command is the limit)."""
    if limit_mps is None:
        return None
    speeds = []
    for ap in autopilots:
        ratio, offset = LOOP_PROFILES.get(ap or "", {}).get("speed_overshoot", (0.0, 0.0))
        speeds.append(max(0.5 * limit_mps, (limit_mps - offset) / (1.0 + ratio)))
    return min(speeds) if speeds else None


def barrier_settings(config: object, autopilots: Sequence[str | None]) -> BarrierSettings | None:
    """The safety filter for ``config`` (None unless its switches have ``safety_filter``): the
    file's collision distance and obstacle margin, each autopilot's budget from
    ``LOOP_PROFILES`` (``brake_mps2``, ``tracking_margin_m``, ``reaction_s``; one per vehicle
    for a mixed fleet). Without an autopilot profile the vehicle is taken to track exactly
    and to respond after ``control.plant_lag_s``."""
    switches = getattr(config, "switches", None)
    if switches is None or not getattr(switches, "safety_filter", False):
        return None
    limits = getattr(config, "limits", None)
    collision = float(getattr(limits, "collision_distance_m", 0.2))
    margin = getattr(limits, "obstacle_margin_m", None)
    lag = float(getattr(config.control, "plant_lag_s", 0.0))  # type: ignore[attr-defined]
    plain = {"brake_mps2": BARRIER_BRAKE_MPS2, "tracking_margin_m": 0.0, "reaction_s": lag,
             "response_s": 0.0, "response_jerk_mps3": 0.0}
    profs = [LOOP_PROFILES.get(ap, plain) if ap is not None else plain for ap in autopilots]

    def each(key: str) -> float | tuple[float, ...]:
        values = tuple(float(p.get(key, plain[key])) for p in profs)
        return values[0] if len(set(values)) == 1 else values

    return BarrierSettings(collision_distance_m=collision,
                           obstacle_margin_m=collision if margin is None else float(margin),
                           brake_mps2=each("brake_mps2"),
                           tracking_margin_m=each("tracking_margin_m"),
                           reaction_s=each("reaction_s"), response_s=each("response_s"),
                           response_jerk_mps3=each("response_jerk_mps3"))


def _passage_settings(config: object) -> PassageSettings | None:
    """The passage logic's settings when the file's switches ask for it (improved)."""
    switches = getattr(config, "switches", None)
    limits = getattr(config, "limits", None)
    if not getattr(switches, "passage", False):
        return None
    return PassageSettings(
        collision_distance_m=float(getattr(limits, "collision_distance_m", 0.2)),
        obstacle_margin_m=getattr(limits, "obstacle_margin_m", None))


def _follower_settings(config: object) -> FollowerEscapeSettings | None:
    """The follower escape's settings when the file's switches ask for it (improved)."""
    if not getattr(getattr(config, "switches", None), "follower_escape", False):
        return None
    limits = getattr(config, "limits", None)
    return FollowerEscapeSettings(
        collision_distance_m=float(getattr(limits, "collision_distance_m", 0.2)))

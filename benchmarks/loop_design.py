"""Measure setpoint forms and loop settings against the calibrated emulator models, in-process.

Drives the station's own ``FormationController`` (the code the MAVLink path runs) against
``sim_bridge.physics.step`` with the calibrated PX4 / ArduPilot response models (the code the
emulator runs), without sockets: 50 Hz telemetry (the autopilot's estimate), the controller
ticking at the loop period on samples ``--latency`` old, the setpoints held between ticks.
Prints one row per configuration with the report's metrics, computed from telemetry as the
demo does. The ground-station code never imports sim_bridge; only this measurement script
does.

    python3 benchmarks/loop_design.py                      # the table in docs/loop-design.md
    python3 benchmarks/loop_design.py --autopilot px4 --only pva-model
    python3 benchmarks/loop_design.py --noise              # with the emulator's estimate noise
    python3 benchmarks/loop_design.py --stability          # spectral radius / gain table
    python3 benchmarks/loop_design.py --repulsion          # k2 sweep, offline simulator
    python3 benchmarks/loop_design.py --offline            # profiles in the offline simulator
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcs_formation.config import load_config  # noqa: E402
from gcs_formation.control.controller import FormationController, LoopSettings  # noqa: E402
from gcs_formation.control.tuning import (  # noqa: E402
    LOOP_PROFILES,
    MODEL_PROFILE,
    flight_gains,
    follower_loop_gains,
    spectral_radius_kpkv,
)
from gcs_formation.report.metrics import Trajectory, compute_metrics  # noqa: E402
from sim_bridge import models, physics  # noqa: E402

PAPER_FIVE = ROOT / "vehicles" / "paper-five.yaml"

#: (name, setpoint_form, law_input, integral) measured per autopilot.
CASES = [
    ("accel", "accel", "measured", False),
    ("accel+I", "accel", "measured", True),
    ("va", "vel_accel", "measured", False),
    ("pva", "pos_vel_accel", "measured", False),
    ("va-model", "vel_accel", "model", False),
    ("pva-model", "pos_vel_accel", "model", False),
    ("pva-model+dragff", "pos_vel_accel", "model", False),
]

METRICS = ("post_avoidance_error_mean_m", "min_separation_m", "min_obstacle_clearance_m",
           "collisions", "max_deformation_m", "arrival_time_s", "peak_accel_after_1s_mps2")


def enu_to_ned(a: np.ndarray) -> np.ndarray:
    """ENU (x east, y north, z up) -> NED, last axis."""
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


ned_to_enu = enu_to_ned  # the swap is its own inverse


def fly(autopilot: str, form: str, law_input: str, integral: bool, *, period_s: float = 0.02,
        latency_s: float = 0.02, lag_s: float = 0.05, model_kind: str = "calibrated",
        noise: bool = False, accel_limit: float = 5.0, duration_s: float = 170.0,
        phys_dt: float = 0.01, seed: int = 0, drag_ff: float = 0.0,
        fly_on_estimate: bool = False, lead_s: float = 0.0,
        model_zeta: float | None = None) -> dict[str, float]:
    """One flight of the paper scenario; returns the metrics (+ 'rho', 'wall_s')."""
    cfg = load_config(PAPER_FIVE)
    if law_input == "model":
        # What tuning.gains_for_config gives a law on the model: L = τ = 0, MODEL_PROFILE.
        prof = (MODEL_PROFILE if model_zeta is None
                else dataclasses.replace(MODEL_PROFILE, damping_ratio=model_zeta))
        gains = flight_gains(period_s, 0.0, 0.0, accel_limit_mps2=accel_limit, profile=prof)
    else:
        gains = flight_gains(period_s, latency_s, lag_s, accel_limit_mps2=accel_limit)
    law = cfg.law(gains=gains)
    kp, kv = follower_loop_gains(gains)
    settings = LoopSettings(period_s=period_s, predict=True, setpoint_form=form,  # type: ignore[arg-type]
                            accel_limit_mps2=accel_limit, law_input=law_input,  # type: ignore[arg-type]
                            integral_gain_s3=kp / 2.0 if integral else 0.0,
                            drag_ff_per_s=drag_ff, setpoint_lead_s=lead_s)
    ctl = FormationController(law, leader_start_m=cfg.leader_start_m, settings=settings,
                              seed=seed)
    model = (models.calibrated_model(autopilot) if model_kind == "calibrated"
             else models.ideal_model(tau_s=lag_s, max_accel_mps2=accel_limit))
    n = law.n
    rng = np.random.default_rng(seed)
    if noise:
        noises = [physics.NoiseModel.px4_sih(seed=i) if autopilot == "px4"
                  else physics.NoiseModel.ardupilot_sitl(seed=i) for i in range(n)]
    else:
        noises = [physics.NoiseModel.none()] * n
    # One environment per vehicle: with fly_on_estimate the autopilot's loops see its own
    # estimate (truth + the slow part of its error), as a real autopilot does.
    envs = [physics.Environment(ground_down_m=100.0,
                                estimator_error=noises[i].estimator_error
                                if fly_on_estimate and noise else None) for i in range(n)]
    states = [physics.initial_state(enu_to_ned(cfg.starts_m[i]), (0.0, 0.0, 0.0),
                                    on_ground=False, model=model, env=envs[i])
              for i in range(n)]
    tick_every = round(period_s / phys_dt)
    # Telemetry is kept at every physics step so the age at use is exactly ``latency_s``
    # (rounded to the physics step), whatever the loop period.
    lag_steps = round(latency_s / phys_dt)
    hist: deque = deque(maxlen=lag_steps + 1)
    cmds = [physics.Command("accel", acc_ned_mps2=(0.0, 0.0, 0.0))] * n
    times, pos_rec, vel_rec, acc_rec, lead_rec, lc_rec = [], [], [], [], [], []
    slots_final = law.target_m + law.offsets_m
    settled_since = None
    wall0 = time.perf_counter()
    steps = math.ceil(duration_s / phys_dt)
    for k in range(steps):
        t = k * phys_dt
        est = [physics.estimate(s, noises[i], rng) for i, s in enumerate(states)]
        hist.append((t, ned_to_enu(np.array([e[0] for e in est])),
                     ned_to_enu(np.array([e[1] for e in est]))))
        if k % tick_every == 0:
            _, p, v = hist[-1]
            t_s, p_s, v_s = hist[0]
            sp = ctl.tick(t, p_s, v_s, np.full(n, t - t_s), np.ones(n, dtype=bool))
            a_ned = enu_to_ned(sp.accel_mps2)
            v_ned = None if sp.vel_mps is None else enu_to_ned(sp.vel_mps)
            p_ned = None if sp.pos_m is None else enu_to_ned(sp.pos_m)
            cmds = [physics.Command(form, acc_ned_mps2=tuple(a_ned[i]),
                                    vel_ned_mps=None if v_ned is None else tuple(v_ned[i]),
                                    pos_ned_m=None if p_ned is None else tuple(p_ned[i]))
                    for i in range(n)]
            times.append(t)
            pos_rec.append(p)
            vel_rec.append(v)
            acc_rec.append(sp.accel_mps2)
            lead_rec.append(sp.leader_pos_m)
            lc_rec.append(sp.loop_closure_active)
            if not np.isfinite(p).all() or np.abs(p).max() > 1e4:
                break
            d_lead = float(np.linalg.norm(sp.leader_pos_m - law.target_m))
            d_slot = float(np.linalg.norm(p - slots_final, axis=1).max())
            if d_lead <= 0.1 and d_slot <= 0.1:
                settled_since = t if settled_since is None else settled_since
                if t - settled_since >= 5.0:
                    break
            else:
                settled_since = None
        states = [physics.step(s, cmds[i], phys_dt, model, envs[i])
                  for i, s in enumerate(states)]
    wall = time.perf_counter() - wall0
    traj = Trajectory(times_s=np.array(times), positions_m=np.array(pos_rec),
                      leader_pos_m=np.array(lead_rec), velocities_mps=np.array(vel_rec),
                      accels_mps2=np.array(acc_rec), loop_closure=np.array(lc_rec))
    m = compute_metrics(traj, offsets_m=np.array(law.offsets_m), target_m=np.array(law.target_m),
                        obstacle_centers_m=np.array(law.obstacles.centers_m),
                        obstacle_radii_m=np.array(law.obstacles.radii_m),
                        influence_m=float(law.gains.d_o),
                        collision_distance_m=cfg.limits.collision_distance_m)
    out = {k: m.get(k) for k in METRICS}
    lags = (model.delay_s, model.tau_s) if model_kind == "calibrated" else (lag_s,)
    out["rho_model_lag"] = spectral_radius_kpkv(kp, kv, period_s, latency_s, lags)
    out["wall_s"] = wall
    out["flown_s"] = times[-1] if times else 0.0
    return out


def stability_table() -> None:
    """ρ of the paper and flight gains, and the stable k_v bound, over T, L, τ."""
    from gcs_formation.control import PAPER_GAINS
    from gcs_formation.control.tuning import max_stable_kv, spectral_radius

    kp, kv = follower_loop_gains(PAPER_GAINS)
    print(f"paper gains, linear zone: k_p = {kp:.1f} s^-2, k_v = {kv:.1f} s^-1\n")
    print("| T (s) | L (s) | lag (s) | rho paper (predict) | rho paper (no predict) | "
          "k_v max (predict) | k_v max (no predict) | flight k_p | flight k_v | "
          "rho flight (predict) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for T, L, lag in [(0.001, 0.0, 0.05), (0.01, 0.01, 0.05), (0.02, 0.0, 0.05),
                      (0.02, 0.02, 0.05), (0.02, 0.05, 0.05), (0.04, 0.05, 0.05),
                      (0.02, 0.02, (0.1, 0.15)), (0.02, 0.02, (0.05, 0.1))]:
        g = flight_gains(T, L, lag)
        fkp, fkv = follower_loop_gains(g)
        print(f"| {T:g} | {L:g} | {lag} | {spectral_radius(PAPER_GAINS, T, L, lag):.4g} | "
              f"{spectral_radius(PAPER_GAINS, T, L, lag, predict=False):.4g} | "
              f"{max_stable_kv(T, L, lag):.1f} | {max_stable_kv(T, L, lag, predict=False):.1f}"
              f" | {fkp:.2f} | {fkv:.2f} | {spectral_radius(g, T, L, lag):.4f} |")
    g = flight_gains(0.02, 0.02, 0.05)
    print("\nflight_gains(0.02, 0.02, 0.05):")
    for name in ("alpha", "gamma", "a", "sal_delta", "k1", "alpha2", "k2", "alpha3", "k3",
                 "k4", "alpha5", "d_bmin"):
        print(f"  {name} = {getattr(g, name):.6g}")


def repulsion_table() -> None:
    """Offline simulator (ideal plant, lag 0.05 s, cap 5, T = L = 0.02 s): k2 vs separation."""
    from gcs_formation.simulate.engine import run_simulation

    cfg = load_config(PAPER_FIVE)
    ctl = dataclasses.replace(cfg.control, loop_period_s=0.02, latency_s=0.02,
                              plant_lag_s=0.05)
    cfg = dataclasses.replace(cfg, control=ctl,
                              limits=dataclasses.replace(cfg.limits, accel_mps2=5.0))
    base = flight_gains(0.02, 0.02, 0.05)
    kp = follower_loop_gains(base)[0]
    print("| k2·α3 / k_p | k2 | min separation (m) | post-avoidance error (m) | "
          "clearance (m) | peak |u| after 1 s |")
    print("|---|---|---|---|---|---|")
    for ratio in (0.16, 0.5, 1.0, 2.0):
        g = dataclasses.replace(base, k2=ratio * kp / base.alpha3)
        m = run_simulation(cfg, gains=g, duration_s=170).metrics()
        print(f"| {ratio:g} | {g.k2:.3g} | {m['min_separation_m']:.4f} | "
              f"{m['post_avoidance_error_mean_m']:.4f} | {m['min_obstacle_clearance_m']:.3f} "
              f"| {m['peak_accel_after_1s_mps2']:.2f} |", flush=True)


def offline_table() -> None:
    """The offline simulator (run_simulation) flying the chosen profiles: the sim/demo gap."""
    from gcs_formation.control.tuning import gains_for_config, loop_settings
    from gcs_formation.simulate.engine import SampledLoop, run_simulation

    cfg = load_config(PAPER_FIVE)
    ctl = dataclasses.replace(cfg.control, loop_period_s=0.02, latency_s=0.02,
                              plant_lag_s=0.05, gain_profile="flight")
    cfg = dataclasses.replace(cfg, control=ctl,
                              limits=dataclasses.replace(cfg.limits, accel_mps2=5.0))
    print("| autopilot | " + " | ".join(METRICS) + " |")
    print("|" + "---|" * (len(METRICS) + 1))
    for pilot in ("px4", "ardupilot"):
        st = loop_settings(cfg, pilot)

        def factory(law, *, leader_start_m, settings, seed, st=st):
            return FormationController(law, leader_start_m=leader_start_m, settings=st,
                                       seed=seed)

        loop = SampledLoop(period_s=0.02, latency_s=0.02, predict=True,
                           setpoint_form=st.setpoint_form)
        res = run_simulation(cfg, loop=loop, controller_factory=factory, duration_s=170,
                             gains=gains_for_config(cfg, st))
        m = res.metrics()
        print(f"| {pilot} | " + " | ".join(_fmt(m.get(k)) for k in METRICS) + " |",
              flush=True)


def _fmt(v: object) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", choices=["px4", "ardupilot", "both"], default="both")
    ap.add_argument("--model", choices=["calibrated", "ideal"], default="calibrated")
    ap.add_argument("--only", action="append", help="case name(s) to run", default=None)
    ap.add_argument("--period", type=float, default=0.02)
    ap.add_argument("--latency", type=float, default=0.02)
    ap.add_argument("--lag", type=float, default=0.05, help="plant lag the gains assume (s)")
    ap.add_argument("--noise", action="store_true", help="the emulator's estimate noise")
    ap.add_argument("--fly-on-estimate", action="store_true",
                    help="with --noise: the autopilot's loops use its estimate, not the truth")
    ap.add_argument("--profiles", action="store_true",
                    help="run the chosen per-autopilot profiles (LOOP_PROFILES) only")
    ap.add_argument("--zeta", type=float, default=None,
                    help="damping ratio of the law-on-model profile (default MODEL_PROFILE's)")
    ap.add_argument("--stability", action="store_true",
                    help="print the spectral-radius / gain table and exit")
    ap.add_argument("--repulsion", action="store_true",
                    help="offline-simulator sweep of the repulsion weight k2, then exit")
    ap.add_argument("--offline", action="store_true",
                    help="the offline simulator flying the chosen profiles, then exit")
    args = ap.parse_args(argv)
    if args.stability:
        stability_table()
        return 0
    if args.repulsion:
        repulsion_table()
        return 0
    if args.offline:
        offline_table()
        return 0
    pilots = ["px4", "ardupilot"] if args.autopilot == "both" else [args.autopilot]
    cols = ["autopilot", "case", *METRICS, "rho_model_lag", "flown_s", "wall_s"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for pilot in pilots:
        cases = CASES
        if args.profiles:
            p = LOOP_PROFILES[pilot]
            cases = [(f"profile:{pilot}", p["setpoint_form"], p["law_input"],
                      p["integral"])]
        for name, form, law_input, integral in cases:
            if args.only and name not in args.only:
                continue
            drag = (LOOP_PROFILES[pilot].get("drag_ff_per_s", 0.0) if args.profiles
                    else (1.0 if pilot == "px4" else 0.3) if "dragff" in name else 0.0)
            r = fly(pilot, form, law_input, integral, period_s=args.period,
                    latency_s=args.latency, lag_s=args.lag, model_kind=args.model,
                    noise=args.noise, drag_ff=drag, fly_on_estimate=args.fly_on_estimate,
                    model_zeta=args.zeta)
            print("| " + " | ".join([pilot, name, *(_fmt(r[k]) for k in cols[2:])]) + " |",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Derive the safety filter's tracking budget per autopilot from the offline plant models.

    python3 benchmarks/barrier_budget.py [--autopilot px4,ardupilot]

The filter (gcs_formation/control/barrier.py) keeps the *models* the vehicles track apart; a
true vehicle that tracks its model with a lag stops past the model's stopping point. This
flies one vehicle's plant model (gcs_formation/simulate/plant.py: PX4's cascade and drag,
ArduPilot's jerk-limited kinematic target) on the station's setpoints (position + velocity +
acceleration at 50 Hz from an ideal model, PX4 with its 1 /s drag feed-forward): the model
accelerates to a speed v, cruises, then brakes to rest at the filter's braking acceleration
(``brake_mps2`` of the profile), and the vehicle's overshoot past the model's stop is
recorded; and the same after a step to the profile's cap from rest with no cruise (the worst
the law asks: ArduPilot's jerk-limited target overshoots it by up to 1.16 m at 1.5 m/s). The
budget is the envelope overshoot <= e + tau * v over the speeds flown (both cases), with
tau the smallest reaction time that leaves e at most ``E_CAP_M`` (what the filter adds to
the collision distance per vehicle), and prints the numbers ``tuning.LOOP_PROFILES`` carries
(``tracking_margin_m``, ``reaction_s``).

``--speed``: the same plant models on a model that accelerates at the profile's cap to a
speed v and holds it: the vehicle's peak speed over v (its overshoot), the envelope
peak <= (1 + ratio)·v + offset that ``LOOP_PROFILES[...]["speed_overshoot"]`` carries, and the
peak when the model is held to ``tuning.command_speed`` of a 5 m/s limit.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gcs_formation.control.tuning import LOOP_PROFILES, command_speed
from gcs_formation.simulate.plant import PLANTS, Plant

DT, PERIOD = 0.002, 0.02
SPEEDS_MPS = (0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 5.0)
#: Largest per-vehicle static budget accepted when fitting tau (m).
E_CAP_M = 0.05


def overshoot(autopilot: str, speed: float, brake: float, ramp_mps2: float = 1.0,
              cruise_s: float = 5.0) -> float:
    """Overshoot (m) past the model's stop of one vehicle braking from ``speed`` (the model
    reaches it at ``ramp_mps2`` and cruises ``cruise_s`` before it brakes)."""
    drag_ff = float(LOOP_PROFILES[autopilot].get("drag_ff_per_s", 0.0))
    t_acc = speed / ramp_mps2
    t_brake = t_acc + cruise_s
    t_end = t_brake + speed / brake + 6.0
    every = round(PERIOD / DT)
    p = Plant(PLANTS[autopilot], n=1, dt=DT, lag_s=0.05, accel_limit_mps2=None)
    x, v = np.zeros((1, 3)), np.zeros((1, 3))
    mx, mv = np.zeros((1, 3)), np.zeros((1, 3))
    peak = -np.inf
    sp = None
    for k in range(int(t_end / DT)):
        t = k * DT
        if k % every == 0:
            a = (ramp_mps2 if t < t_acc - 1e-9 else 0.0 if t < t_brake - 1e-9
                 else -brake if mv[0, 0] > 1e-9 else 0.0)
            ua = np.array([[a, 0.0, 0.0]])
            # Never past rest within the tick (the filter's brake lands on zero).
            if a < 0:
                ua[0, 0] = -min(brake, mv[0, 0] / PERIOD)
            sp = (ua + drag_ff * mv, mv.copy(), mx.copy())
            mx = mx + mv * PERIOD + 0.5 * ua * PERIOD * PERIOD
            mv = mv + ua * PERIOD
        assert sp is not None
        p.step(p.cap(p.command(sp[0], v, x, sp[1], sp[2])), x, v)
        if t >= t_brake:
            peak = max(peak, float(x[0, 0]))
    return peak - float(mx[0, 0])


#: The model's acceleration when it speeds up (the profile's cap: the demo's 5 m/s² file cap
#: for PX4, 90 % of WPNAV_ACCEL for ArduPilot).
SPEED_ACCEL_MPS2 = {"px4": 5.0, "ardupilot": 2.25}


def peak_speed(autopilot: str, v_model: float, accel: float) -> float:
    """Peak true speed (m/s) of a vehicle whose model accelerates at ``accel`` to
    ``v_model`` and holds it."""
    drag_ff = float(LOOP_PROFILES[autopilot].get("drag_ff_per_s", 0.0))
    p = Plant(PLANTS[autopilot], n=1, dt=DT, lag_s=0.05, accel_limit_mps2=None)
    x, v = np.zeros((1, 3)), np.zeros((1, 3))
    mx, mv = np.zeros((1, 3)), np.zeros((1, 3))
    every = round(PERIOD / DT)
    peak = 0.0
    sp = None
    for k in range(int((v_model / accel + 8.0) / DT)):
        if k % every == 0:
            ua = np.array([[min(accel, (v_model - mv[0, 0]) / PERIOD), 0.0, 0.0]])
            sp = (ua + drag_ff * mv, mv.copy(), mx.copy())
            mx = mx + mv * PERIOD + 0.5 * ua * PERIOD * PERIOD
            mv = mv + ua * PERIOD
        assert sp is not None
        p.step(p.cap(p.command(sp[0], v, x, sp[1], sp[2])), x, v)
        peak = max(peak, float(np.linalg.norm(v)))
    return peak


def speed_report(autopilot: str) -> None:
    accel = SPEED_ACCEL_MPS2[autopilot]
    peaks = {vm: peak_speed(autopilot, vm, accel) for vm in (1.0, 2.0, 3.0, 5.0, 8.0)}
    row = ", ".join(f"{vm:g}: {pk:.3f}" for vm, pk in peaks.items())
    ratio, offset = LOOP_PROFILES[autopilot]["speed_overshoot"]
    covered = all(pk <= (1 + ratio) * vm + offset + 1e-9 for vm, pk in peaks.items())
    cmd = command_speed(5.0, [autopilot])
    assert cmd is not None
    print(f"{autopilot}: model at {accel:g} m/s^2 to v, peak true speed {row}; envelope "
          f"(1 + {ratio:g}) v + {offset:g} {'covers' if covered else 'DOES NOT cover'} it; "
          f"limit 5 m/s -> command {cmd:.3f} m/s -> peak {peak_speed(autopilot, cmd, accel):.3f}")


def fit(values: dict[float, float]) -> tuple[float, float]:
    """(e, tau): the smallest tau (0.01 s grid) with e = max(overshoot - tau v) <= E_CAP_M."""
    for tau in np.arange(0.0, 1.0, 0.01):
        e = max(o - tau * v for v, o in values.items())
        if e <= E_CAP_M:
            return max(0.0, float(e)), float(tau)
    raise SystemExit("no reaction time under 1 s covers the overshoot")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--autopilot", default="px4,ardupilot")
    ap.add_argument("--speed", action="store_true", help="the speed overshoot instead")
    args = ap.parse_args(argv)
    for autopilot in args.autopilot.split(","):
        if args.speed:
            speed_report(autopilot)
            continue
        brake = float(LOOP_PROFILES[autopilot]["brake_mps2"])
        values = {s: overshoot(autopilot, s, brake) for s in SPEEDS_MPS}
        e, tau = fit(values)
        row = ", ".join(f"{s:g} m/s: {o:.3f}" for s, o in values.items())
        print(f"{autopilot}: brake {brake:g} m/s^2; overshoot past the model's stop {row}")
        print(f"  after a gentle ramp: tracking_margin_m {e:.3f}, reaction_s {tau:.2f}")
        # The worst the law asks: a step to the cap from rest, then the brake at once.
        cap = SPEED_ACCEL_MPS2[autopilot]
        step = {s: overshoot(autopilot, s, brake, ramp_mps2=cap, cruise_s=0.0)
                for s in SPEEDS_MPS if s <= 3.0}
        e2, tau2 = fit(step)
        row = ", ".join(f"{s:g} m/s: {o:.3f}" for s, o in step.items())
        print(f"  after a step to the cap ({cap:g} m/s^2), no cruise: {row}")
        print(f"  budget: tracking_margin_m {max(e, e2):.3f}, reaction_s {max(tau, tau2):.2f} "
              f"(profile: {LOOP_PROFILES[autopilot].get('tracking_margin_m')}, "
              f"{LOOP_PROFILES[autopilot].get('reaction_s')})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

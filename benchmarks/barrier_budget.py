"""Derive the safety filter's tracking budget per autopilot from the offline plant models.

    python3 benchmarks/barrier_budget.py [--autopilot px4,ardupilot]

The filter (gcs_formation/control/barrier.py) keeps the *models* the vehicles track apart; a
true vehicle that tracks its model with a lag stops past the model's stopping point. This
flies one vehicle's plant model (gcs_formation/simulate/plant.py: PX4's cascade and drag,
ArduPilot's jerk-limited kinematic target) on the station's setpoints (position + velocity +
acceleration at 50 Hz from an ideal model, PX4 with its 1 /s drag feed-forward): the model
accelerates to a speed v, cruises, then brakes to rest at the filter's braking acceleration
(``brake_mps2`` of the profile), and the vehicle's overshoot past the model's stop is
recorded. The budget is the envelope overshoot <= e + tau * v over the speeds flown, with
tau the smallest reaction time that leaves e at most ``E_CAP_M`` (what the filter adds to
the collision distance per vehicle), and prints the numbers ``tuning.LOOP_PROFILES`` carries
(``tracking_margin_m``, ``reaction_s``). ``tests/test_barrier_closed_loop.py`` checks that the
profile's budget still covers what this measures.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gcs_formation.control.tuning import LOOP_PROFILES
from gcs_formation.simulate.plant import PLANTS, Plant

DT, PERIOD = 0.002, 0.02
SPEEDS_MPS = (0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 5.0)
#: Largest per-vehicle static budget accepted when fitting tau (m).
E_CAP_M = 0.05


def overshoot(autopilot: str, speed: float, brake: float, ramp_mps2: float = 1.0) -> float:
    """Overshoot (m) past the model's stop of one vehicle braking from ``speed``."""
    drag_ff = float(LOOP_PROFILES[autopilot].get("drag_ff_per_s", 0.0))
    t_acc = speed / ramp_mps2
    t_brake = t_acc + 5.0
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
    args = ap.parse_args(argv)
    for autopilot in args.autopilot.split(","):
        brake = float(LOOP_PROFILES[autopilot]["brake_mps2"])
        values = {s: overshoot(autopilot, s, brake) for s in SPEEDS_MPS}
        e, tau = fit(values)
        row = ", ".join(f"{s:g} m/s: {o:.3f}" for s, o in values.items())
        print(f"{autopilot}: brake {brake:g} m/s^2; overshoot past the model's stop {row}")
        print(f"  budget: tracking_margin_m {e:.3f}, reaction_s {tau:.2f} "
              f"(profile: {LOOP_PROFILES[autopilot].get('tracking_margin_m')}, "
              f"{LOOP_PROFILES[autopilot].get('reaction_s')})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Time one control step (FormationLaw.leader + FormationLaw.vehicles) for 5, 100, 1,000 vehicles.

Run: ``python3 benchmarks/bench_control.py [--repeat N] [--variant improved|paper] [--no-filter]``.
With the improved variant the step includes the safety filter (control/barrier.py, PX4's
budget, collision distance 0.2 m, cap 5 m/s², 50 Hz), timed on its own too: the lattice's
noise puts some pairs inside the filter's 0.3 m, so its solver runs (a worst case, not a
cruise).
Prints a table (median and 90th percentile per step, in ms). Target (issue 2): <= 2 ms for
1,000 vehicles. The fleet is a cubic lattice at 0.6 m spacing with 0.1 m position noise, so
some pairs are inside the improved 0.5 m repulsion range; the paper's six obstacles, a ring
topology and the leader reference linked to all.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from gcs_formation.control import (
    PAPER_GAINS,
    FormationLaw,
    Obstacles,
    Switches,
    adjacency,
    pinning,
)
from gcs_formation.control.barrier import BarrierSettings, safety_filter
from gcs_formation.control.tuning import LOOP_PROFILES

OBSTACLES = Obstacles(
    centers_m=np.array([[2, 2, 4], [4.5, 4.5, 2], [7, 7.5, 6], [10, 10, 11.5], [13, 13.5, 12.5],
                        [17, 15, 17]], float),
    radii_m=np.zeros(6))


def fleet(n: int, spacing_m: float = 0.6) -> np.ndarray:
    side = int(np.ceil(n ** (1 / 3)))
    grid = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    return grid[:n] * spacing_m


PX4 = LOOP_PROFILES["px4"]
FILTER = BarrierSettings(collision_distance_m=0.2, obstacle_margin_m=0.2,
                         brake_mps2=PX4["brake_mps2"], tracking_margin_m=PX4["tracking_margin_m"],
                         reaction_s=PX4["reaction_s"])


def bench(n: int, variant: str, repeat: int, use_filter: bool
          ) -> tuple[float, float, int, float, float, int]:
    names = [f"v{i}" for i in range(n)]
    offsets = fleet(n)
    law = FormationLaw(gains=PAPER_GAINS, switches=Switches.for_variant(variant),  # type: ignore[arg-type]
                       offsets_m=offsets, adjacency=adjacency(names, "ring"),
                       pinning=pinning(names), obstacles=OBSTACLES,
                       target_m=np.array([19.0, 19, 19]))
    rng = np.random.default_rng(0)
    x_d = np.array([3.0, 3.0, 3.0])
    v_d = np.array([0.4, 0.4, 0.4])
    x = x_d + offsets + rng.normal(scale=0.1, size=(n, 3))
    v = v_d + rng.normal(scale=0.05, size=(n, 3))
    d = np.linalg.norm(x[:, None] - x[None], axis=2) if n <= 1000 else None
    pairs = int(((d < law.d_safe_m).sum() - n) // 2) if d is not None else -1
    times, ftimes = [], []
    cap = np.full(n, 5.0)
    constraints = 0
    for k in range(repeat + 20):
        t0 = time.perf_counter()
        out = law.leader(x_d, v_d, rng)
        u = law.vehicles(x, v, x_d, v_d, out.accel_mps2, accel_limit_mps2=5.0)
        t1 = time.perf_counter()
        if use_filter:
            res = safety_filter(u, x, v, settings=FILTER, period_s=0.02, obstacles=OBSTACLES,
                                cap_mps2=cap)
            u = res.accel_mps2
            constraints = res.report.constraints
        t2 = time.perf_counter()
        if k >= 20:                       # warm-up: caches, lazy imports
            times.append(t2 - t0)
            ftimes.append(t2 - t1)
    assert np.isfinite(u).all()
    return (float(np.median(times) * 1e3), float(np.percentile(times, 90) * 1e3), pairs,
            float(np.median(ftimes) * 1e3), float(np.percentile(ftimes, 99) * 1e3), constraints)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=300)
    ap.add_argument("--variant", default="improved", choices=["improved", "paper"])
    ap.add_argument("--no-filter", action="store_true", help="leave the safety filter out")
    args = ap.parse_args()
    use_filter = args.variant == "improved" and not args.no_filter
    print(f"control step = leader + vehicles{' + safety filter' if use_filter else ''}, "
          f"variant {args.variant}, {args.repeat} repeats")
    print(f"{'vehicles':>8}  {'pairs<d_safe':>12}  {'median ms':>9}  {'p90 ms':>7}"
          + (f"  {'filter rows':>11}  {'filter median ms':>16}  {'filter p99 ms':>13}"
             if use_filter else ""))
    for n in (5, 100, 200, 1000):
        med, p90, pairs, fmed, fp99, rows = bench(n, args.variant, args.repeat, use_filter)
        print(f"{n:>8}  {pairs:>12}  {med:>9.3f}  {p90:>7.3f}"
              + (f"  {rows:>11}  {fmed:>16.3f}  {fp99:>13.3f}" if use_filter else ""))


if __name__ == "__main__":
    main()

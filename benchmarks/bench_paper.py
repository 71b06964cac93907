"""Time the paper scenario at dt = 1 ms (target: <= 30 s) and one control step for 5, 100 and
1,000 vehicles (target for 1,000: <= 2 ms); print a table.

    python3 benchmarks/bench_paper.py [--skip-scenario] [--variant paper|improved|both]

Wall time depends on what else the machine runs; CPU time (process_time) is shown beside it.
Not a test: nothing here asserts a speed.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcs_formation.config import load_config  # noqa: E402
from gcs_formation.control import FormationLaw, Obstacles  # noqa: E402
from gcs_formation.control import topology as topo  # noqa: E402
from gcs_formation.simulate import run_simulation  # noqa: E402

PAPER = ROOT / "vehicles" / "paper-five.yaml"


def bench_scenario(variant: str) -> tuple[str, float, float, str]:
    config = load_config(PAPER)
    w0, c0 = time.perf_counter(), time.process_time()
    result = run_simulation(config, variant=variant, dt_s=0.001)  # type: ignore[arg-type]
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    m = result.metrics()
    note = (f"{result.steps} steps, {result.simulated_s:.1f} s flown, "
            f"arrival {m['arrival_time_s']} s, {1e6 * wall / result.steps:.0f} us/step")
    return f"paper scenario, {variant}, dt = 1 ms", wall, cpu, note


def bench_step(n: int, repeats: int) -> tuple[str, float, float, str]:
    config = load_config(PAPER)
    rng = np.random.default_rng(0)
    side = int(np.ceil(n ** (1 / 3)))
    grid = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    offsets = grid[:n].astype(float) * 0.8
    names = [f"v{i}" for i in range(n)]
    law = FormationLaw(gains=config.gains, switches=config.switches, offsets_m=offsets,
                       adjacency=topo.adjacency(names, "ring"), pinning=np.ones(n),
                       obstacles=Obstacles(centers_m=config.obstacles.centers_m,
                                           radii_m=config.obstacles.radii_m),
                       target_m=config.leader_target_m)
    x = offsets + rng.normal(0, 0.01, offsets.shape) + 3.0
    v = rng.normal(0, 0.1, offsets.shape)
    xd, vd = np.full(3, 3.0), np.full(3, 0.2)
    law.vehicles(x, v, xd, vd, np.zeros(3))
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(repeats):
        out = law.leader(xd, vd, rng)
        law.vehicles(x, v, xd, vd, out.accel_mps2)
    wall = (time.perf_counter() - w0) / repeats
    cpu = (time.process_time() - c0) / repeats
    return f"control step (leader + vehicles), n = {n}", wall, cpu, f"mean of {repeats}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-scenario", action="store_true")
    parser.add_argument("--variant", choices=("paper", "improved", "both"), default="both")
    args = parser.parse_args()
    rows = [bench_step(5, 2000), bench_step(100, 500), bench_step(1000, 100)]
    if not args.skip_scenario:
        variants = ("paper", "improved") if args.variant == "both" else (args.variant,)
        rows += [bench_scenario(v) for v in variants]
    width = max(len(r[0]) for r in rows)
    print(f"{'what':<{width}}  {'wall':>10}  {'cpu':>10}  target   note")
    for what, wall, cpu, note in rows:
        unit, scale = ("ms", 1e3) if wall < 1.0 else ("s", 1.0)
        target = "<= 2 ms" if "1000" in what else ("<= 30 s" if "scenario" in what else "")
        print(f"{what:<{width}}  {wall * scale:8.3f} {unit:<2}  {cpu * scale:8.3f} {unit:<2}"
              f"  {target:<7}  {note}")


if __name__ == "__main__":
    main()

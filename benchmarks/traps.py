"""Trap families and random dense fields flown by the station's loop offline.

    python3 benchmarks/traps.py [--families cup,wall,u_corridor,concave_cluster,enclosed]
                                [--random 100] [--modes escape,loop-closure] [--jobs 2]
                                [--json OUT]

Every scene of ``gcs_formation.simulate.traps`` is flown with ``station_run(config, "px4")``
(the station's exact loop settings and gains, PX4's plant model, 50 Hz, plant step 10 ms)
twice: with the
improved variant as shipped (``escape``: stall detection + navigation function) and with the
escape switched off (the paper's loop closure alone). Prints per family the arrival rate, the
mean arrival time, collisions, the closest approach to an obstacle and whether an
unreachable target was reported; then the random fields' totals.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gcs_formation.config import parse_config
from gcs_formation.simulate import station_run
from gcs_formation.simulate.traps import FAMILIES, scene

#: Simulated seconds per flight: trap families (leader at 1 m/s) arrive in under 60 s with the
#: escape; random fields (Table 1's 0.2 m/s) in about 120 s.
DURATION_S = {"random_field": 300.0}
DEFAULT_DURATION_S = 200.0


def fly(job: tuple[str, dict[str, Any], str]) -> dict[str, Any]:
    family, params, mode = job
    raw = scene(family, **params)
    if mode == "loop-closure":
        raw["switches"] = {"escape": False}
    cfg = parse_config(raw, source=f"<{family} {params}>")
    t0 = time.perf_counter()
    r = station_run(cfg, "px4", dt_s=0.01, record_every=4,
                    duration_s=DURATION_S.get(family, DEFAULT_DURATION_S))
    rep = r.report()
    clearance = rep.get("min_obstacle_clearance_m")
    return {
        "family": family, "params": params, "mode": mode, "name": raw["name"],
        "arrived": rep.get("arrival_time_s") is not None,
        "arrival_time_s": rep.get("arrival_time_s"),
        "collisions": rep.get("collisions"),
        "min_separation_m": rep.get("min_separation_m"),
        "min_obstacle_clearance_m": clearance,
        "inside_obstacle": clearance is not None and clearance < 0,
        "post_avoidance_error_mean_m": rep.get("post_avoidance_error_mean_m"),
        "unreachable_reported": r.escape_mode == "unreachable",
        "escape_events": [e["kind"] for e in r.escape_events],
        "wall_s": time.perf_counter() - t0,
    }


def _fmt(x: Any, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--families", default=",".join(FAMILIES))
    p.add_argument("--random", type=int, default=100, metavar="N",
                   help="random dense fields (seeds 0..N-1), flown with the escape on")
    p.add_argument("--modes", default="escape,loop-closure")
    p.add_argument("--random-damping", type=float, default=50.0, metavar="A5",
                   help="the random fields' leader damping alpha5 (default 50, Table 1: "
                        "0.2 m/s; 10: 1 m/s)")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--json", metavar="OUT")
    args = p.parse_args(argv)
    families = [f for f in args.families.split(",") if f]
    modes = [m for m in args.modes.split(",") if m]
    for f in families:
        if f not in FAMILIES:
            p.error(f"--families: unknown family {f!r} (expected {', '.join(FAMILIES)})")
    jobs = [(f, prm, m) for f in families for prm in FAMILIES[f] for m in modes]
    jobs += [("random_field", {"seed": s, "leader_damping_per_s": args.random_damping},
              "escape") for s in range(args.random)]
    print(f"traps: {len(jobs)} flights on {args.jobs} processes", file=sys.stderr, flush=True)
    results: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for k, res in enumerate(pool.map(fly, jobs), 1):
            results.append(res)
            print(f"  [{k}/{len(jobs)}] {res['name']:<22} {res['mode']:<12} "
                  f"{'arrived' if res['arrived'] else 'no arrival':<10} "
                  f"{'(unreachable reported)' if res['unreachable_reported'] else ''}",
                  file=sys.stderr, flush=True)
    print(f"traps: {time.perf_counter() - t0:.0f} s", file=sys.stderr)

    print("| family | scenes | mode | arrived | mean arrival (s) | collisions | min clearance (m) "
          "| unreachable reported |")
    print("|---|---|---|---|---|---|---|---|")
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["family"], r["mode"]), []).append(r)
    for (family, mode), rs in groups.items():
        arrived = [r for r in rs if r["arrived"]]
        times = [r["arrival_time_s"] for r in arrived]
        clear = [r["min_obstacle_clearance_m"] for r in rs
                 if r["min_obstacle_clearance_m"] is not None]
        print(f"| {family} | {len(rs)} | {mode} | {len(arrived)}/{len(rs)} | "
              f"{_fmt(sum(times) / len(times) if times else None, '.1f')} | "
              f"{sum(r['collisions'] or 0 for r in rs)} | {_fmt(min(clear) if clear else None)} "
              f"| {sum(r['unreachable_reported'] for r in rs)} |")
    rand = groups.get(("random_field", "escape"), [])
    if rand:
        errs = [r["post_avoidance_error_mean_m"] for r in rand
                if r["post_avoidance_error_mean_m"] is not None]
        print(f"\nrandom fields: {len(rand)}; arrived {sum(r['arrived'] for r in rand)}; "
              f"collisions {sum(r['collisions'] or 0 for r in rand)}; inside an obstacle "
              f"{sum(r['inside_obstacle'] for r in rand)}; post-avoidance error max "
              f"{_fmt(max(errs) if errs else None, '.4f')} m, mean "
              f"{_fmt(sum(errs) / len(errs) if errs else None, '.4f')} m")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())

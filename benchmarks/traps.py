"""Trap families, passages and random scenes flown by the station's loop offline.

    python3 benchmarks/traps.py [--families cup,wall,...,gate,corridor,slalom,starts]
                                [--random 100] [--seeds 0-99] [--plants px4,ardupilot]
                                [--modes escape,loop-closure] [--jobs 1] [--no-paper]
                                [--json OUT]

Every scene of ``gcs_formation.simulate.traps`` is flown with ``station_run(config, plant)``
(the station's exact loop settings and gains, that autopilot's plant model, 50 Hz, plant step
10 ms), improved variant. The local-minimum families (``FAMILIES``) are flown twice, with the
escape (``escape``) and without it (``loop-closure``, the paper's loop closure alone); the
passage families (``PASSAGE_FAMILIES``: gates and corridors narrower than the formation,
slaloms, off-slot starts), the random dense fields (``--random``, seeds 0..N-1, PX4 only, as
before) and the mixed random passage scenes (``--seeds``) with the improved variant as
shipped. Per family and plant it prints: the reference's and the whole formation's arrival
(every vehicle within 0.1 m of its final slot at the end), the largest post-avoidance error
(bar: <= 0.01 m), the vehicle pairs ever closer than ``limits.collision_distance_m``, the
recorded moments (every 20 ms) at which some vehicle was closer than the obstacle margin
(``limits.obstacle_margin_m`` if the file has it, else the collision distance) to an
obstacle's surface, and the closest approaches. ``--no-paper`` skips the paper variant's
reproduction (vehicles/paper-five.yaml, continuous loop, 1 ms), whose figures must not move.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcs_formation.config import load_config, parse_config  # noqa: E402
from gcs_formation.simulate import run_simulation, station_run  # noqa: E402
from gcs_formation.simulate.traps import FAMILIES, PASSAGE_FAMILIES, scene  # noqa: E402

#: Simulated seconds per flight: trap families (leader at 1 m/s) arrive in under 60 s with the
#: escape; random fields (Table 1's 0.2 m/s) in about 120 s.
DURATION_S = {"random_field": 300.0}
DEFAULT_DURATION_S = 200.0
#: Bars of issue 22's "done when".
POST_ERROR_BAR_M = 0.01


def close_pairs(x: np.ndarray, distance_m: float) -> tuple[int, float]:
    """(distinct pairs ever closer than ``distance_m``, min separation) over samples (T, n, 3)."""
    n = x.shape[1]
    if n < 2:
        return 0, float("inf")
    i, j = np.triu_indices(n, 1)
    d = np.linalg.norm(x[:, i] - x[:, j], axis=2)
    return int((d < distance_m).any(axis=0).sum()), float(d.min())


def margin_moments(x: np.ndarray, centers: np.ndarray, radii: np.ndarray, margin_m: float
                   ) -> tuple[int, float | None]:
    """(samples at which some vehicle is closer than ``margin_m`` to a surface, min clearance)."""
    if len(centers) == 0:
        return 0, None
    clear = np.empty(x.shape[:2])
    for k in range(0, len(x), 256):
        blk = x[k:k + 256]
        clear[k:k + 256] = (np.linalg.norm(blk[:, :, None] - centers[None, None], axis=3)
                            - radii).min(axis=2)
    return int((clear.min(axis=1) < margin_m).sum()), float(clear.min())


def fly(job: tuple[str, dict[str, Any], str, str]) -> dict[str, Any]:
    family, params, mode, plant = job
    raw = scene(family, **params)
    if mode == "loop-closure":
        # The paper's loop closure alone: no escape, no passage reshapes, no follower escape.
        raw["switches"] = {"escape": False, "passage": False, "follower_escape": False}
    cfg = parse_config(raw, source=f"<{family} {params}>")
    t0 = time.perf_counter()
    r = station_run(cfg, plant, dt_s=0.01, record_every=2,  # type: ignore[arg-type]
                    duration_s=DURATION_S.get(family, DEFAULT_DURATION_S))
    rep = r.report()
    cd = cfg.limits.collision_distance_m
    margin = getattr(cfg.limits, "obstacle_margin_m", None) or cd
    pairs, min_sep = close_pairs(r.positions_m, cd)
    moments, clearance = margin_moments(r.positions_m, r.obstacle_centers_m,
                                        r.obstacle_radii_m, margin)
    return {
        "family": family, "params": params, "mode": mode, "plant": plant, "name": raw["name"],
        "arrived": rep.get("arrival_time_s") is not None,
        "formation_arrived": rep.get("settled_time_s") is not None,
        "arrival_time_s": rep.get("arrival_time_s"),
        "collision_distance_m": cd, "obstacle_margin_m": margin,
        "close_pairs": pairs, "min_separation_m": min_sep,
        "margin_moments": moments, "min_obstacle_clearance_m": clearance,
        "inside_obstacle": clearance is not None and clearance < 0,
        "post_avoidance_error_mean_m": rep.get("post_avoidance_error_mean_m"),
        "final_error_max_m": rep.get("final_error_max_m"),
        "unreachable_reported": r.escape_mode == "unreachable",
        "escape_events": [e["kind"] for e in r.escape_events],
        "simulated_s": r.simulated_s, "wall_s": time.perf_counter() - t0,
    }


def paper_figures() -> dict[str, Any]:
    """The paper variant's reproduction (ERRATA.md §6): its figures must not move."""
    cfg = load_config(ROOT / "vehicles" / "paper-five.yaml")
    m = run_simulation(cfg, variant="paper", dt_s=0.001).metrics()
    return {k: m[k] for k in ("arrival_time_s", "min_separation_m", "max_deformation_m",
                              "min_obstacle_clearance_m", "post_avoidance_error_mean_m")}


def _fmt(x: Any, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def _seeds(text: str) -> list[int]:
    """``N``: seeds 0..N-1; otherwise a comma list of seeds and ranges ``A-B`` (inclusive)."""
    if text.isdigit():
        return list(range(int(text)))
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-", 1)
            out += range(int(a), int(b) + 1)
        elif part:
            out.append(int(part))
    return out


def jobs_for(args: argparse.Namespace, families: list[str], plants: list[str]
             ) -> list[tuple[str, dict[str, Any], str, str]]:
    modes = [m for m in args.modes.split(",") if m]
    jobs = []
    for plant in plants:
        jobs += [(f, prm, "escape", plant) for f in families if f in PASSAGE_FAMILIES
                 for prm in PASSAGE_FAMILIES[f]]
    for plant in plants:
        jobs += [(f, prm, m, plant) for f in families if f in FAMILIES for prm in FAMILIES[f]
                 for m in modes]
    for plant in plants:
        jobs += [("mixed", {"seed": s}, "escape", plant) for s in _seeds(args.seeds)]
    jobs += [("random_field", {"seed": s, "leader_damping_per_s": args.random_damping},
              "escape", "px4") for s in range(args.random)]
    return jobs


def table(results: list[dict[str, Any]]) -> None:
    print("| family | plant | mode | scenes | reference arrived | formation arrived | "
          "post-avoidance error max (m) | close pairs | min separation (m) | "
          "margin moments | min clearance (m) | mean arrival (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in results:
        family = r["family"]
        if family == "mixed":
            # mixed-<seed>-<family>-...: each drawn family on its own row.
            family = f"mixed {r['name'].split('-')[2]}"
        groups.setdefault((family, r["plant"], r["mode"]), []).append(r)
    for (family, plant, mode), rs in sorted(groups.items(), key=lambda g: (
            g[0][0].startswith("mixed"), g[0][1] != "px4", list(groups).index(g[0]))):
        times = [r["arrival_time_s"] for r in rs if r["arrived"]]
        errs = [r["post_avoidance_error_mean_m"] for r in rs]
        err = None if any(e is None for e in errs) else max(errs)
        clear = [r["min_obstacle_clearance_m"] for r in rs
                 if r["min_obstacle_clearance_m"] is not None]
        unreachable = sum(r["unreachable_reported"] for r in rs)
        print(f"| {family} | {plant} | {mode} | {len(rs)} | "
              f"{sum(r['arrived'] for r in rs)}/{len(rs)}"
              f"{f' ({unreachable} unreachable reported)' if unreachable else ''} | "
              f"{sum(r['formation_arrived'] for r in rs)}/{len(rs)} | "
              f"{_fmt(err, '.4f') if err is not None else 'n/a (' + str(errs.count(None)) + ')'}"
              f"{' ✗' if err is not None and err > POST_ERROR_BAR_M else ''} | "
              f"{sum(r['close_pairs'] for r in rs)} | "
              f"{_fmt(min(r['min_separation_m'] for r in rs), '.3f')} | "
              f"{sum(r['margin_moments'] for r in rs)} | {_fmt(min(clear) if clear else None)} | "
              f"{_fmt(sum(times) / len(times) if times else None, '.1f')} |")


def main(argv: list[str] | None = None) -> int:
    all_families = list(FAMILIES) + list(PASSAGE_FAMILIES)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--families", "--family", default=",".join(all_families))
    p.add_argument("--random", type=int, default=100, metavar="N",
                   help="random dense fields (seeds 0..N-1), PX4 (as before), escape on")
    p.add_argument("--seeds", default="100", metavar="N|A-B",
                   help="mixed random passage scenes: N (seeds 0..N-1; 0: none) or a list "
                        "of seeds and ranges A-B")
    p.add_argument("--plants", default="px4,ardupilot")
    p.add_argument("--modes", default="escape,loop-closure",
                   help="for the local-minimum families (FAMILIES) only")
    p.add_argument("--random-damping", type=float, default=50.0, metavar="A5",
                   help="the random fields' leader damping alpha5 (default 50, Table 1: "
                        "0.2 m/s; 10: 1 m/s)")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--no-paper", action="store_true")
    p.add_argument("--json", metavar="OUT", help="results, rewritten after every flight")
    p.add_argument("--table", metavar="JSON", help="print the table of an earlier --json run")
    args = p.parse_args(argv)
    if args.table:
        table(json.loads(Path(args.table).read_text(encoding="utf-8"))["flights"])
        return 0
    families = [f for f in args.families.split(",") if f]
    plants = [x for x in args.plants.split(",") if x]
    for f in families:
        if f not in all_families:
            p.error(f"--families: unknown family {f!r} (expected {', '.join(all_families)})")
    jobs = jobs_for(args, families, plants)
    print(f"traps: {len(jobs)} flights on {args.jobs} process(es)", file=sys.stderr, flush=True)
    results: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    pool = ProcessPoolExecutor(max_workers=args.jobs) if args.jobs > 1 else None
    try:
        flights = pool.map(fly, jobs) if pool is not None else map(fly, jobs)
        for k, res in enumerate(flights, 1):
            results.append(res)
            if args.json:
                Path(args.json).write_text(json.dumps({"flights": results, "paper": None})
                                           + "\n", encoding="utf-8")
            print(f"  [{k}/{len(jobs)}] {res['name']:<40} {res['plant']:<9} {res['mode']:<12} "
                  f"{'arrived' if res['formation_arrived'] else 'NOT ARRIVED':<11} "
                  f"err {_fmt(res['post_avoidance_error_mean_m'], '.4f')} pairs "
                  f"{res['close_pairs']} margin {res['margin_moments']} "
                  f"{res['wall_s']:.0f} s", file=sys.stderr, flush=True)
    finally:
        if pool is not None:
            pool.shutdown()
    print(f"traps: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    table(results)
    paper = None if args.no_paper else paper_figures()
    if paper is not None:
        print("\npaper variant (paper-five.yaml, continuous, 1 ms): " + ", ".join(
            f"{k} {_fmt(v, '.4f')}" for k, v in paper.items()))
    if args.json:
        Path(args.json).write_text(json.dumps({"flights": results, "paper": paper}, indent=1)
                                   + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())

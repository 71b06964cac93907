"""Offline vs MAVLink: re-fly a demo's flight offline and compare every report metric.

Why: the offline simulator is only a trustworthy stand-in for the MAVLink path if, run with
the station's exact loop (``station_run``: ``tuning.loop_settings(config, autopilot)``, the
flight gains, the autopilot's plant model) over the same formation time, it reports the same
metrics. ``python3 -m gcs_formation.simulate.compare DEMO_DIR`` reads what ``gcs-formation
demo`` wrote (``flight.yaml``, ``report.json``), flies the flight file offline for the flight's
``run.formation_time_s`` (no early stop, so both post-avoidance means run over the same window)
and prints, per metric, both values, the relative difference and whether they agree: within
``--rel`` (default 20 %) **or** within an absolute floor (mm-level errors are compared
absolutely: a 1 mm and a 2 mm mean differ by 100 % and are both "no error" at the scale of the
scenario). When the report carries the demo's ``truth_metrics`` (the emulator's true states
scored on the same ticks) a second table compares those with the offline run. Exit status 0 if
every MAVLink metric agrees, 1 otherwise, 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from gcs_formation.config import load_config
from gcs_formation.errors import GcsError
from gcs_formation.simulate.engine import station_run

__all__ = ["ABS_FLOORS", "METRICS", "compare_metrics", "format_table", "main"]

#: The report metrics compared (the keys both paths write).
METRICS = ("arrival_time_s", "settled_time_s", "post_avoidance_error_mean_m",
           "final_error_max_m", "max_deformation_m", "min_obstacle_clearance_m",
           "min_separation_m", "collisions", "peak_accel_mps2", "peak_accel_after_1s_mps2",
           "peak_speed_mps", "loop_closure_fraction")

#: Absolute agreement floors by metric: two values this close agree whatever their ratio.
#: Errors 5 mm (the scenario's formation tolerance is 0.01 m, its slots 0.1 m), times 0.5 s
#: (the settle checks run every 0.1 s and the flight's record is at ~50 Hz telemetry),
#: accelerations 0.1 m/s², speeds 0.05 m/s, fractions 0.01; collisions must be equal.
ABS_FLOORS: dict[str, float] = {
    "arrival_time_s": 0.5, "settled_time_s": 0.5, "post_avoidance_error_mean_m": 0.005,
    "final_error_max_m": 0.005, "max_deformation_m": 0.005, "min_obstacle_clearance_m": 0.005,
    "min_separation_m": 0.005, "collisions": 0.0, "peak_accel_mps2": 0.1,
    "peak_accel_after_1s_mps2": 0.1, "peak_speed_mps": 0.05, "loop_closure_fraction": 0.01}


def compare_metrics(mavlink: dict[str, Any], offline: dict[str, Any], *, rel: float = 0.2,
                    floors: dict[str, float] | None = None) -> list[dict[str, Any]]:
    """One row per metric: ``metric, mavlink, offline, rel_diff`` ((offline − mavlink) /
    |mavlink|; None when undefined), ``abs_diff``, ``agrees`` (within ``rel`` or the floor;
    two nulls agree, one null does not)."""
    floors = ABS_FLOORS if floors is None else floors
    rows = []
    for key in METRICS:
        a, b = mavlink.get(key), offline.get(key)
        row: dict[str, Any] = {"metric": key, "mavlink": a, "offline": b, "rel_diff": None,
                               "abs_diff": None}
        if a is None or b is None:
            row["agrees"] = a is None and b is None
        else:
            diff = float(b) - float(a)
            row["abs_diff"] = diff
            if a != 0:
                row["rel_diff"] = diff / abs(float(a))
            within_rel = (a == b) if a == 0 else abs(diff) <= rel * abs(float(a))
            row["agrees"] = within_rel or abs(diff) <= floors.get(key, 0.0)
        rows.append(row)
    return rows


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, int):
        return str(v)
    if not math.isfinite(float(v)):
        return str(v)
    return f"{float(v):.4g}"


def format_table(rows: list[dict[str, Any]], *, rel: float = 0.2, label: str = "MAVLink") -> str:
    """A Markdown table of :func:`compare_metrics` rows (``label``: the first column's path)."""
    lines = [f"| metric | {label} | offline | relative diff | absolute diff | floor | agrees "
             f"(≤ {rel:.0%} or floor) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        rd = "–" if r["rel_diff"] is None else f"{r['rel_diff']:+.1%}"
        lines.append(f"| `{r['metric']}` | {_fmt(r['mavlink'])} | {_fmt(r['offline'])} | {rd} "
                     f"| {_fmt(r['abs_diff'])} | {_fmt(ABS_FLOORS.get(r['metric']))} | "
                     f"{'yes' if r['agrees'] else '**no**'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m gcs_formation.simulate.compare",
                                 description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("demo_dir", help="a `gcs-formation demo --output` directory")
    ap.add_argument("--rel", type=float, default=0.2, help="relative tolerance (default 0.2)")
    ap.add_argument("--duration", type=float, default=None,
                    help="offline duration in s (default: the flight's run.formation_time_s)")
    ap.add_argument("--plant", choices=("ideal", "px4", "ardupilot"), default=None,
                    help="offline plant model (default: the flight's autopilot)")
    ap.add_argument("--json", metavar="FILE", default=None, help="also write rows + reports")
    args = ap.parse_args(argv)
    try:
        d = Path(args.demo_dir)
        flight, report_path = d / "flight.yaml", d / "report.json"
        for f in (flight, report_path):
            if not f.is_file():
                raise GcsError(f"{f}: not found (run `gcs-formation demo --output {d}` first)")
        config = load_config(flight)
        mavlink = json.loads(report_path.read_text(encoding="utf-8"))
        autopilot = config.vehicles[0].autopilot or "px4"
        duration = args.duration or (mavlink.get("run") or {}).get("formation_time_s")
        if not duration or not duration > 0:
            raise GcsError(f"{report_path}: run.formation_time_s missing; give --duration")
        result = station_run(config, autopilot, duration_s=float(duration),
                             stop_when_settled=False, plant=args.plant or autopilot)
    except (GcsError, OSError, ValueError) as exc:
        print(f"compare: error: {exc}", file=sys.stderr)
        return 2
    offline = result.report()
    rows = compare_metrics(mavlink, offline, rel=args.rel)
    print(f"{autopilot}: MAVLink ({report_path}) vs offline (plant {offline['settings']['plant']}"
          f", {offline['settings']['setpoint_form']}, {duration:.1f} s, no early stop)")
    print(format_table(rows, rel=args.rel))
    truth = mavlink.get("truth_metrics")
    truth_rows = None
    if isinstance(truth, dict):
        # The demo also scores the emulator's true states on the same ticks: the part of the
        # gap that is telemetry (sampling, age) rather than the model.
        truth_rows = compare_metrics(truth, offline, rel=args.rel)
        print("\nemulator truth (same ticks) vs offline:")
        print(format_table(truth_rows, rel=args.rel, label="truth"))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "truth_rows": truth_rows,
                                               "offline": offline}, indent=1, default=str),
                                   encoding="utf-8")
    return 0 if all(r["agrees"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())

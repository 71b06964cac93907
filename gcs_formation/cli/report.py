"""``gcs-formation report LOG``: the report and plot of a flight, rebuilt from its ``.tlog``.

The log alone is enough: the flight file is embedded in it, the vehicles are placed in the
common frame from their own origins in the log, and the formation's reference is the station's
own record (docs/flight-log.md). Works on the log of a flight that crashed or was killed: the
report then covers the flight up to the last record written (at most half a second before).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("report", help="rebuild a flight's report and plot from its "
                              ".tlog", description=(__doc__ or "").replace("``", ""))
    p.add_argument("log", metavar="LOG", help="the flight's .tlog (fly / demo / run --tlog)")
    p.add_argument("--report", metavar="PATH", default=None,
                   help="write the report JSON here (default: LOG with .report.json)")
    p.add_argument("--plot", metavar="PATH", default=None,
                   help="write the plot (PNG) here (default: LOG with .png)")
    p.add_argument("--no-plot", action="store_true", help="do not draw the plot")
    p.set_defaults(func=run_report)


def run_report(args: argparse.Namespace) -> int:
    import sys

    from gcs_formation.cli.fly import print_metrics
    from gcs_formation.flightlog.tlog import rebuild, report_from
    from gcs_formation.flightlog.trajectories import write_json

    log = Path(args.log)
    rb = rebuild(log)
    rep = report_from(rb)
    report_path = Path(args.report) if args.report else log.with_suffix(".report.json")
    write_json(report_path, rep)
    print(f"gcs-formation: report written to {report_path}", file=sys.stderr)
    info = rb.tlog
    print(f"gcs-formation: {log}: {info['records']} records, {info['ticks']} formation ticks"
          + (", ends with a partial record (a crash)" if info["truncated_tail"] else ""),
          file=sys.stderr)
    if rb.trajectory is None:
        print("gcs-formation: the formation never flew in this log: no metrics",
              file=sys.stderr)
        return 0
    if not args.no_plot:
        from gcs_formation.report.plot import plot_flight

        cfg = rb.config
        plot_path = Path(args.plot) if args.plot else log.with_suffix(".png")
        plot_path.parent.mkdir(parents=True, exist_ok=True)
        plot_flight(rb.trajectory, plot_path, offsets_m=rb.offsets_m(),
                    target_m=cfg.leader_target_m, obstacle_centers_m=cfg.obstacles.centers_m,
                    obstacle_radii_m=cfg.obstacles.radii_m, influence_m=cfg.gains.d_o,
                    names=cfg.names, title=f"{cfg.name}: from {log.name}",
                    collision_distance_m=cfg.limits.collision_distance_m)
        print(f"gcs-formation: plot written to {plot_path}", file=sys.stderr)
    print_metrics(rep)
    return 0

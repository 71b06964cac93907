"""``gcs-formation simulate FILE``: fly a formation offline and report its metrics.

The reference run of the control law (no MAVLink): a double integrator per vehicle, the
continuous law or a sampled loop (period, latency, hold). Prints a progress bar on stderr
while it runs (when stderr is a terminal, or with ``--progress``) and a metrics table on stdout
at the end; ``--report`` writes the JSON report, ``--plot`` the PNG. See docs/simulate.md.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from gcs_formation.errors import ConfigError

__all__ = ["format_table", "register"]


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number (got {text!r})") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive finite number (got {text!r})")
    return value


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number (got {text!r})") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0 (got {text!r})")
    return value


def register(subparsers: Any) -> None:
    """Add the ``simulate`` sub-command."""
    p = subparsers.add_parser(
        "simulate", help="fly a formation offline (no MAVLink) and report its metrics",
        description="Integrate the formation's closed loop in process and report metrics.")
    p.add_argument("file", metavar="FILE", help="flight configuration (YAML)")
    p.add_argument("--variant", choices=("paper", "improved"),
                   help="control-law variant (default: the file's control.variant)")
    p.add_argument("--dt", type=_positive, default=0.001, metavar="S",
                   help="integration step in seconds (default 0.001)")
    p.add_argument("--duration", type=_positive, default=300.0, metavar="S",
                   help="longest simulated time in seconds (default 300)")
    p.add_argument("--no-early-stop", action="store_true",
                   help="run the whole duration even once the formation has settled")
    p.add_argument("--settle-hold", type=_non_negative, default=20.0, metavar="S",
                   help="stop this long after the leader reference and every vehicle are "
                        "within 0.1 m of target and slots (default 20)")
    p.add_argument("--report", metavar="JSON", help="write the JSON report here")
    p.add_argument("--plot", metavar="PNG", help="write the PNG plot here")
    loop = p.add_mutually_exclusive_group()
    loop.add_argument("--loop-period", type=_positive, metavar="S",
                      help="sampled control loop with this period (default: the file's "
                           "control.loop_period_s; none = continuous)")
    loop.add_argument("--continuous", action="store_true",
                      help="continuous loop even if the file sets control.loop_period_s")
    p.add_argument("--latency", type=_non_negative, metavar="S",
                   help="measurement age in the sampled loop (default: control.latency_s)")
    p.add_argument("--no-predict", action="store_true",
                   help="do not predict measurements forward by their age")
    p.add_argument("--setpoint-form", choices=("accel", "vel_accel", "pos_vel_accel"),
                   help="setpoints of the sampled loop (default: control.setpoint_form)")
    p.add_argument("--accel-limit", type=_positive, metavar="A",
                   help="cap |u| at A m/s^2 (default: limits.accel_mps2)")
    p.add_argument("--plant-lag", type=_non_negative, metavar="S",
                   help="first-order acceleration lag of the vehicles (default: "
                        "control.plant_lag_s)")
    p.add_argument("--plant", choices=("ideal", "px4", "ardupilot"),
                   help="vehicle model: ideal double integrator, or the autopilot cascade, "
                        "delay, lag and drag fitted to PX4 SIH / ArduCopter SITL (default: "
                        "the --autopilot's, else ideal)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"),
                   help="sampled loop with the station's settings for this autopilot "
                        "(setpoint form, law input, integral, drag feed-forward)")
    p.add_argument("--gain-profile", choices=("config", "flight"),
                   help="gains from the file or the flight profile (default: "
                        "control.gain_profile)")
    p.add_argument("--force", action="store_true",
                   help="run a loop the stability check refuses (for study: it will oscillate "
                        "or diverge)")
    p.add_argument("--no-loop-closure", action="store_true",
                   help="disable the leader's loop-closure force (eta = 0)")
    p.add_argument("--seed", type=int, metavar="N", help="loop-closure seed (default: "
                                                         "control.seed)")
    p.add_argument("--record-every", type=int, default=1, metavar="K",
                   help="keep every K-th step in the record (default 1)")
    bar = p.add_mutually_exclusive_group()
    bar.add_argument("--progress", dest="progress", action="store_true", default=None,
                     help="show the progress bar even when stderr is not a terminal")
    bar.add_argument("--no-progress", dest="progress", action="store_false",
                     help="never show the progress bar")
    p.set_defaults(func=run)


class _Bar:
    """A one-line progress bar on stderr (no dependency), redrawn at most 10 times a second."""

    def __init__(self, stream: Any = None, width: int = 30):
        self.stream = sys.stderr if stream is None else stream
        self.width = width
        self.last = 0.0
        self.start = time.monotonic()

    def __call__(self, simulated_s: float, duration_s: float) -> None:
        now = time.monotonic()
        done = simulated_s >= duration_s
        if now - self.last < 0.1 and not done:
            return
        self.last = now
        frac = min(1.0, simulated_s / duration_s) if duration_s > 0 else 1.0
        filled = round(frac * self.width)
        self.stream.write(f"\r[{'#' * filled}{'.' * (self.width - filled)}] "
                          f"{simulated_s:7.1f} / {duration_s:g} s simulated  "
                          f"{now - self.start:5.1f} s")
        self.stream.flush()

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if value != 0 and (abs(value) < 1e-3 or abs(value) >= 1e5):
            return f"{value:.3e}"
        return f"{value:.4f}"
    return str(value)


def format_table(report: dict[str, Any]) -> str:
    """The metrics of a report as an aligned two-column text table."""
    from gcs_formation.report.metrics import METRIC_KEYS

    rows = [(key, _fmt(report.get(key))) for key in METRIC_KEYS]
    run = report.get("run", {})
    rows += [("variant", str(report.get("variant"))),
             ("loop", str(report.get("settings", {}).get("loop"))),
             ("simulated_s", _fmt(run.get("simulated_s"))),
             ("stopped_early", _fmt(run.get("stopped_early"))),
             ("diverged", _fmt(run.get("diverged"))),
             ("wall_s", _fmt(run.get("wall_s")))]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _json_safe(value: Any) -> Any:
    """JSON has no inf/nan: write them as strings rather than produce invalid JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def _write(path: str, what: str, writer: Any) -> None:
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        writer(target)
    except OSError as exc:
        raise ConfigError(f"expected a writable path (got {exc.strerror or exc})",
                          file=str(target), key_path=what) from exc


def run(args: argparse.Namespace) -> int:
    """Load, simulate, print the table, write the report / plot. Returns 0."""
    import dataclasses

    from gcs_formation.config import load_config
    from gcs_formation.simulate import SampledLoop, run_simulation

    config = load_config(args.file)
    ctl = config.control
    changes: dict[str, Any] = {}
    if args.gain_profile is not None:
        changes["gain_profile"] = args.gain_profile
    if args.plant_lag is not None:
        changes["plant_lag_s"] = args.plant_lag
    if changes:
        config = dataclasses.replace(config, control=dataclasses.replace(ctl, **changes))
        ctl = config.control
    period = None if args.continuous else (args.loop_period or ctl.loop_period_s)
    loop = None
    if period is not None:
        loop = SampledLoop(
            period_s=period,
            latency_s=ctl.latency_s if args.latency is None else args.latency,
            predict=ctl.predict and not args.no_predict,
            setpoint_form=args.setpoint_form)
    elif args.latency:
        raise ConfigError("expected --loop-period with --latency (a continuous loop has no "
                          f"latency; got --latency {args.latency:g})", key_path="--latency")
    show = sys.stderr.isatty() if args.progress is None else args.progress
    bar = _Bar() if show else None
    if args.record_every < 1:
        raise ConfigError(f"expected an integer >= 1 (got {args.record_every})",
                          key_path="--record-every")
    try:
        result = run_simulation(
            config, variant=args.variant, dt_s=args.dt, duration_s=args.duration, loop=loop,
            accel_limit_mps2=(... if args.accel_limit is None else args.accel_limit),
            plant=args.plant or args.autopilot or "ideal", autopilot=args.autopilot,
            loop_closure=not args.no_loop_closure, stop_when_settled=not args.no_early_stop,
            settle_hold_s=args.settle_hold,
            record_every=args.record_every, seed=args.seed, progress=bar, force=args.force)
    finally:
        if bar is not None:
            bar.close()
    report = result.report()
    report["file"] = str(config.source)
    verdict = report["settings"].get("stability")
    if verdict:
        print(f"gcs-formation: stability check: {verdict}", file=sys.stderr)
    print(format_table(report))
    if args.report:
        _write(args.report, "--report", lambda p: p.write_text(
            json.dumps(_json_safe(report), indent=2) + "\n", encoding="utf-8"))
    if args.plot:
        from gcs_formation.report.plot import plot_result

        _write(args.plot, "--plot", lambda p: plot_result(result, p))
    return 0

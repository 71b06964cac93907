"""``gcs-formation fly FILE``: connect, arm, take off, fly the formation to the target, land.

Writes the same report JSON keys as ``simulate`` (the metrics, ``variant``, ``settings``,
``run``) plus ``link`` (telemetry age at use, loop jitter, overruns, packets lost...), and the
same plot, from the telemetry the station received. Ctrl-C at any point: every vehicle holds,
then lands (a second Ctrl-C lands at once without waiting).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import sys
from pathlib import Path
from typing import Any, TextIO

from gcs_formation.config import FlightConfig, load_config
from gcs_formation.errors import GcsError, SafetyError
from gcs_formation.flightlog.trajectories import write_json
from gcs_formation.live.attach import LiveOptions, add_live_arguments, live_options, live_views
from gcs_formation.station.clock import StationClock
from gcs_formation.station.core import (
    DEFAULT_START_ALT_M,
    Station,
    flight_config,
    signing_keys,
    station_settings,
)
from gcs_formation.station.mission import FlyOptions, abort, fly_mission, safe_end, wait_landed


def add_flight_arguments(p: argparse.ArgumentParser) -> None:
    """Flags shared by ``fly``, ``run`` and ``demo``."""
    p.add_argument("--start-alt", metavar="M", type=float, default=DEFAULT_START_ALT_M,
                   help="fly the scenario this many metres up (its z=0 is the ground; "
                        f"default {DEFAULT_START_ALT_M:g})")
    p.add_argument("--speedup", metavar="K", type=float, default=1.0,
                   help="run the station clock K times faster than real time (only with an "
                        "emulator started with the same --speedup; default 1)")
    p.add_argument("--force", action="store_true",
                   help="fly even if the pre-flight stability check says the loop is unstable")
    p.add_argument("--no-table", action="store_true",
                   help="no live status table while connecting, and no terminal view in "
                        "flight (plain progress lines)")
    p.add_argument("--tlog", metavar="PATH", default=None,
                   help="write the flight log (every MAVLink frame in and out, the events; "
                        ".tlog) here (default: fly/run logs/NAME-UTCTIME.tlog, demo "
                        "OUTPUT/flight.tlog)")
    p.add_argument("--no-tlog", action="store_true", help="write no .tlog")
    add_live_arguments(p)


def tlog_path(args: argparse.Namespace, default: Path) -> Path | None:
    """The .tlog this run writes (``--tlog``, ``--no-tlog``, else ``default``)."""
    if getattr(args, "no_tlog", False):
        return None
    return Path(args.tlog) if getattr(args, "tlog", None) else default


def default_tlog(config: FlightConfig) -> Path:
    """``logs/NAME-YYYYmmdd-HHMMSS.tlog`` (UTC; the folder ``$GCS_FORMATION_LOG_DIR`` if set):
    a new file per flight, so that a crash's log is never overwritten by the next run."""
    import os
    import time

    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in config.name)
    folder = Path(os.environ.get("GCS_FORMATION_LOG_DIR") or "logs")
    return folder / f"{safe}-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}.tlog"


def add_mqtt_argument(p: argparse.ArgumentParser, *, optional_url: bool = False) -> None:
    """``--mqtt URL`` (fly, run) or ``--mqtt [URL]`` (demo: no URL starts a local broker)."""
    if optional_url:
        p.add_argument("--mqtt", metavar="URL", nargs="?", const="", default=None,
                       help="bridge the flight to an MQTT broker (docs/mqtt.md); without a "
                            "URL a local mosquitto is started and the mosquitto_sub line that "
                            "watches it is printed")
    else:
        p.add_argument("--mqtt", metavar="URL", default=None,
                       help="bridge the station to this MQTT broker, mqtt://[user@]host[:port]"
                            " (overrides station.mqtt.url; docs/mqtt.md)")


def with_mqtt(config: FlightConfig, url: str | None) -> FlightConfig:
    """``config`` with ``--mqtt URL`` applied to ``station.mqtt`` (None: unchanged)."""
    if not url:
        return config
    import dataclasses

    from gcs_formation.config import mqtt_config

    mq = mqtt_config(url, base=config.station.mqtt)
    return dataclasses.replace(config, station=dataclasses.replace(config.station, mqtt=mq))


def mqtt_bridge(st: Station, operator: Any) -> contextlib.AbstractAsyncContextManager[Any]:
    """The MQTT bridge for ``st`` when its config has ``station.mqtt``, else a no-op.
    ``operator``: the command handler (``operator.commands.Operator``; ``run`` shares its own
    with the control socket, so that one step runs at a time whichever way it came)."""
    mq = st.config.station.mqtt
    if mq is None:
        return contextlib.nullcontext()
    from gcs_formation.mqtt.bridge import MqttBridge

    bridge = MqttBridge(st, mq, operator)
    st.mqtt = bridge  # type: ignore[attr-defined]
    return bridge


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("fly", help="fly a formation mission (connect, arm, take off, "
                              "fly to the target, land) and write a report",
                              description=(__doc__ or "").replace("``", ""))
    p.add_argument("file", metavar="FILE", help="flight YAML (vehicles with url/sysid)")
    add_flight_arguments(p)
    p.add_argument("--report", metavar="PATH", default=None, help="write the report JSON here")
    p.add_argument("--plot", metavar="PATH", default=None, help="write the plot (PNG) here")
    p.add_argument("--log", metavar="PATH", default=None,
                   help="write the raw flight log (npz) here")
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="fly the formation for S seconds, then land (default: until arrived "
                        "and held for --hold)")
    p.add_argument("--hold", metavar="S", type=float, default=5.0,
                   help="hold at the target this long before landing (default 5)")
    p.add_argument("--hold-on-loss", metavar="S", type=float, default=5.0,
                   help="after a vehicle is lost, hold the others this long, then land them "
                        "(default 5)")
    p.add_argument("--max-duration", metavar="S", type=float, default=400.0,
                   help="land anyway after S seconds of formation flight (default 400)")
    add_mqtt_argument(p)
    p.set_defaults(func=run_fly)


def check_numbers(args: argparse.Namespace) -> None:
    for flag in ("start_alt", "speedup", "duration", "hold", "max_duration", "hold_on_loss"):
        value = getattr(args, flag, None)
        if value is None:
            continue
        if not math.isfinite(value) or value < 0 or (flag == "speedup" and value <= 0):
            raise GcsError(f"--{flag.replace('_', '-')}: expected a finite number "
                           f"{'> 0' if flag == 'speedup' else '>= 0'} (got {value:g})")


def preflight(config: FlightConfig, *, force: bool, out: TextIO) -> Any:
    """The stability check of the sampled loop the station will run; prints the verdict."""
    from gcs_formation.control.stability import check_stability

    report = check_stability(flight_config(config), force=force,
                             settings=station_settings(config))
    print(f"gcs-formation: pre-flight: {report.verdict}", file=out, flush=True)
    if not report.stable:
        print("gcs-formation: WARNING: flying an unstable loop because --force was given",
              file=out, flush=True)
    return report


def run_fly(args: argparse.Namespace) -> int:
    check_numbers(args)
    config = with_mqtt(load_config(args.file), args.mqtt)
    opts = FlyOptions(duration_s=args.duration, hold_s=args.hold,
                      max_duration_s=args.max_duration, hold_on_loss_s=args.hold_on_loss)
    tlog = tlog_path(args, default_tlog(config))
    live = live_options(args)
    try:
        outcome = asyncio.run(fly(config, opts, start_alt_m=args.start_alt,
                                  speedup=args.speedup, force=args.force,
                                  live_table=not args.no_table, tlog=tlog, live=live))
    except asyncio.CancelledError:  # Ctrl-C before anything flew (while connecting)
        print("gcs-formation: interrupted before take-off", file=sys.stderr)
        return 130
    write_outputs(outcome, report=args.report, plot=args.plot, log=args.log)
    if not outcome.get("interrupted"):
        print_metrics(outcome.get("report", {}))
    code, reason = mission_exit(outcome)
    # The last line says why, whatever came before it (docs/cli.md "Exit status of fly").
    print(f"gcs-formation: {reason} (exit {code})", file=sys.stderr)
    return code


#: ``fly``'s exit status by how the mission ended (docs/cli.md). 2 is also bad input, as for
#: every command; a mission that never connected exits 2 with ``gcs-formation: error: ...``.
EXIT_COMPLETED = 0
EXIT_REFUSED = 2
EXIT_SAFETY = 3
EXIT_LOST = 4
EXIT_NOT_ARRIVED = 5
EXIT_NOT_LANDED = 6
EXIT_INTERRUPTED = 130


def mission_exit(outcome: dict[str, Any]) -> tuple[int, str]:
    """(exit status, one-line reason) of a ``fly`` outcome.

    The first cause wins, in this order: Ctrl-C, a refusal, a safety event, a lost vehicle,
    the target never reached, then a vehicle not landed and disarmed at the end (which
    also turns a completed mission into a failure: the flight is not over while one flies).
    """
    rep = outcome.get("report") or {}
    run = rep.get("run", {})
    end = (outcome.get("summary") or {}).get("end")
    # Disarmed with no landed state reported counts as down: a disarmed multicopter is.
    airborne = [v.get("vehicle", "?") for v in run.get("vehicles", [])
                if v.get("armed") or v.get("landed") not in ("on_ground", None)]
    if outcome.get("interrupted"):
        return EXIT_INTERRUPTED, "interrupted: vehicles held, then landed"
    if outcome.get("error"):
        return EXIT_REFUSED, f"mission failed: {outcome['error']}"
    if end == "safety":
        events = rep.get("safety", {}).get("events", [])
        first = events[0]["text"] if events else "see the report's events"
        return EXIT_SAFETY, f"mission ended by a safety event: {first}"
    if end == "lost":
        lost = ", ".join(run.get("lost") or []) or "a vehicle"
        return EXIT_LOST, f"mission ended: vehicle lost ({lost})"
    if end == "not_arrived":
        t = run.get("formation_time_s")
        when = f" after {t:.0f} s" if isinstance(t, (int, float)) else ""
        return EXIT_NOT_ARRIVED, f"mission ended: the formation did not reach the target{when}"
    if airborne:
        return EXIT_NOT_LANDED, ("mission ended with vehicles not landed and disarmed: "
                                 + ", ".join(airborne))
    if end == "operator":
        return EXIT_COMPLETED, f"mission ended by the operator ({run.get('final_state')})"
    return EXIT_COMPLETED, "mission completed: arrived, held and landed"


async def fly(config: FlightConfig, opts: FlyOptions, *, start_alt_m: float, speedup: float,
              force: bool = False, live_table: bool = True,
              out: TextIO | None = None, tlog: Path | None = None,
              live: LiveOptions | None = None) -> dict[str, Any]:
    """The whole mission; returns ``{"report": ..., "station": Station, "interrupted": bool}``.

    SIGINT/SIGTERM cancel the mission; the cleanup holds, then lands every airborne vehicle.
    ``tlog``: where the flight's .tlog goes (None: none). ``live``: the web page and the
    terminal view (``gcs_formation.live``; None: neither).
    """
    from gcs_formation.live.attach import term_view

    term = term_view(live)
    out = term.out if term is not None else (out if out is not None else sys.stderr)
    signing_keys(config)  # a bad key file fails here, before anything is printed or opened
    preflight(config, force=force, out=out)
    me = asyncio.current_task()
    assert me is not None
    loop = asyncio.get_running_loop()
    signals = _Signals(loop, me)
    outcome: dict[str, Any] = {"interrupted": False}
    from gcs_formation.operator.commands import DURING_MISSION, Operator

    st = Station(config, clock=StationClock(speedup), start_alt_m=start_alt_m, out=out,
                 live_table=live_table and term is None, tlog=tlog)
    operator = Operator(st, allowed=DURING_MISSION)
    try:
        # The views outlive the station: they show the connection and the final landing.
        async with live_views(st, operator, live, term, out), st:
            outcome["station"] = st
            if config.safety.operator_timeout_s is not None:
                st.note("safety.operator_timeout_s is not watched by fly (no operator: only "
                        "`run` serves the control socket that carries the heartbeat)")
            # Outside the mission's try: the cleanup's landing is published too.
            async with mqtt_bridge(st, operator):
                try:
                    summary = await fly_mission(st, opts)
                    outcome["summary"] = summary
                except (asyncio.CancelledError, GcsError) as exc:
                    interrupted = isinstance(exc, asyncio.CancelledError)
                    if interrupted:
                        if me.uncancel() > 0 and not signals.count:
                            raise  # cancelled by someone else: not ours to handle
                        outcome["interrupted"] = True
                        st.note("interrupted: every vehicle holds, then lands")
                    else:
                        # Not re-raised: the report, the --log and the .tlog of a failed
                        # mission are written like any other; the exit status says it failed.
                        outcome["error"] = str(exc)
                        st.note(f"mission failed: {exc}; holding, then landing")
                    await _cleanup(st, signals)
                finally:
                    st.log.stop()
            outcome["report"] = build_report(st, outcome.get("summary", {}))
    finally:
        signals.remove()
    return outcome


async def _cleanup(st: Station, signals: _Signals) -> None:
    """Hold, then land; a second Ctrl-C skips the wait and lands at once."""
    try:
        await safe_end(st)
        await wait_landed(st, timeout_s=120.0)
    except asyncio.CancelledError:
        asyncio.current_task().uncancel()  # type: ignore[union-attr]
        st.note("second interrupt: landing now, not waiting")
        with contextlib.suppress(GcsError, TimeoutError):
            await asyncio.wait_for(abort(st), timeout=10)
    except GcsError as exc:
        st.note(f"while landing: {exc}")


class _Signals:
    """SIGINT/SIGTERM → cancel the mission task (its cleanup holds and lands)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, task: asyncio.Task[Any]):
        import signal

        self.loop = loop
        self.task = task
        self.count = 0
        self._installed: list[int] = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, self._handler)
                self._installed.append(sig)

    def _handler(self) -> None:
        self.count += 1
        self.task.cancel()

    def remove(self) -> None:
        for sig in self._installed:
            with contextlib.suppress(Exception):
                self.loop.remove_signal_handler(sig)


# ---------------------------------------------------------------------------- report


def build_report(st: Station, summary: dict[str, Any]) -> dict[str, Any]:
    """The report: ``simulate``'s keys (metrics, variant, settings, run) plus ``link``."""
    from gcs_formation.report import compute_metrics
    from gcs_formation.station.assembly import assembly_summary

    cfg = st.config
    report: dict[str, Any] = {}
    traj = None
    if len(st.log):
        traj = st.log.trajectory()
        report.update(compute_metrics(
            traj, offsets_m=flown_offsets(st), target_m=cfg.leader_target_m,
            obstacle_centers_m=cfg.obstacles.centers_m, obstacle_radii_m=cfg.obstacles.radii_m,
            influence_m=cfg.gains.d_o, collision_distance_m=cfg.limits.collision_distance_m))
    report["variant"] = cfg.variant
    loop = st.loop
    report["settings"] = {
        "source": str(cfg.source), "path": "mavlink", "rate_hz": cfg.station.rate_hz,
        "period_s": 1.0 / cfg.station.rate_hz, "speedup": st.clock.speedup,
        "start_alt_m": st.start_alt_m, "stale_after_s": cfg.station.stale_after_s,
        "accel_limit_mps2": cfg.limits.accel_mps2, "speed_limit_mps": cfg.limits.speed_mps,
        "gain_profile": cfg.control.gain_profile, "predict": cfg.control.predict,
        "setpoint_forms": {m.name: m.setpoint_form for m in st.members},
        "autopilots": {m.name: m.autopilot for m in st.members},
        "guidance_accel_mps2": {m.name: m.guidance_accel_mps2 for m in st.members},
        "model_accel_cap_mps2": model_caps(st),
    }
    report["run"] = {
        "samples": len(st.log),
        "formation_time_s": summary.get("formation_time_s"),
        "completed": bool(summary.get("completed", False)),
        "lost": summary.get("lost", []),
        "final_state": st.state,
        "vehicles": st.status_rows(),
        "events": st.events,
    }
    report["safety"] = st.safety_summary()
    report["assignment"] = assembly_summary(st)
    bridge = getattr(st, "mqtt", None)
    if bridge is not None:
        report["mqtt"] = {"url": bridge.cfg.url, "topic_root": bridge.root,
                          "rate_hz": bridge.cfg.rate_hz, **bridge.stats}
    link: dict[str, Any] = {}
    if loop is not None:
        link.update(loop.stats())
    link["links"] = st.link_stats()
    link["packets_lost"] = sum(v.get("packets_lost", 0) for v in link["links"].values())
    link["setpoints_sent"] = sum(m.sent for m in st.members)
    link["setpoints_dropped"] = sum(m.send_failures for m in st.members)
    link["signing"] = {"mode": cfg.station.signing.mode, "rejected": st.signing_rejected()}
    report["link"] = link
    if st.tlog is not None:
        report["tlog"] = {"path": str(st.tlog.path), "records": st.tlog.records}
    st.trajectory = traj  # type: ignore[attr-defined]
    return report


def flown_offsets(st: Station) -> Any:
    """(n, 3) the offsets the formation flew: the file's in the slot assignment chosen at its
    start (``station.assembly``), the file's own before."""
    plan = getattr(st, "assembly", None)
    return st.config.offsets_m if plan is None else plan.offsets_m


def model_caps(st: Station) -> dict[str, float | None]:
    """The acceleration cap each vehicle's model flew with (file cap, or its autopilot's)."""
    s = getattr(st, "settings", None)
    if s is None:
        return {}
    caps = s.vehicle_accel_limit_mps2
    return {m.name: (s.accel_limit_mps2 if caps is None else float(caps[i]))
            for i, m in enumerate(st.members)}


def write_outputs(outcome: dict[str, Any], *, report: str | None, plot: str | None,
                  log: str | None) -> None:
    st = outcome.get("station")
    rep = outcome.get("report")
    if report and rep is not None:
        write_json(report, rep)
        print(f"gcs-formation: report written to {report}", file=sys.stderr)
    traj = getattr(st, "trajectory", None) if st is not None else None
    if plot and traj is not None and st is not None:
        if plot_flight(st, traj, Path(plot)):
            print(f"gcs-formation: plot written to {plot}", file=sys.stderr)
    if log and st is not None:
        Path(log).parent.mkdir(parents=True, exist_ok=True)
        st.log.save_npz(log)


def plot_flight(st: Station, traj: Any, path: Path) -> bool:
    """The same plot as ``simulate`` (``gcs_formation.report.plot.plot_flight``)."""
    from gcs_formation.report.plot import plot_flight as draw

    cfg = st.config
    autopilots = {m.autopilot for m in st.members}
    path.parent.mkdir(parents=True, exist_ok=True)
    draw(traj, path, offsets_m=flown_offsets(st), target_m=cfg.leader_target_m,
         obstacle_centers_m=cfg.obstacles.centers_m, obstacle_radii_m=cfg.obstacles.radii_m,
         influence_m=cfg.gains.d_o, names=cfg.names,
         title=f"{cfg.name}: MAVLink flight ({', '.join(sorted(autopilots))})",
         collision_distance_m=cfg.limits.collision_distance_m)
    return True


def print_metrics(report: dict[str, Any], out: TextIO | None = None,
                  other: dict[str, Any] | None = None, labels: tuple[str, str] = ("flight", "")
                  ) -> None:
    """The metrics table (optionally beside another report's, e.g. the offline run)."""
    from gcs_formation.report import METRIC_KEYS

    out = out if out is not None else sys.stdout
    width = max(len(k) for k in METRIC_KEYS)
    head = f"{'metric':<{width}}  {labels[0]:>12}"
    if other is not None:
        head += f"  {labels[1]:>12}  {'diff':>7}"
    print(head, file=out)
    for k in METRIC_KEYS:
        line = f"{k:<{width}}  {_fmt(report.get(k)):>12}"
        if other is not None:
            line += f"  {_fmt(other.get(k)):>12}  {_rel(report.get(k), other.get(k)):>7}"
        print(line, file=out)
    link = report.get("link")
    if link:
        print(link_summary(link), file=out)


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool | int):
        return str(int(v))
    return f"{v:.4g}"


def _rel(a: Any, b: Any) -> str:
    if not isinstance(a, int | float) or not isinstance(b, int | float):
        return "-"
    if b == 0:
        return "0%" if a == 0 else "inf"
    return f"{100 * (a - b) / abs(b):+.0f}%"


__all__ = ["SafetyError", "add_flight_arguments", "build_report", "fly", "print_metrics",
           "register", "run_fly"]


def link_summary(link: dict[str, Any]) -> str:
    """One line of the report's ``link`` statistics (station time)."""
    return (f"loop: {link.get('achieved_rate_hz', 0):.1f} Hz achieved, "
            f"{link.get('overruns', 0)} overruns, jitter p99 "
            f"{1000 * link.get('jitter_p99_s', 0):.1f} ms, telemetry age p99 "
            f"{1000 * link.get('telemetry_age_p99_s', 0):.1f} ms, packets lost "
            f"{link.get('packets_lost', 0)} (station time)")


def print_table(report: dict[str, Any], columns: list[tuple[str, dict[str, Any]]]) -> None:
    """The metrics: the MAVLink report (from telemetry) and the other columns, with each
    column's difference to the offline run when there is one."""
    from gcs_formation.report import METRIC_KEYS

    offline = dict(columns).get("offline")
    cols = [("mavlink", report), *columns]
    width = max(len(k) for k in METRIC_KEYS)
    head = f"{'metric':<{width}}" + "".join(f"  {name:>10}" for name, _ in cols)
    if offline is not None:
        head += "".join(f"  {name + ' vs off':>14}" for name, _ in cols if name != "offline")
    print(head)
    for k in METRIC_KEYS:
        line = f"{k:<{width}}" + "".join(f"  {_fmt(c.get(k)):>10}" for _, c in cols)
        if offline is not None:
            line += "".join(f"  {_rel(c.get(k), offline.get(k)):>14}" for name, c in cols
                            if name != "offline")
        print(line)
    print("(mavlink: from telemetry; truth: the emulator's true states at the same samples; "
          "offline: gcs-formation's simulator with the same loop)")
    link = report.get("link")
    if link:
        print(link_summary(link))

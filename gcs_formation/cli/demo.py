"""``gcs-formation demo``: the paper's five-vehicle formation, flown through MAVLink.

Starts the bundled emulator (``sim-bridge``, a separate process) with the paper's five vehicles
standing on their start slots, flies the paper scenario (``vehicles/paper-five.yaml``) with the
station's flight gain profile at 50 Hz and a 5 m/s² acceleration cap, lands, stops the
emulator, prints the metrics table and writes ``report.json``, ``plot.png`` and the flight file
it flew (``flight.yaml``) to ``./demo-output/``. ``--compare`` also runs the offline simulator
with the same loop settings and prints both columns (``offline-report.json``).
``--scenario FILE`` flies another scenario with its own limits (the 5 m/s² cap only if it has
none) and, if it is a flight file (``gain_profile: flight``), its own loop settings; stderr
says which cap and loop it flies and where they came from.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

import yaml

import gcs_formation
from gcs_formation.cli.fly import (
    add_flight_arguments,
    add_mqtt_argument,
    check_numbers,
    fly,
    print_table,
    tlog_path,
    with_mqtt,
    write_outputs,
)
from gcs_formation.config import load_config
from gcs_formation.emulator import (
    EmulatorProcess,
    fleet_for,
    free_tcp_base,
    free_udp_ports,
    station_urls,
)
from gcs_formation.errors import GcsError
from gcs_formation.flightlog.trajectories import write_json
from gcs_formation.live.attach import live_options
from gcs_formation.station.mission import FlyOptions

#: What the demo flies: the station's loop (DESIGN.md "Closing the loop at the link rate").
DEMO_RATE_HZ = 50.0
DEMO_ACCEL_LIMIT_MPS2 = 5.0
#: Latency and vehicle lag the flight profile is derived for (what the emulator shows:
#: telemetry ≈ 20 ms old at use, a ≈ 0.05 s acceleration lag).
DEMO_LATENCY_S = 0.02
DEMO_PLANT_LAG_S = 0.05


def scenario_file() -> Path:
    """``vehicles/paper-five.yaml`` next to the package (an editable or source install)."""
    root = Path(gcs_formation.__file__).resolve().parent.parent
    path = root / "vehicles" / "paper-five.yaml"
    if not path.is_file():
        raise GcsError(f"demo scenario not found: {path} (run from a source checkout with "
                       "`pip install -e .`)")
    return path


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("demo", help="fly the paper's five-vehicle formation through "
                              "MAVLink against the bundled emulator",
                              description=(__doc__ or "").replace("``", ""))
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                   help="emulator personality (default px4)")
    p.add_argument("--model", choices=("calibrated", "ideal"), default="calibrated",
                   help="emulator response model (default calibrated)")
    p.add_argument("--noise", choices=("none", "sitl"), default=None,
                   help="emulator estimate noise: none (estimate = truth) or sitl (the SITL "
                        "EKF's error, the autopilot flies on its estimate); default: the "
                        "emulator's (none)")
    p.add_argument("--output", metavar="DIR", default="demo-output",
                   help="where report.json, plot.png and flight.yaml go (default ./demo-output)")
    p.add_argument("--default-ports", action="store_true",
                   help="use PX4 SITL's / ArduPilot SITL's default ports (14540+i / 5760+10i) "
                        "instead of free ones")
    p.add_argument("--compare", action="store_true",
                   help="also run the offline simulator with the same loop and print both")
    p.add_argument("--signing", choices=("off", "sign", "require"), default="off",
                   help="MAVLink 2 signing: a fresh random key in OUTPUT/signing.key (mode "
                        "600), given to the emulator; sign: the station signs what it sends, "
                        "require: and drops unsigned, forged and replayed telemetry "
                        "(default off)")
    p.add_argument("--scenario", metavar="FILE", default=None,
                   help="another scenario YAML instead of vehicles/paper-five.yaml (flown with "
                        "its own limits and, for a gain_profile: flight file, its own loop)")
    p.add_argument("--distributed", action="store_true",
                   help="one `gcs-formation agent` process per vehicle through a local "
                        "mosquitto instead of the central station (docs/distributed.md)")
    p.add_argument("--broker-latency-ms", metavar="MS", type=float, default=0.0,
                   help="with --distributed: the agents reach the broker through a relay "
                        "that delays every byte MS ms each way (default 0)")
    p.add_argument("--bridged", action="store_true",
                   help="with --distributed: a second mosquitto bridged to the first carries "
                        "every other agent (the multi-machine case on one machine)")
    add_flight_arguments(p)
    add_mqtt_argument(p, optional_url=True)
    p.set_defaults(func=run_demo, speedup=1.0)


def demo_flight_yaml(src: Path, *, autopilot: str, urls: list[str],
                     notes: list[str] | None = None) -> dict[str, Any]:
    """The scenario as the demo flies it: the emulator's urls and sysids, ``autopilot``, and
    the flight loop.

    The file's own ``limits`` are kept (acceleration cap, speed, collision distance); only a
    file without ``limits.accel_mps2`` gets the demo's 5 m/s² (``fly`` would refuse it).
    A flight file (``control.gain_profile: flight``) keeps its own ``loop_period_s``,
    ``latency_s``, ``plant_lag_s`` and ``station.rate_hz``; a key it leaves out gets the
    demo's value (the emulator's: 50 Hz, 0.02 s, 0.05 s). Any other file (the paper's:
    ``gain_profile: config``, a continuous loop, no latency or lag — the offline
    reproduction's settings) is flown with the demo's flight settings, all four. ``notes``
    (if given) receives one line per choice, saying where each value came from.
    """
    raw = yaml.safe_load(src.read_text(encoding="utf-8"))
    out = notes if notes is not None else []
    for i, (v, url) in enumerate(zip(raw["vehicles"], urls, strict=True)):
        v["url"] = url
        v["sysid"] = i + 1
        v["autopilot"] = autopilot
    limits = dict(raw.get("limits") or {})
    if limits.get("accel_mps2") is None:
        limits["accel_mps2"] = DEMO_ACCEL_LIMIT_MPS2
        out.append(f"acceleration cap {DEMO_ACCEL_LIMIT_MPS2:g} m/s² (the demo's default: "
                   f"{src} sets no limits.accel_mps2)")
    else:
        out.append(f"acceleration cap {float(limits['accel_mps2']):g} m/s² "
                   f"(from {src}: limits.accel_mps2)")
    raw["limits"] = limits
    control = dict(raw.get("control") or {})
    station = dict(raw.get("station") or {})
    if control.get("gain_profile") == "flight":
        # Already a flight file: its own loop is the one to fly; what it leaves out is the
        # demo's (the emulator's figures), a rate or period given alone implies the other.
        mine, demo = [], []
        lp = control.get("loop_period_s")
        if station.get("rate_hz") is not None:
            mine.append("station.rate_hz")
        elif lp is not None:
            station["rate_hz"] = 1.0 / float(lp)
        else:
            station["rate_hz"] = DEMO_RATE_HZ
            demo.append("station.rate_hz")
        if lp is not None:
            mine.append("control.loop_period_s")
        else:
            control["loop_period_s"] = 1.0 / float(station["rate_hz"])
        for key, value in (("latency_s", DEMO_LATENCY_S), ("plant_lag_s", DEMO_PLANT_LAG_S)):
            if control.get(key) is None:
                control[key] = value
                demo.append(f"control.{key}")
            else:
                mine.append(f"control.{key}")
        origin = f"from {src}: control.gain_profile flight" + "".join(f", {k}" for k in mine)
        if demo:
            origin += f"; the demo's {', '.join(demo)}"
    else:
        was = control.get("gain_profile") or "config"
        control.update(gain_profile="flight", loop_period_s=1.0 / DEMO_RATE_HZ,
                       latency_s=DEMO_LATENCY_S, plant_lag_s=DEMO_PLANT_LAG_S)
        station["rate_hz"] = DEMO_RATE_HZ
        origin = (f"the demo's flight settings: {src} has control.gain_profile {was}, "
                  "not flight")
    out.append(f"loop: flight gain profile, {float(station['rate_hz']):g} Hz, latency "
               f"{float(control['latency_s']):g} s, plant lag {float(control['plant_lag_s']):g} s "
               f"({origin})")
    raw["control"] = control
    raw["station"] = station
    raw["name"] = f"{raw.get('name', 'demo')}-{autopilot}"
    return raw


def run_demo(args: argparse.Namespace) -> int:
    check_numbers(args)
    live = live_options(args)   # a bad --web fails here, before anything starts
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    src = Path(args.scenario) if args.scenario else scenario_file()
    n = len((yaml.safe_load(src.read_text(encoding="utf-8")) or {}).get("vehicles") or [])
    if n == 0:
        raise GcsError(f"{src}: no vehicles")
    if args.default_ports:
        udp_ports, tcp_base = [14540 + i for i in range(n)], 5760
    else:
        udp_ports, tcp_base = free_udp_ports(n), free_tcp_base(n)
    urls = station_urls(n, autopilot=args.autopilot, udp_ports=udp_ports, tcp_base=tcp_base)
    flight_path = out / "flight.yaml"
    notes: list[str] = []
    raw = demo_flight_yaml(src, autopilot=args.autopilot, urls=urls, notes=notes)
    key_hex = None
    if args.signing != "off":
        from gcs_formation.mavlink.signing import write_key_file

        key = write_key_file(out / "signing.key")
        key_hex = key.secret.hex()
        station = dict(raw.get("station") or {})
        station["signing"] = {"mode": args.signing, "key_file": "signing.key"}
        raw["station"] = station
        notes.append(f"signing: {args.signing}, a new key in {out / 'signing.key'} "
                     "(the emulator signs and requires it too)")
    for line in notes:
        print(f"gcs-formation: demo: {line}", file=sys.stderr, flush=True)
    if args.distributed or args.bridged or args.broker_latency_ms:
        if not args.distributed:
            raise GcsError("--bridged and --broker-latency-ms go with --distributed")
        if args.signing != "off" or args.mqtt is not None or args.compare:
            raise GcsError("--distributed: --signing, --mqtt and --compare are not supported "
                           "(the demo starts its own broker; compare with a plain demo run)")
        if not (args.broker_latency_ms >= 0 and args.broker_latency_ms < 10_000):
            raise GcsError(f"--broker-latency-ms: expected 0 to 10000 (got "
                           f"{args.broker_latency_ms:g})")
        from gcs_formation.cli.demo_distributed import run_distributed

        return run_distributed(args, raw, out, n, udp_ports, tcp_base)
    flight_path.write_text(yaml.safe_dump(raw, sort_keys=False))
    config = load_config(flight_path)
    stack = contextlib.ExitStack()
    with stack:
        if args.mqtt is not None:
            config = demo_mqtt(config, args.mqtt, out, stack)
        return _fly_demo(args, config, out, n, udp_ports, tcp_base, key_hex, live)


def demo_mqtt(config: Any, url: str, out: Path, stack: contextlib.ExitStack) -> Any:
    """``--mqtt URL``: that broker; ``--mqtt`` alone: a local mosquitto (stopped by ``stack``)
    with a station, an ``operator`` (its key in ``out/mqtt/keys``) and a read-only
    ``dashboard``; prints the lines that watch and command the flight."""
    if url:
        return with_mqtt(config, url)
    from gcs_formation.config import MqttConfig
    from gcs_formation.mqtt.auth import write_key_file
    from gcs_formation.mqtt.broker import LocalBroker

    broker = stack.enter_context(LocalBroker(out / "mqtt", operators=["operator"],
                                             dashboards=["dashboard"], verbose=False))
    key = out / "mqtt" / "keys" / "operator.key"
    write_key_file(key)
    root = f"gcs-formation/{config.name}"
    mq = MqttConfig(url=broker.url, host="127.0.0.1", port=broker.port, username="station",
                    password_file=broker.password_file("station"),
                    operators=(("operator", key),))
    say = lambda line: print(f"gcs-formation: demo: {line}", file=sys.stderr,  # noqa: E731
                             flush=True)
    say(f"local mosquitto on {broker.url} (log {broker.log_path}); watch the flight with:")
    print(f"  {broker.sub_command(f'{root}/#')}", file=sys.stderr, flush=True)
    say("command it (signed as 'operator'), e.g.:")
    print(f"  gcs-formation stop --mqtt mqtt://operator@127.0.0.1:{broker.port} --operator "
          f"operator --key-file {key} --password-file {broker.password_file('operator')} "
          f"--topic-root {root}", file=sys.stderr, flush=True)
    return dataclasses.replace(config, station=dataclasses.replace(config.station, mqtt=mq))


def _fly_demo(args: argparse.Namespace, config: Any, out: Path, n: int, udp_ports: list[int],
              tcp_base: int, key_hex: str | None, live: Any = None) -> int:
    origin = config.origin
    home = ((origin.lat_deg, origin.lon_deg, origin.alt_m) if origin is not None
            else (47.397742, 8.545594, 488.0))
    fleet = fleet_for(list(config.names), config.starts_m, autopilot=args.autopilot,
                      home=home, udp_ports=udp_ports, tcp_base=tcp_base, speedup=args.speedup,
                      model=args.model, extra={"ready_after_s": 2.0,
                                               **({"noise": args.noise} if args.noise else {}),
                                               **({"signing_key": key_hex} if key_hex else {})})
    print(f"gcs-formation: demo: starting sim-bridge ({n} x {args.autopilot}, {args.model} "
          f"model, speedup {args.speedup:g})", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    truth_path = out / "truth.npz"
    tlog = tlog_path(args, out / "flight.tlog")
    with EmulatorProcess(fleet, workdir=out, truth=truth_path) as emu:
        try:
            outcome = asyncio.run(fly(config, FlyOptions(hold_s=5.0),
                                      start_alt_m=args.start_alt, speedup=args.speedup,
                                      force=args.force, live_table=not args.no_table,
                                      tlog=tlog, live=live))
        except asyncio.CancelledError:
            print("gcs-formation: interrupted before take-off", file=sys.stderr)
            return 130
    wall = time.monotonic() - t0
    report = outcome.get("report", {})
    report.setdefault("run", {})["wall_s"] = wall
    report["emulator"] = {"autopilot": args.autopilot, "model": args.model,
                          "noise": args.noise or "default",
                          "speedup": args.speedup, "stats": emu.stats_text}
    write_outputs(outcome, report=str(out / "report.json"), plot=str(out / "plot.png"),
                  log=str(out / "flight-log.npz"))
    if emu.stats_text:
        print(emu.stats_text, file=sys.stderr)
    columns: list[tuple[str, dict[str, Any]]] = []
    st = outcome.get("station")
    truth = truth_report(truth_path, st) if st is not None else None
    if truth is not None:
        report["truth_metrics"] = truth
        write_json(out / "report.json", report)
        columns.append(("truth", truth))
    if args.compare:
        offline = offline_report(config, args.autopilot,
                                 report.get("run", {}).get("formation_time_s"))
        write_json(out / "offline-report.json", offline)
        columns.append(("offline", offline))
    print_table(report, columns)
    landed = [r for r in report.get("run", {}).get("vehicles", [])
              if r.get("landed") == "on_ground" and not r.get("armed")]
    print(f"landed and disarmed: {len(landed)}/{n}; wall time {wall:.0f} s; outputs in {out}/")
    if outcome.get("interrupted"):
        return 130
    return 0 if len(landed) == n and report.get("run", {}).get("completed") else 1


def offline_report(config: Any, autopilot: str,
                   formation_time_s: float | None = None) -> dict[str, Any]:
    """The offline simulator flying the station's exact loop for ``autopilot``: the same
    ``LoopSettings`` (``station_settings``, i.e. ``tuning.loop_settings``), the same gains
    (``gains_for_config``) and that autopilot's plant model, over the flight's formation time
    when it is known (the post-avoidance mean runs to the end of the record, so both paths
    must end at the same time), else until settled."""
    from gcs_formation.simulate import run_simulation
    from gcs_formation.station.core import flight_config, station_settings

    cfg = flight_config(config)
    settings = station_settings(config)
    print("gcs-formation: demo: running the offline simulator with the same loop...",
          file=sys.stderr, flush=True)
    timed = formation_time_s is not None and formation_time_s > 0
    result = run_simulation(cfg, dt_s=0.001, settings=settings, autopilot=autopilot,
                            duration_s=float(formation_time_s) if timed else 400.0,
                            stop_when_settled=not timed, settle_hold_s=5.0)
    return result.report()


def truth_report(path: Path, st: Any) -> dict[str, Any] | None:
    """The report's metrics from the emulator's *true* states (``--truth``: positions and
    velocities), with the station's leader reference: what the vehicles really flew, without
    the telemetry's estimate error.

    Each tick's telemetry carries the emulator's simulated time of its sample
    (``LOCAL_POSITION_NED.time_boot_ms``, kept by the flight log): the true state is read at
    exactly that time (``clock: "vehicle"``). Only if some tick has no such time, the
    emulator's clock is taken to differ from the station's by a constant, found as the shift
    that best lays the leader's true track onto its telemetry (``clock: "fitted"``). That
    constant holds only while the emulator keeps up: when it cannot, it runs slower rather
    than jumping (``sim-bridge``'s physics loop), its time falls behind ``speedup ×`` wall
    time and a single shift misplaces every tick after the slip — which at ``--speedup 2``
    on a busy machine happens in most flights."""
    import numpy as np

    from gcs_formation.report import Trajectory, compute_metrics

    traj = getattr(st, "trajectory", None)
    if traj is None or not path.is_file() or path.stat().st_size == 0:
        return None
    try:
        data = np.load(path)
        t_abs = np.asarray(st.log.t)  # station times of the ticks
        homes = {int(s): (float(a), float(b), float(c)) for s, a, b, c in zip(
            data["home_sysid"], data["home_lat_deg"], data["home_lon_deg"], data["home_alt_m"],
            strict=True)}
        n = len(st.members)
        true_pos = []
        for i in range(n):
            sysid = st.config.vehicles[i].sysid
            rows = data["sysid"] == sysid
            ts = data["t_s"][rows]
            ned = np.stack([data["n_m"][rows], data["e_m"][rows], data["d_m"][rows]], axis=1)
            vel = np.stack([data["vn_mps"][rows], data["ve_mps"][rows], data["vd_mps"][rows]],
                           axis=1)
            place = st.frame.place(homes[sysid])
            true_pos.append((ts, place.to_common(ned) - st.shift_m, place.vec_to_common(vel)))
    except (OSError, KeyError, ValueError) as exc:
        print(f"gcs-formation: demo: truth file not usable ({exc})", file=sys.stderr)
        return None

    def resample(ts: np.ndarray, enu: np.ndarray, t: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(t, ts, enu[:, k]) for k in range(3)], axis=1)

    tel0 = traj.positions_m[:, 0, :]
    vt = st.log.vehicle_times_s() if hasattr(st.log, "vehicle_times_s") else None
    extra: dict[str, Any] = {}
    if vt is not None and vt.shape == (len(t_abs), n) and np.isfinite(vt).all():
        at = [vt[:, i] for i in range(n)]
        extra["clock"] = "vehicle"
    else:
        ts0, enu0, _ = true_pos[0]

        def misfit(c: float) -> float:
            return float(np.mean(np.linalg.norm(resample(ts0, enu0, t_abs + c) - tel0, axis=1)))

        coarse = np.arange(ts0[0] - t_abs[0] - 5.0, ts0[-1] - t_abs[0], 0.1)
        if coarse.size == 0:
            return None
        best = min(coarse, key=misfit)
        fine = np.arange(best - 0.15, best + 0.15, 0.001)
        offset = float(min(fine, key=misfit))
        at = [t_abs + offset] * n
        extra.update(clock="fitted", clock_offset_s=offset)
    pos = np.stack([resample(ts, enu, t) for (ts, enu, _), t in zip(true_pos, at, strict=True)],
                   axis=1)
    vel = np.stack([resample(ts, v, t) for (ts, _, v), t in zip(true_pos, at, strict=True)],
                   axis=1)
    cfg = st.config
    true_traj = Trajectory(times_s=traj.times_s, positions_m=pos, leader_pos_m=traj.leader_pos_m,
                           velocities_mps=vel, accels_mps2=traj.accels_mps2,
                           loop_closure=traj.loop_closure)
    out = compute_metrics(
        true_traj, offsets_m=cfg.offsets_m, target_m=cfg.leader_target_m,
        obstacle_centers_m=cfg.obstacles.centers_m, obstacle_radii_m=cfg.obstacles.radii_m,
        influence_m=cfg.gains.d_o, collision_distance_m=cfg.limits.collision_distance_m)
    out.update(extra)
    out["leader_track_misfit_m"] = float(np.mean(np.linalg.norm(pos[:, 0, :] - tel0, axis=1)))
    return out

"""``sim-bridge``: run N emulated PX4 / ArduPilot multicopters speaking MAVLink.

Bad flags or fleet files print one line ``sim-bridge: error: ...`` and exit 2.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import os
import signal
import sys
import threading
import time
from typing import NoReturn

from sim_bridge.errors import SimBridgeError
from sim_bridge.fleet import build_fleet, load_yaml

FAULT_FLAGS = {
    "loss_in": ("--loss-in", "probability of dropping each frame sent to the vehicle"),
    "loss_out": ("--loss-out", "probability of dropping each frame the vehicle sends"),
    "latency_s": ("--latency", "added one-way delay, sim seconds (both directions)"),
    "jitter_s": ("--jitter", "uniform +- spread of the delay, sim seconds (order is kept)"),
    "cut_at_s": ("--cut-at", "sim time at which the link goes dead"),
    "restore_at_s": ("--restore-at", "sim time at which a cut link comes back"),
    "freeze_at_s": ("--freeze-at", "sim time at which the position estimate freezes"),
    "freeze_for_s": ("--freeze-for", "how long the estimate stays frozen (default: for ever)"),
    "jump_at_s": ("--jump-at", "sim time at which the reported position jumps"),
    "jump_for_s": ("--jump-for", "how long the reported position stays offset (default: for "
                                 "ever)"),
    "jump_north_m": ("--jump-north", "the jump's north offset, m"),
    "jump_east_m": ("--jump-east", "the jump's east offset, m"),
    "leave_mode_at_s": ("--leave-mode-at", "sim time from which the vehicle leaves OFFBOARD/"
                                           "GUIDED for its hold mode (once)"),
    "wind_north_mps": ("--wind-north", "steady wind, north component of the air's velocity, "
                                       "m/s"),
    "wind_east_mps": ("--wind-east", "steady wind, east component of the air's velocity, m/s"),
    "gust_std_mps": ("--gust", "gusts: rms per horizontal axis, m/s"),
    "battery_at_s": ("--battery-at", "sim time at which the battery drops to --battery-pct"),
    "battery_pct": ("--battery-pct", "remaining charge after --battery-at, percent"),
    "home_up_m": ("--home-up", "HOME_POSITION reported this many m above the vehicle until "
                               "it first arms"),
}


class _OneLineParser(argparse.ArgumentParser):
    """argparse without the usage dump on a bad flag: one line, exit status 2 (as for a bad
    fleet file), the usage stays one ``--help`` away."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def make_parser() -> argparse.ArgumentParser:
    p = _OneLineParser(prog="sim-bridge", description=__doc__.splitlines()[0])
    p.add_argument("--vehicles", type=int, help="number of vehicles (default 1)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), help="personality (default px4)")
    p.add_argument("--link", choices=("udp", "tcp"),
                   help="endpoint style (default: udp for px4, tcp for ardupilot)")
    p.add_argument("--home", help="LAT,LON,ALT of vehicle 0's home (default: the SITL default)")
    p.add_argument("--offset-step", type=float, dest="offset_step_m",
                   help="metres east between consecutive vehicles' homes (default 2)")
    p.add_argument("--fleet", help="fleet YAML (flags override its top-level keys)")
    p.add_argument("--speedup", type=float, help="simulated time runs K x wall time (default 1)")
    p.add_argument("--model", choices=("calibrated", "ideal"), help="physics response model")
    p.add_argument("--noise", choices=("none", "sitl"),
                   help="estimator noise: none (default, estimate = truth) or sitl")
    p.add_argument("--udp-base", type=int, help="PX4 style: vehicle i sends to udp_base+i")
    p.add_argument("--udp-mode", choices=("send", "serve"),
                   help="UDP: send to udp_base+i (default) or serve: bind a port (0 = free) "
                   "and answer whoever writes to it")
    p.add_argument("--udp-share", type=int, help="serve mode: N vehicles per shared UDP port "
                   "(demultiplexed by sysid; default 0: one port each)")
    p.add_argument("--ports-file", help="write every vehicle's bound port to FILE (JSON) "
                   "before the ready line")
    p.add_argument("--tcp-base", type=int, help="ArduPilot style: vehicle i listens on "
                   "tcp_base+10*i")
    p.add_argument("--host", help="bind address (default 127.0.0.1)")
    p.add_argument("--target-host", help="UDP destination host (default 127.0.0.1)")
    p.add_argument("--ready-after", type=float, dest="ready_after_s",
                   help="sim seconds of boot + GPS/EKF warm-up before arming (default 5)")
    p.add_argument("--physics-hz", type=float, help="internal physics rate (default 100)")
    p.add_argument("--max-stream-hz", type=float,
                   help="cap every telemetry stream at this rate (default: autopilot's rates)")
    p.add_argument("--truth", help="record true states to FILE (.csv or .npz)")
    p.add_argument("--truth-hz", type=float, default=50.0,
                   help="truth sampling rate, sim Hz (default 50)")
    p.add_argument("--signing-key", help="MAVLink 2 signing key, 64 hex digits")
    p.add_argument("--seed", type=int, help="seed for faults and sensor noise (default 0)")
    p.add_argument("--duration", type=float, help="stop after this many sim seconds")
    p.add_argument("--fault-vehicles", help="comma-separated sysids the fault flags apply to "
                   "(default: all)")
    for key, (flag, text) in FAULT_FLAGS.items():
        p.add_argument(flag, type=float, dest=key, help=text)
    p.add_argument("--exit-with-parent", action="store_true",
                   help="stop (as on SIGTERM) when the process that started it dies, even "
                        "by SIGKILL, so that a killed test run or station leaves no emulator "
                        "behind")
    p.add_argument("-v", "--verbose", action="store_true", help="log to stderr")
    return p


def config_from_args(args: argparse.Namespace) -> tuple[dict, str | None]:
    cfg: dict = {}
    file = None
    if args.fleet:
        file = args.fleet
        cfg = load_yaml(args.fleet)
    simple = {"vehicles": "count", "autopilot": "autopilot", "link": "link", "home": "home",
              "offset_step_m": "offset_step_m", "speedup": "speedup", "model": "model",
              "udp_base": "udp_base", "tcp_base": "tcp_base", "host": "host",
              "target_host": "target_host", "ready_after_s": "ready_after_s",
              "physics_hz": "physics_hz", "max_stream_hz": "max_stream_hz",
              "signing_key": "signing_key", "seed": "seed", "noise": "noise",
              "udp_mode": "udp_mode", "udp_share": "udp_share"}
    for attr, key in simple.items():
        val = getattr(args, attr)
        if val is not None:
            cfg[key] = val
    if args.vehicles is not None:
        cfg.pop("vehicles", None)
    faults = {k: getattr(args, k) for k in FAULT_FLAGS if getattr(args, k) is not None}
    if faults:
        if args.fault_vehicles:
            try:
                ids = {int(x) for x in args.fault_vehicles.split(",") if x.strip()}
            except ValueError:
                raise SimBridgeError(f"--fault-vehicles: expected sysids like 1,3 "
                                     f"(got {args.fault_vehicles!r})") from None
            n = cfg.get("count", 1) if "vehicles" not in cfg else len(cfg["vehicles"])
            entries = cfg.get("vehicles") or [{} for _ in range(int(n))]
            for i, e in enumerate(entries):
                e = dict(e or {})
                if int(e.get("sysid", i + 1)) in ids:
                    e["faults"] = {**(e.get("faults") or {}), **faults}
                entries[i] = e
            cfg["vehicles"] = entries
        else:
            cfg["faults"] = {**(cfg.get("faults") or {}), **faults}
    return cfg, file


def watch_parent(period_s: float = 0.5) -> None:
    """Send ourselves SIGTERM once our parent is gone (we were re-parented): the server's
    SIGTERM handler then stops cleanly and writes its truth file."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period_s)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        stream=sys.stderr, format="sim-bridge: %(levelname)s %(message)s")
    try:
        cfg, file = config_from_args(args)
        fleet = build_fleet(cfg, file)
        if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
            raise SimBridgeError(f"--duration: expected a positive number (got {args.duration})")
        if not (math.isfinite(args.truth_hz) and args.truth_hz > 0):
            raise SimBridgeError(f"--truth-hz: expected a positive number (got {args.truth_hz})")
        from sim_bridge.server import serve
        if args.exit_with_parent:
            watch_parent()
        return asyncio.run(serve(fleet, truth_path=args.truth, truth_hz=args.truth_hz,
                                 duration_s=args.duration, ports_file=args.ports_file))
    except SimBridgeError as exc:
        print(f"sim-bridge: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())

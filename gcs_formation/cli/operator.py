"""Operator commands: ``status | arm | takeoff [--alt M] | start | stop | land | rtl | abort``,
and ``heartbeat [--every S] [--count N]`` (the operator's sign of life for
``safety.operator_timeout_s``: one request every S seconds until Ctrl-C).

Each talks to a running ``gcs-formation run FILE`` station over its control socket and prints
one line per vehicle (``NAME: ok: detail`` or ``NAME: refused: reason``); ``status`` prints
the status table. Exit status: 0 when every vehicle did it, 1 when any vehicle refused or the
station refused the request (the reason is printed), 2 for a usage error or no station.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from gcs_formation.station.control_socket import ControlClient, default_socket_path
from gcs_formation.station.status import format_table

HELP = {
    "status": "print every vehicle's link, mode, armed, GPS/EKF, battery and the station state",
    "arm": "arm the vehicles",
    "takeoff": "take off to the start slots (start altitude, or --alt M above home)",
    "start": "start the formation: stream setpoints, switch OFFBOARD/GUIDED, fly to the target",
    "stop": "hold the formation in place (the leader reference stops; streaming goes on)",
    "land": "land the vehicles where they are",
    "rtl": "return to launch",
    "abort": "land everything now and stop streaming (safely: the land mode is set first)",
    "heartbeat": "tell the station the operator is there, every --every S seconds until "
                 "Ctrl-C (safety.operator_timeout_s)",
}


def register(subparsers: Any) -> None:
    for name, text in HELP.items():
        p = subparsers.add_parser(name, help=text, description=text)
        p.add_argument("--socket", metavar="PATH", default=None,
                       help=f"the station's control socket (default {default_socket_path()}, "
                            "or $GCS_FORMATION_SOCKET)")
        p.add_argument("--timeout", metavar="S", type=float, default=120.0,
                       help="seconds to wait for the station's answer (default 120)")
        if name == "heartbeat":
            p.add_argument("--every", metavar="S", type=float, default=1.0,
                           help="seconds between heartbeats (default 1)")
            p.add_argument("--count", metavar="N", type=int, default=None,
                           help="stop after N heartbeats (default: until Ctrl-C)")
            p.set_defaults(func=_run_heartbeat, op=name)
            continue
        if name != "status":
            p.add_argument("--vehicle", metavar="NAME", default=None,
                           help="only this vehicle (default: all)")
        if name == "takeoff":
            p.add_argument("--alt", metavar="M", type=float, default=None,
                           help="climb to M metres above home instead of the start slots")
        if name == "status":
            p.add_argument("--json", action="store_true", help="print the raw JSON answer")
        p.set_defaults(func=_run_command, op=name)


def _run_heartbeat(args: argparse.Namespace) -> int:
    """Heartbeats over one connection; exit 0 after ``--count``, 130 on Ctrl-C, 1 when the
    station refuses one (it says why), 2 when there is no station."""
    import math
    import time

    from gcs_formation.errors import GcsError

    if not (math.isfinite(args.every) and args.every > 0):
        raise GcsError(f"--every: expected a positive number of seconds (got {args.every:g})")
    if args.count is not None and args.count < 1:
        raise GcsError(f"--count: expected a positive integer (got {args.count})")
    sent = 0
    with ControlClient(args.socket, timeout_s=args.timeout) as client:
        try:
            while args.count is None or sent < args.count:
                response = client.request("heartbeat")
                sent += 1
                if not response.get("ok"):
                    print(f"station refused heartbeat: {response.get('error')}",
                          file=sys.stderr)
                    return 1
                if args.count is None or sent < args.count:
                    time.sleep(args.every)
        except KeyboardInterrupt:
            return 130
    return 0


def _run_command(args: argparse.Namespace) -> int:
    extra: dict[str, Any] = {}
    if args.op == "takeoff" and args.alt is not None:
        extra["alt_m"] = args.alt
    with ControlClient(args.socket, timeout_s=args.timeout) as client:
        response = client.request(args.op, vehicle=getattr(args, "vehicle", None), **extra)
    return print_response(args.op, response, as_json=getattr(args, "json", False))


def print_response(op: str, response: dict[str, Any], *, as_json: bool = False,
                   out: Any = None) -> int:
    """Print an answer for the operator; return the exit status (0 ok, 1 refused)."""
    out = out if out is not None else sys.stdout
    if as_json:
        import json

        print(json.dumps(response, indent=2), file=out)
        return 0 if response.get("ok") else 1
    if op == "status" and response.get("status"):
        status = response["status"]
        print(f"station: {status.get('state', '?')}", file=out)
        rows = status.get("vehicles", [])
        if rows:
            print(format_table(rows), file=out)
        loop = status.get("loop")
        if loop:
            print(f"loop: {loop.get('achieved_rate_hz', 0):.1f} Hz, "
                  f"overruns {loop.get('overruns', 0)}, "
                  f"jitter p99 {1000 * loop.get('jitter_p99_s', 0):.1f} ms", file=out)
    for r in response.get("results", []):
        word = "ok" if r.get("ok") else "refused"
        detail = r.get("detail") or ""
        print(f"{r.get('vehicle')}: {word}" + (f": {detail}" if detail else ""), file=out)
    if response.get("error"):
        print(f"station refused {op}: {response['error']}", file=sys.stderr)
    return 0 if response.get("ok") else 1

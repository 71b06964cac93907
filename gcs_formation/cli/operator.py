"""Operator commands: ``status | arm | takeoff [--alt M] | start | stop | land | rtl | abort |
retarget X Y Z | reshape FILE``, and ``heartbeat [--every S] [--count N]`` (the operator's
sign of life for ``safety.operator_timeout_s``: one request every S seconds until Ctrl-C).

Each talks to a running station — ``gcs-formation run FILE`` over its control socket, or any
station with ``station.mqtt`` over MQTT (``--mqtt URL --operator ID --key-file FILE``: the
command is signed with the operator's key, docs/mqtt.md) — and prints one line per vehicle
(``NAME: ok: detail`` or ``NAME: refused: reason``); ``status`` prints the status table.
Exit status: 0 when every vehicle did it, 1 when any vehicle refused or the station refused
the request (the reason is printed), 2 for a usage error or no station.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from gcs_formation.operator.control_socket import ControlClient, default_socket_path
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
    "retarget": "send the formation to a new target X Y Z (ENU m, the flight file's frame)",
    "reshape": "move to new formation offsets from FILE (YAML: offsets_m: {NAME: [e, n, u]}), "
               "checked for separation first, blended in smoothly",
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
        if name not in ("status", "retarget", "reshape"):
            p.add_argument("--vehicle", metavar="NAME", default=None,
                           help="only this vehicle (default: all)")
        if name == "retarget":
            for axis in ("x", "y", "z"):
                p.add_argument(axis, metavar=axis.upper(), type=float,
                               help=f"target {'east north up'.split()['xyz'.index(axis)]}, m")
        if name == "reshape":
            p.add_argument("offsets_file", metavar="FILE",
                           help="YAML or JSON: offsets_m: {NAME: [e, n, u], ...} (vehicles "
                                "not named keep their offset)")
        add_mqtt_arguments(p)
        if name == "takeoff":
            p.add_argument("--alt", metavar="M", type=float, default=None,
                           help="climb to M metres above home instead of the start slots")
        if name == "status":
            p.add_argument("--json", action="store_true", help="print the raw JSON answer")
        p.set_defaults(func=_run_command, op=name)


def add_mqtt_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("over MQTT instead of the control socket (docs/mqtt.md)")
    g.add_argument("--mqtt", metavar="URL", default=None,
                   help="the broker, mqtt://[user@]host[:port] (user: default the operator id)")
    g.add_argument("--operator", metavar="ID", default=None, help="your operator id")
    g.add_argument("--key-file", metavar="FILE", default=None,
                   help="your HMAC key (hex, mode 0600)")
    g.add_argument("--password-file", metavar="FILE", default=None,
                   help="your broker password (mode 0600)")
    g.add_argument("--topic-root", metavar="ROOT", default=None,
                   help="the station's topic root (default gcs-formation/<flight name>; "
                        "required unless --flight is given)")
    g.add_argument("--flight", metavar="NAME", default=None,
                   help="the flight name (the root is then gcs-formation/NAME)")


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


def command_args(args: argparse.Namespace) -> dict[str, Any]:
    """The request's ``args`` for ``args.op``."""
    from gcs_formation.errors import GcsError

    extra: dict[str, Any] = {}
    if args.op == "takeoff" and args.alt is not None:
        extra["alt_m"] = args.alt
    if args.op == "retarget":
        target = [args.x, args.y, args.z]
        if not all(math.isfinite(x) for x in target):
            raise GcsError(f"retarget: X Y Z: expected finite numbers (got {target})")
        extra["target_m"] = target
    if args.op == "reshape":
        import yaml

        try:
            with open(args.offsets_file, encoding="utf-8") as f:
                raw = yaml.safe_load(f)
        except OSError as exc:
            raise GcsError(f"{args.offsets_file}: cannot read ({exc.strerror})") from None
        except yaml.YAMLError as exc:
            raise GcsError(f"{args.offsets_file}: not YAML/JSON: "
                           f"{str(exc).splitlines()[0]}") from None
        offs = raw.get("offsets_m") if isinstance(raw, dict) else None
        if not isinstance(offs, dict) or not offs:
            raise GcsError(f"{args.offsets_file}: offsets_m: expected a mapping of vehicle "
                           "name to [e, n, u] metres")
        for name, v in offs.items():
            if (not isinstance(v, list) or len(v) != 3 or not all(
                    isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                    for x in v)):
                raise GcsError(f"{args.offsets_file}: offsets_m.{name}: expected [e, n, u] "
                               f"finite metres (got {v!r})")
        extra["offsets_m"] = {str(k): [float(x) for x in v] for k, v in offs.items()}
    return extra


def _run_command(args: argparse.Namespace) -> int:
    extra = command_args(args)
    vehicle = getattr(args, "vehicle", None)
    if args.mqtt is not None:
        response = _over_mqtt(args, extra, vehicle)
    else:
        with ControlClient(args.socket, timeout_s=args.timeout) as client:
            response = client.request(args.op, vehicle=vehicle, **extra)
    return print_response(args.op, response, as_json=getattr(args, "json", False))


def _over_mqtt(args: argparse.Namespace, extra: dict[str, Any], vehicle: str | None
               ) -> dict[str, Any]:
    import asyncio
    from pathlib import Path

    from gcs_formation.config import mqtt_config
    from gcs_formation.errors import GcsError
    from gcs_formation.mqtt.auth import read_key_file, read_secret_file
    from gcs_formation.mqtt.bridge import tls_context
    from gcs_formation.mqtt.client import send_command

    if not args.operator or not args.key_file:
        raise GcsError("--mqtt needs --operator ID and --key-file FILE (commands are signed)")
    if args.topic_root is None and args.flight is None:
        raise GcsError("--mqtt needs --topic-root ROOT or --flight NAME")
    cfg = mqtt_config(args.mqtt)
    root = (args.topic_root or f"gcs-formation/{args.flight}").strip("/")
    key = read_key_file(Path(args.key_file), args.operator)
    password = (None if args.password_file is None
                else read_secret_file(Path(args.password_file), "--password-file"))
    ack = asyncio.run(send_command(
        cfg.host, cfg.port, username=cfg.username or args.operator, password=password,
        operator=args.operator, key=key, topic_root=root, cmd=args.op, args=extra,
        vehicle=vehicle, timeout_s=args.timeout, tls=tls_context(cfg)))
    if not ack.get("accepted", True):
        # Authentication refused it: nothing ran. Say why in the station's words.
        ack["error"] = f"rejected ({ack.get('reason')}): {ack.get('error') or 'not executed'}"
    return ack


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

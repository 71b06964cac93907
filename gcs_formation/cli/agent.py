"""``gcs-formation agent --vehicle NAME FILE``: one vehicle's formation loop (distributed mode).

Opens that vehicle's MAVLink link (its ``url`` in FILE), hears its neighbours' states and the
leader reference on the MQTT broker (``station.mqtt`` in FILE, or ``--mqtt URL``), flies the
same law and safety rules as the central station for its own vehicle, and takes the signed
operator commands (arm, takeoff, start, stop, land, rtl, abort, retarget, reshape) from the
flight's command topics. docs/distributed.md.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
from pathlib import Path
from typing import Any

from gcs_formation.cli.fly import check_numbers, with_mqtt
from gcs_formation.config import load_config
from gcs_formation.errors import GcsError
from gcs_formation.station.core import DEFAULT_START_ALT_M


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("agent", help="fly one vehicle of a formation, its neighbours' "
                              "states over MQTT (the distributed mode)",
                              description=(__doc__ or "").replace("``", ""))
    p.add_argument("file", metavar="FILE", help="flight YAML (the whole fleet, with origin)")
    p.add_argument("--vehicle", metavar="NAME", required=True,
                   help="the vehicle of FILE this agent flies")
    p.add_argument("--mqtt", metavar="URL", default=None,
                   help="the broker, mqtt://[user@]host[:port] (overrides station.mqtt.url; "
                        "the user defaults to the vehicle's name)")
    p.add_argument("--password-file", metavar="PATH", default=None,
                   help="the broker password (overrides station.mqtt.password_file)")
    p.add_argument("--reference-from", metavar="NAME", default=None,
                   help="the vehicle whose agent publishes the leader reference (default: the "
                        "one with a zero offset, else the first)")
    p.add_argument("--neighbours", choices=("all", "topology"), default="all",
                   help="whom to hear: every agent (default: the repulsion and the separation "
                        "check see every vehicle) or the topology's neighbours and the "
                        "reference agent")
    p.add_argument("--start-alt", metavar="M", type=float, default=DEFAULT_START_ALT_M,
                   help=f"fly the scenario this many metres up (default {DEFAULT_START_ALT_M:g};"
                        " every agent of a flight must use the same)")
    p.add_argument("--speedup", metavar="K", type=float, default=1.0,
                   help="station clock K times real time (an emulator with the same --speedup)")
    p.add_argument("--output", metavar="DIR", default=None,
                   help="write DIR/NAME.npz (the flight as this agent saw it) and DIR/NAME.json "
                        "at exit")
    p.add_argument("--exit-when-landed", action="store_true",
                   help="exit once the vehicle has flown, landed and disarmed (default: run "
                        "until SIGINT/SIGTERM)")
    p.set_defaults(func=run_agent_cli, force=False)


def agent_config(args: argparse.Namespace) -> Any:
    """FILE with ``--mqtt`` and ``--password-file`` applied; the username defaults to the
    vehicle's name (the broker's ACL lets an agent write only its own topics)."""
    config = with_mqtt(load_config(args.file), args.mqtt)
    mq = config.station.mqtt
    if mq is None:
        raise GcsError(f"{args.file}: an agent needs a broker: station.mqtt in the file or "
                       "--mqtt URL")
    changes: dict[str, Any] = {}
    if args.password_file is not None:
        changes["password_file"] = Path(args.password_file)
    if mq.username is None:
        changes["username"] = args.vehicle
    if changes:
        mq = dataclasses.replace(mq, **changes)
        config = dataclasses.replace(config, station=dataclasses.replace(config.station,
                                                                         mqtt=mq))
    return config


def run_agent_cli(args: argparse.Namespace) -> int:
    from gcs_formation.agent.bridge import run_agent

    check_numbers(args)
    config = agent_config(args)
    if args.vehicle not in config.names:
        raise GcsError(f"{args.file}: no vehicle named {args.vehicle!r} (vehicles: "
                       f"{', '.join(config.names)})")
    return asyncio.run(run_agent(
        config, args.vehicle, reference_from=args.reference_from, neighbours=args.neighbours,
        speedup=args.speedup, start_alt_m=args.start_alt,
        output=None if args.output is None else Path(args.output),
        exit_when_landed=args.exit_when_landed))

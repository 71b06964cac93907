"""``gcs-formation run FILE``: keep a station up and serve the operator's control socket.

Connects every vehicle (live status table), then waits for the operator's commands
(``gcs-formation status | arm | takeoff | start | stop | land | rtl | abort``) on a local Unix
socket (``--socket``, ``station.control_socket`` in the YAML, or the default path). Ctrl-C or
SIGTERM: every airborne vehicle holds, then lands, and the station exits.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import sys
from pathlib import Path
from typing import Any

from gcs_formation.cli.fly import (
    _Signals,
    add_flight_arguments,
    add_mqtt_argument,
    check_numbers,
    default_tlog,
    mqtt_bridge,
    preflight,
    tlog_path,
    with_mqtt,
)
from gcs_formation.config import FlightConfig, load_config
from gcs_formation.errors import GcsError
from gcs_formation.live.attach import LiveOptions, live_options, live_views, term_view
from gcs_formation.operator.commands import Operator
from gcs_formation.operator.control_socket import ControlServer, default_socket_path
from gcs_formation.station import mission
from gcs_formation.station.clock import StationClock
from gcs_formation.station.core import Station


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("run", help="keep a station up and serve the operator commands "
                              "on a local control socket",
                              description=(__doc__ or "").replace("``", ""))
    p.add_argument("file", metavar="FILE", help="flight YAML (vehicles with url/sysid)")
    add_flight_arguments(p)
    p.add_argument("--socket", metavar="PATH", default=None,
                   help="control socket path (default: station.control_socket, else "
                        f"{default_socket_path()})")
    add_mqtt_argument(p)
    p.set_defaults(func=run_station)


def run_station(args: argparse.Namespace) -> int:
    check_numbers(args)
    config = with_mqtt(load_config(args.file), args.mqtt)
    path = Path(args.socket or config.station.control_socket or default_socket_path())
    try:
        asyncio.run(serve(config, path, start_alt_m=args.start_alt, speedup=args.speedup,
                          force=args.force, live_table=not args.no_table,
                          tlog=tlog_path(args, default_tlog(config)),
                          live=live_options(args)))
    except asyncio.CancelledError:
        return 130
    return 0


async def serve(config: FlightConfig, path: Path, *, start_alt_m: float, speedup: float,
                force: bool = False, live_table: bool = True,
                tlog: Path | None = None, live: LiveOptions | None = None) -> None:
    term = term_view(live)
    out = term.out if term is not None else sys.stderr
    preflight(config, force=force, out=out)
    me = asyncio.current_task()
    assert me is not None
    signals = _Signals(asyncio.get_running_loop(), me)
    try:
        st = Station(config, clock=StationClock(speedup), start_alt_m=start_alt_m, out=out,
                     live_table=live_table and term is None, tlog=tlog)
        # One handler for every way in (the socket, MQTT, the page): one step at a time.
        operator = Operator(st)
        async with live_views(st, operator, live, term, out), st:
            st.watch_operator()
            # The bridge outlives the control socket: dashboards watch the landing too.
            async with mqtt_bridge(st, operator):
                try:
                    async with ControlServer(path, operator):
                        st.note(f"station ready: {len(st.members)} vehicles; control socket "
                                f"{path}")
                        await asyncio.Event().wait()  # until SIGINT/SIGTERM cancels us
                except asyncio.CancelledError:
                    if me.uncancel() > 0 and not signals.count:
                        raise
                    st.note("stopping: airborne vehicles hold, then land")
                    try:
                        await mission.safe_end(st)
                        await mission.wait_landed(st, timeout_s=120.0)
                    except asyncio.CancelledError:
                        me.uncancel()
                        with contextlib.suppress(GcsError, TimeoutError):
                            await asyncio.wait_for(mission.abort(st), timeout=10)
                    except GcsError as exc:
                        st.note(f"while landing: {exc}")
    finally:
        signals.remove()

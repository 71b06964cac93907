"""``gcs-formation replay LOG --web [HOST:]PORT``: play a recorded flight (``.tlog``) through
the live view's page, with pause, speed and seek (docs/live-view.md#replay).

The log alone is enough (the flight file is embedded in it). The page is read-only: its
controls move the replay, never a vehicle. Ctrl-C stops the server.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import sys
from typing import Any

from gcs_formation.errors import GcsError


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("replay", help="play a recorded flight (.tlog) through the live "
                              "view's page", description=(__doc__ or "").replace("``", ""))
    p.add_argument("log", metavar="LOG", help="the flight's .tlog (fly / demo / run --tlog)")
    p.add_argument("--web", metavar="[HOST:]PORT", required=True,
                   help="serve the page on PORT, bound to 127.0.0.1 unless HOST is given (0: "
                        "a free port)")
    p.add_argument("--speed", metavar="K", type=float, default=1.0,
                   help="replay speed, K times as fast as flown (default 1; the page changes it)")
    p.add_argument("--paused", action="store_true", help="start paused")
    p.set_defaults(func=run_replay)


def run_replay(args: argparse.Namespace) -> int:
    from gcs_formation.live.replay import ReplaySource, check_speed
    from gcs_formation.live.web import parse_web_address

    host, port = parse_web_address(args.web)
    try:
        check_speed(args.speed)
    except GcsError as exc:
        raise GcsError(f"--speed: {exc}") from None
    source = ReplaySource(args.log, speed=args.speed, paused=args.paused)
    print(f"gcs-formation: replay: {args.log}: {source.config.name}, "
          f"{len(source.names)} vehicles, {source.duration_s:.1f} s recorded, "
          f"{len(source.events)} events", file=sys.stderr, flush=True)
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(_serve(source, host, port))
    return 0


async def _serve(source: Any, host: str, port: int) -> None:
    from gcs_formation.live.web import WebView

    say = lambda line: print(f"gcs-formation: {line}", file=sys.stderr,  # noqa: E731
                             flush=True)
    async with WebView(source, host=host, port=port, say=say):
        await asyncio.Event().wait()   # until Ctrl-C / SIGTERM

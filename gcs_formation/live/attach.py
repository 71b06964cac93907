"""The live views of ``fly``, ``run`` and ``demo``: their flags and how a station gets them."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any, TextIO

from gcs_formation.errors import GcsError

TOKEN_ENV = "GCS_FORMATION_WEB_TOKEN"
#: States in which the station cannot take a page's command yet.
NOT_READY = ("idle", "connecting")


@dataclass(frozen=True)
class LiveOptions:
    """``web``: (host, port) to serve the page on (None: no page); ``token``: enables the
    page's commands; ``term``: the rich terminal view."""

    web: tuple[str, int] | None = None
    token: str | None = None
    term: bool = False


def add_live_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--web", metavar="[HOST:]PORT", default=None,
                   help="serve the live view (a web page: map, plots, status, events) on "
                        "PORT, bound to 127.0.0.1 unless HOST is given; 0 picks a free port "
                        "(docs/live-view.md)")
    p.add_argument("--web-token", metavar="TOKEN", default=None,
                   help="let the page send commands (arm, takeoff, stop, start, land, rtl, "
                        f"abort: those the station takes) carrying this token (also "
                        f"${TOKEN_ENV}); without one the page is read-only")


def live_options(args: argparse.Namespace) -> LiveOptions:
    """The options from the parsed flags (one-line ``GcsError`` on a bad ``--web``)."""
    from gcs_formation.live.term import wanted
    from gcs_formation.live.web import parse_web_address

    web = getattr(args, "web", None)
    token = getattr(args, "web_token", None) or os.environ.get(TOKEN_ENV) or None
    if token is not None and web is None:
        raise GcsError("--web-token: only with --web [HOST:]PORT (the token enables the "
                       "page's commands)")
    if token is not None and len(token) < 8:
        raise GcsError("--web-token: expected at least 8 characters (a guessable token lets "
                       "anyone who reaches the port command the vehicles)")
    return LiveOptions(web=None if web is None else parse_web_address(web), token=token,
                       term=wanted(bool(getattr(args, "no_table", False))))


def term_view(opts: LiveOptions | None) -> Any:
    """The terminal view for these options (None: plain lines)."""
    if opts is None or not opts.term:
        return None
    from gcs_formation.live.term import TermView

    return TermView()


class _GuardedOperator:
    """The station's command handler, refusing while the station still connects (the page is
    up from the start; MQTT and the control socket only once connected)."""

    def __init__(self, st: Any, operator: Any):
        self.st = st
        self.operator = operator
        #: The commands this station takes (``fly`` / ``demo``: the mission's own subset).
        self.allowed = tuple(getattr(operator, "allowed", ()))

    async def __call__(self, req: dict[str, Any]) -> dict[str, Any]:
        if self.st.state in NOT_READY:
            raise GcsError(f"the station is still {self.st.state}: commands are taken once "
                           "every vehicle is connected")
        return dict(await self.operator(req))


@contextlib.asynccontextmanager
async def live_views(st: Any, operator: Any, opts: LiveOptions | None, term: Any,
                     out: TextIO | None = None) -> AsyncIterator[None]:
    """Show ``st`` (a ``Station``, not yet entered: the views show the connection too) in the
    terminal view ``term`` (from :func:`term_view`, or None) and on the web page of ``opts``
    while the block runs."""
    async with contextlib.AsyncExitStack() as stack:
        if term is not None:
            term.attach(st)
            await stack.enter_async_context(term)
        if opts is not None and opts.web is not None:
            from gcs_formation.live.view import LiveSource
            from gcs_formation.live.web import WebView

            dest = out if out is not None else sys.stderr
            say = lambda line: print(f"gcs-formation: {line}", file=dest,  # noqa: E731
                                     flush=True)
            source = LiveSource(st, _GuardedOperator(st, operator))
            await stack.enter_async_context(WebView(source, host=opts.web[0], port=opts.web[1],
                                                    token=opts.token, say=say))
        yield

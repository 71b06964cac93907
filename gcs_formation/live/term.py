"""The terminal view (rich): a live table per vehicle and a one-line formation summary, redrawn
in place; the station's progress lines scroll above it.

Drawn by an asyncio task (rich's own refresh thread is not used: the station has no I/O
threads), from the same frames as the web page (``live.view``). Shown by ``fly``, ``run`` and
``demo`` when both stdout and stderr are terminals and ``--no-table`` is not given; otherwise
the plain progress lines are printed as before.
"""

from __future__ import annotations

import asyncio
import contextlib
import sys
from typing import Any, TextIO

from gcs_formation.live.view import ALERT_KINDS, LiveSource

REFRESH_S = 0.25


def wanted(no_table: bool = False) -> bool:
    """Whether ``fly`` / ``run`` / ``demo`` show the terminal view."""
    return not no_table and sys.stdout.isatty() and sys.stderr.isatty()


def _f(x: Any, nd: int = 2, unit: str = "") -> str:
    return "-" if x is None else f"{x:.{nd}f}{unit}"


def render(frame: dict[str, Any] | None, alert: str | None = None) -> Any:
    """The view of one frame (a rich renderable): the table and the summary line."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    table = Table(expand=False, pad_edge=False, header_style="bold", box=None)
    for head, justify in (("VEHICLE", "left"), ("STATE", "left"), ("MODE", "left"),
                          ("ARMED", "left"), ("LINK", "right"), ("BATT", "right"),
                          ("ERROR", "right"), ("NEAREST", "left"),
                          ("OBSTACLE", "right")):
        table.add_column(head, justify=justify)  # type: ignore[arg-type]
    if frame is None:
        return Group(table, Text("waiting for the station...", style="dim"))
    for v in frame["vehicles"]:
        age = v.get("link_age_s")
        stale = age is None or age > 0.5
        armed = v.get("armed")
        near = v.get("nearest_vehicle")
        style = "red" if v.get("state") in ("lost", "out", "held") else None
        table.add_row(
            v["vehicle"], str(v.get("state") or "-"), str(v.get("mode") or "-"),
            "-" if armed is None else ("yes" if armed else "no"),
            Text(_f(age, 2, " s"), style="red" if stale else ""),
            _f(v.get("battery_pct"), 0, " %"), _f(v.get("formation_error_m"), 3, " m"),
            "-" if near is None else f"{near} {_f(v.get('nearest_vehicle_m'))} m",
            _f(v.get("clearance_m"), 2, " m"), style=style)
    f = frame["formation"]
    line = (f"{f.get('phase')}  t {_f(f.get('t_s'), 1, ' s')}  "
            f"{f.get('in_formation')}/{f.get('vehicles')} in formation  error max "
            f"{_f(f.get('formation_error_max_m'), 3, ' m')}  min separation "
            f"{_f(f.get('min_separation_m'), 2, ' m')}  clearance "
            f"{_f(f.get('min_clearance_m'), 2, ' m')}")
    if f.get("loop_rate_hz"):
        line += f"  loop {_f(f.get('loop_rate_hz'), 1, ' Hz')}"
    parts: list[Any] = [table, Text(line, style="bold")]
    if alert:
        parts.append(Text(alert, style="bold red"))
    return Group(*parts)


class _Lines:
    """A text stream for the station's progress lines that prints them above the live view
    (rich's console keeps the view at the bottom)."""

    def __init__(self, console: Any):
        self.console = console
        self._buf = ""

    def write(self, text: str) -> int:
        self._buf += text
        while "\n" in self._buf:
            line, self._buf = self._buf.split("\n", 1)
            self.console.print(line, markup=False, highlight=False, soft_wrap=True)
        return len(text)

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return False   # the station's own connect table stays off: this view shows it


class TermView:
    """An async context manager: redraws the view of ``st`` every ``REFRESH_S`` until exit.
    :attr:`out` is the stream to give the station for its progress lines."""

    def __init__(self, stream: TextIO | None = None):
        from rich.console import Console

        self.console = Console(file=stream or sys.stderr, force_terminal=True)
        self.out = _Lines(self.console)
        self._live: Any = None
        self._task: asyncio.Task[None] | None = None
        self._source: LiveSource | None = None
        self._alert: str | None = None

    def attach(self, st: Any) -> None:
        """Start showing ``st`` (a ``Station``, entered or not)."""
        self._source = LiveSource(st)

    async def __aenter__(self) -> TermView:
        from rich.live import Live

        self._live = Live(render(None), console=self.console, auto_refresh=False,
                          transient=False, redirect_stdout=False, redirect_stderr=False)
        self._live.start()
        self._task = asyncio.create_task(self._draw(), name="terminal view")
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        with contextlib.suppress(Exception):
            self._redraw()
        self._live.stop()
        if self._source is not None:
            self._source.close()

    def _redraw(self) -> None:
        src = self._source
        frame = None
        if src is not None:
            for ev in src.events.drain():
                if ev.get("kind") in ALERT_KINDS:
                    self._alert = f"! {ev.get('text')}"
            frame = src.frame()
        self._live.update(render(frame, self._alert), refresh=True)

    async def _draw(self) -> None:
        while True:
            try:
                self._redraw()
            except Exception as exc:  # a drawing bug must never stop the flight
                self.out.write(f"gcs-formation: terminal view failed: {type(exc).__name__}: "
                               f"{exc}\n")
                return
            await asyncio.sleep(REFRESH_S)

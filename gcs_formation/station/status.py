"""The status table: one row per vehicle (link, mode, armed, GPS/EKF, battery, age, formation).

Shared by the live table that ``fly`` / ``run`` show while connecting and by the ``status``
operator command, so both read the same. Rows are plain dicts (they travel as JSON over the
control socket): keys ``vehicle, link, mode, armed, gps, ekf, battery, age_s, in_formation,
state``; a missing key prints as ``-``. :func:`status_rows` builds them from the station's
members, :func:`link_stats` the report's per-link counts.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Sequence
from typing import Any, TextIO

COLUMNS: tuple[tuple[str, str], ...] = (
    ("vehicle", "VEHICLE"),
    ("link", "LINK"),
    ("mode", "MODE"),
    ("armed", "ARMED"),
    ("gps", "GPS"),
    ("ekf", "EKF"),
    ("battery", "BATT"),
    ("age_s", "AGE"),
    ("in_formation", "FORM"),
    ("state", "STATE"),
)


def _cell(key: str, value: Any) -> str:
    if value is None:
        return "-"
    if key == "armed" or key == "in_formation":
        return "yes" if value else "no"
    if key == "age_s":
        return f"{value:.2f}s" if isinstance(value, int | float) else str(value)
    if key == "battery" and isinstance(value, int | float):
        return f"{value:.0f}%"
    return str(value)


#: Shown only when the rows carry it (``station.signing.mode: require``): telemetry packets
#: dropped by the signing check so far.
SIGNING_COLUMN = ("signing_rejected", "SIG-DROPPED")


def columns(rows: Sequence[dict[str, Any]]) -> tuple[tuple[str, str], ...]:
    """The table's columns for ``rows``."""
    if any(SIGNING_COLUMN[0] in r for r in rows):
        return (*COLUMNS, SIGNING_COLUMN)
    return COLUMNS


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """Fixed-width text table of ``rows`` (no trailing newline)."""
    cols = columns(rows)
    cells = [[_cell(k, row.get(k)) for k, _ in cols] for row in rows]
    heads = [h for _, h in cols]
    widths = [max([len(h)] + [len(c[i]) for c in cells]) for i, h in enumerate(heads)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(heads, widths, strict=True)).rstrip()]
    for c in cells:
        lines.append("  ".join(x.ljust(w) for x, w in zip(c, widths, strict=True)).rstrip())
    return "\n".join(lines)


class LiveTable:
    """Shows the table while vehicles connect.

    On a terminal it redraws in place (ANSI cursor-up); otherwise (a log file, a pipe, a test)
    it prints a vehicle's row as a plain line only when that row changed, so logs stay short
    and readable.
    """

    def __init__(self, stream: TextIO | None = None, *, tty: bool | None = None):
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self._drawn_lines = 0
        self._last: dict[str, str] = {}

    def update(self, rows: Sequence[dict[str, Any]]) -> None:
        if self.tty:
            text = format_table(rows)
            if self._drawn_lines:
                self.stream.write(f"\x1b[{self._drawn_lines}F\x1b[J")
            self.stream.write(text + "\n")
            self._drawn_lines = text.count("\n") + 1
        else:
            cols = columns(rows)
            for row in rows:
                # Age changes every redraw: leave it out of the change test.
                key = str(row.get("vehicle"))
                line = "  ".join(
                    f"{h.lower()}={_cell(k, row.get(k))}" for k, h in cols if k != "age_s"
                )
                if self._last.get(key) != line:
                    self._last[key] = line
                    self.stream.write(line + "\n")
        self.stream.flush()

    def finish(self) -> None:
        """Stop redrawing: later output goes below the table."""
        self._drawn_lines = 0


def status_rows(members: Sequence[Any], *, config: Any, clock: Any, loop: Any,
                links: dict[str, Any], age_s: Callable[[Any], float | None]
                ) -> list[dict[str, Any]]:
    """One row per member (``fleet.Member``): its link (``lost`` after 3 s without a
    HEARTBEAT), mode, armed, GPS, EKF origin, battery, telemetry age (``age_s(m)``, station s),
    whether ``loop`` has it in the formation, its state, and with ``station.signing.mode:
    require`` the telemetry its link (``links[url]``) dropped for its signature."""
    rows = []
    for i, m in enumerate(members):
        tel = m.telemetry
        age = age_s(m)
        hb_age = (None if tel.status is None else
                  clock.now_s() - clock.from_monotonic(tel.status.received_s))
        link = ("waiting" if tel.status is None else
                "lost" if hb_age is not None and hb_age > 3.0 else "ok")
        gps = None
        if tel.health is not None and tel.health.gps_ok is not None:
            gps = "ok" if tel.health.gps_ok else "bad"
        ekf = "origin" if tel.origin is not None else ("no-origin" if tel.status else None)
        batt = tel.battery.remaining_pct if tel.battery is not None else None
        active = bool(loop.active[i]) if loop is not None else None
        row = {"vehicle": m.name, "link": link, "mode": tel.mode, "armed": tel.armed,
               "gps": gps, "ekf": ekf, "battery": batt, "age_s": age,
               "in_formation": active, "state": m.state,
               "landed": tel.landed.state if tel.landed is not None else None}
        if config.station.signing.mode == "require":
            v = config.vehicles[m.index]
            lk = links.get(v.url)
            row["signing_rejected"] = (sum(lk.signing_rejected(v.sysid).values())
                                       if lk is not None else 0)
        rows.append(row)
    return rows


def link_stats(links: dict[str, Any]) -> dict[str, Any]:
    """Packets received / lost / dropped per link (``links``: URL → ``Link``), for the
    report."""
    out = {}
    for url, link in links.items():
        s = link.stats()
        out[url] = dataclasses.asdict(s) if dataclasses.is_dataclass(s) else dict(s)
    return out

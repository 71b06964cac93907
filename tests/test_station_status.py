"""The status table: fixed columns, redraw on a terminal, plain changed lines otherwise."""

from __future__ import annotations

import io

from gcs_formation.station.status import LiveTable, format_table

ROW = {"vehicle": "a", "link": "ok", "mode": "GUIDED", "armed": True, "gps": "ok",
       "ekf": "origin", "battery": 87.4, "age_s": 0.012, "in_formation": True, "state": "ready"}


def test_table_columns_and_cells() -> None:
    text = format_table([ROW, {"vehicle": "b", "link": "waiting"}])
    head, a, b = text.splitlines()
    assert head.split() == ["VEHICLE", "LINK", "MODE", "ARMED", "GPS", "EKF", "BATT", "AGE",
                            "FORM", "STATE"]
    assert a.split() == ["a", "ok", "GUIDED", "yes", "ok", "origin", "87%", "0.01s", "yes",
                         "ready"]
    assert b.split() == ["b", "waiting", "-", "-", "-", "-", "-", "-", "-", "-"]


def test_plain_lines_only_when_a_row_changes() -> None:
    out = io.StringIO()
    table = LiveTable(out, tty=False)
    table.update([ROW])
    table.update([dict(ROW, age_s=0.5)])  # only the age changed: nothing new
    table.update([dict(ROW, mode="LAND")])
    lines = out.getvalue().splitlines()
    assert len(lines) == 2
    assert "mode=GUIDED" in lines[0] and "mode=LAND" in lines[1]
    assert "\x1b" not in out.getvalue()


def test_terminal_redraws_in_place() -> None:
    out = io.StringIO()
    table = LiveTable(out, tty=True)
    table.update([ROW])
    table.update([dict(ROW, armed=False)])
    text = out.getvalue()
    assert text.count("VEHICLE") == 2
    assert "\x1b[2F\x1b[J" in text  # cursor up over the two drawn lines, clear below

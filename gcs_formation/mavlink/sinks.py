"""Where the many-vehicle fast path puts positions: a row of a shared table per system.

A :class:`PositionSink` is one system's row (``Link.add_position_sink``); a :class:`SinkPlan`
is what the C walk (``codec.PeerCodec.walk_into``) needs to write a peer's positions itself:
per sysid the row and the component, for the systems whose route is that peer. A link keeps
one plan per peer and makes it anew whenever a route or a sink changes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(eq=False)
class PositionSink:
    """Where a system's LOCAL_POSITION_NED goes on the many-vehicle fast path: row ``row`` of
    ``table`` (a ``batch.PositionTable``, written once per datagram for all its rows), then
    ``written(received_s)`` tells the system's listener; ``superseded()`` counts a sample
    that a later one of the same datagram replaced before it was written."""

    compid: int
    table: Any
    row: int
    written: Callable[[float], None]
    superseded: Callable[[], None]


class SinkPlan:
    """The C walk's view of one peer's sinks (see the module docstring). ``data`` and
    ``counts`` are the table's arrays, None when the sinks write to more than one table (then
    the Python walk sorts them out)."""

    __slots__ = ("by_sysid", "compids", "counts", "data", "key", "rows")

    def __init__(self, key: tuple[int, int], sinks: dict[int, PositionSink],
                 routes: dict[int, Any], peer: Any):
        self.key = key
        mine = {s: k for s, k in sinks.items() if routes.get(s) is peer and 0 < s < 256}
        tables = {id(k.table): k.table for k in sinks.values()}
        rows = np.full(256, -1, dtype="<i4")
        compids = np.zeros(256, dtype=np.uint8)
        for s, k in mine.items():
            rows[s] = k.row
            compids[s] = k.compid
        self.rows = rows.tobytes()
        self.compids = compids.tobytes()
        self.by_sysid = mine
        self.data: np.ndarray | None = None
        self.counts: np.ndarray | None = None
        if len(tables) == 1:
            table = next(iter(tables.values()))
            data, counts = table.data, table.count
            if (data.dtype == np.float64 and data.ndim == 2 and data.shape[1] == 8
                    and data.flags.c_contiguous and counts.dtype == np.int64
                    and counts.shape == (data.shape[0],) and counts.flags.c_contiguous):
                self.data, self.counts = data, counts

"""Many vehicles at once: their positions as arrays, their setpoints packed in one go.

A station flying hundreds of vehicles spends its time in per-vehicle Python, not in the
codec: reading N snapshots, checking N setpoints one by one, building N pymavlink messages.
Two helpers take that out of the tick (MAVLink only, nothing of formations):

- :class:`PositionTable`: every attached vehicle writes its LOCAL_POSITION_NED into one row of
  a shared (n, 8) array as it arrives (``Vehicle.use_table``); a reader takes all n positions,
  velocities, sample times and receive times as array slices, with no object per vehicle.
- :class:`SetpointBatch`: SET_POSITION_TARGET_LOCAL_NED for every vehicle of a batch from
  (n, 3) NED arrays: the frames are built as one numpy structured array (header, payload, and
  the CRC per frame with pymavlink's own fastcrc), then each goes to its vehicle's peer with
  the next sequence number of that peer's codec, through the link's tap (the .tlog). The bytes
  are exactly pymavlink's (tests/test_scale_fastpath.py compares them on real sockets).
  A vehicle whose link signs its packets gets its frame from pymavlink (``Vehicle.
  send_setpoint``): signing is per key and per timestamp, and stays on the one path that
  implements it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from gcs_formation.errors import SafetyError
from gcs_formation.mavlink import autopilots
from gcs_formation.mavlink.codec import _CRC_EXTRA, POSITION_PAYLOAD, mav, stamp_crcs
from gcs_formation.mavlink.vehicle_commands import _T0

_SPT = mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
_SPT_LEN = 53

#: One SET_POSITION_TARGET_LOCAL_NED frame, MAVLink 2, unsigned (fields in wire order; the
#: payload ends with coordinate_frame = 1, never a zero byte, so it is never truncated).
FRAME = np.dtype([
    ("stx", "u1"), ("len", "u1"), ("incompat", "u1"), ("compat", "u1"), ("seq", "u1"),
    ("sysid", "u1"), ("compid", "u1"), ("msgid", "u1", (3,)),
    ("time_boot_ms", "<u4"), ("f", "<f4", (11,)), ("type_mask", "<u2"),
    ("target_system", "u1"), ("target_component", "u1"), ("coordinate_frame", "u1"),
    ("crc", "<u2"),
])
assert FRAME.itemsize == 10 + _SPT_LEN + 2

DATAGRAM_MAX_BYTES = 1400
"""Frames for vehicles behind one peer (a router, a radio) share datagrams up to this size
(under a 1500-byte MTU)."""


class PositionTable:
    """LOCAL_POSITION_NED of ``n`` vehicles, one row each (see the module docstring).

    Columns of :attr:`data`: north, east, down (m), vn, ve, vd (m/s), ``time_boot_ms``, and the
    receive time (``time.monotonic()`` s). A row is NaN until its first message.
    """

    COLS = 8

    def __init__(self, n: int):
        self.data = np.full((n, self.COLS), np.nan)
        self.count = np.zeros(n, dtype=np.int64)

    def write(self, row: int, m: Any, received_s: float) -> None:
        self.data[row] = (m.x, m.y, m.z, m.vx, m.vy, m.vz, m.time_boot_ms, received_s)
        self.count[row] += 1

    def write_samples(self, samples: dict[int, Any], received_s: float) -> None:
        """Rows ``samples.keys()`` from ``codec.PositionSample`` tuples, all received at
        ``received_s`` (their payloads read by numpy in one go: the same float32 values)."""
        rows = np.fromiter(samples.keys(), dtype=np.intp, count=len(samples))
        vals = np.frombuffer(b"".join([s[4] for s in samples.values()]),
                             dtype=POSITION_PAYLOAD)
        d = self.data
        d[rows, 0:6] = vals["pos_vel_ned"]
        d[rows, 6] = vals["time_boot_ms"]
        d[rows, 7] = received_s
        self.count[rows] += 1

    @property
    def pos_ned_m(self) -> np.ndarray:
        return self.data[:, 0:3]

    @property
    def vel_ned_mps(self) -> np.ndarray:
        return self.data[:, 3:6]

    @property
    def time_boot_ms(self) -> np.ndarray:
        return self.data[:, 6]

    @property
    def received_s(self) -> np.ndarray:
        return self.data[:, 7]


class StatusTable:
    """What the many-vehicle loop checks of every vehicle on every tick, kept up to date by
    the vehicles as HEARTBEAT and SYS_STATUS arrive (``Vehicle.use_status_table``): whether
    the last HEARTBEAT shows the mode in which setpoints are obeyed (1, 0; −1 before the
    first), that mode's name, and the battery's charge (percent; NaN: not reported)."""

    def __init__(self, n: int):
        self.setpoint_mode = np.full(n, -1, dtype=np.int8)
        self.mode: list[str | None] = [None] * n
        self.battery_pct = np.full(n, np.nan)


class SetpointBatch:
    """Sends one SET_POSITION_TARGET_LOCAL_NED to each of ``vehicles`` per :meth:`send`."""

    def __init__(self, vehicles: Sequence[Any]):
        self.vehicles = list(vehicles)
        n = len(self.vehicles)
        self._frames = np.zeros(n, dtype=FRAME)
        f = self._frames
        f["stx"] = 0xFD
        f["len"] = _SPT_LEN
        f["msgid"] = (_SPT & 0xFF, (_SPT >> 8) & 0xFF, _SPT >> 16)
        f["target_system"] = [v.sysid for v in self.vehicles]
        f["target_component"] = [v.compid for v in self.vehicles]
        f["coordinate_frame"] = mav.MAV_FRAME_LOCAL_NED
        f["sysid"] = [v.link.sysid for v in self.vehicles]
        f["compid"] = [v.link.compid for v in self.vehicles]
        self._extra = _CRC_EXTRA[_SPT][0]
        #: Frames built by pymavlink instead (a signing link), counted.
        self.slow_sent = 0
        #: Setpoints this batch sent (or the link dropped) per vehicle; each vehicle's
        #: ``stats()`` adds them (one array write per datagram, no call per vehicle).
        self.sent = np.zeros(n, dtype=np.int64)
        self.dropped = np.zeros(n, dtype=np.int64)
        for i, v in enumerate(self.vehicles):
            v.add_setpoint_counts(self.sent, self.dropped, i)
        self._links = list({id(v.link): v.link for v in self.vehicles}.values())
        self._plan_key: Any = None
        self._cached_plan: tuple[list[Any], list[int], list[tuple[Any, str]], bool] = (
            [], [], [], False)
        self._limited = any(v.max_speed_mps is not None or v.max_accel_mps2 is not None
                            for v in self.vehicles)
        inf = float("inf")
        self._max_speed = np.array([inf if v.max_speed_mps is None else v.max_speed_mps
                                    for v in self.vehicles])
        self._max_accel = np.array([inf if v.max_accel_mps2 is None else v.max_accel_mps2
                                    for v in self.vehicles])

    def send(self, rows: np.ndarray, *, pos_ned_m: np.ndarray | None,
             vel_ned_mps: np.ndarray | None, acc_ned_mps2: np.ndarray) -> np.ndarray:
        """Send to the vehicles at ``rows`` (int indices); the arrays are (len(rows), 3) NED.

        Raises ``SafetyError`` (nothing sent) on a non-finite value or a form the autopilot
        mishandles, as ``Vehicle.send_setpoint`` does. Returns a bool per row: False where the
        link dropped it (no route yet, closed).
        """
        rows = np.asarray(rows, dtype=np.intp)
        k = len(rows)
        ok = np.zeros(k, dtype=bool)
        if k == 0:
            return ok
        parts = (pos_ned_m, vel_ned_mps, acc_ned_mps2)
        for label, arr in zip(("position", "velocity", "acceleration"), parts, strict=True):
            if arr is not None and not np.isfinite(arr).all():
                bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
                raise SafetyError(f"{self.vehicles[rows[bad]].name}: refusing setpoint with "
                                  f"{label} {tuple(arr[bad])} (not 3 finite numbers)")
        has = (pos_ned_m is not None, vel_ned_mps is not None, True)
        vehicles = self.vehicles
        rows_l = rows.tolist()
        groups, slow, autopilots_of_rows, full = self._plan(rows, rows_l)
        for ap, name in autopilots_of_rows:   # one verdict per autopilot and form
            ap.check_setpoint(*has, name)
        if self._limited:
            self._check_limits(rows, vel_ned_mps, acc_ned_mps2)
        # Indexing a structured array by a list of rows costs microseconds; all rows in
        # order (the usual tick) is the buffer itself.
        fr = self._frames if full else self._frames[rows]
        fr["time_boot_ms"] = int((time.monotonic() - _T0) * 1000) & 0xFFFFFFFF
        fl = fr["f"]
        fl[:] = 0.0
        if pos_ned_m is not None:
            fl[:, 0:3] = pos_ned_m
        if vel_ned_mps is not None:
            fl[:, 3:6] = vel_ned_mps
        fl[:, 6:9] = acc_ned_mps2
        fr["type_mask"] = autopilots.type_mask(*has)
        size = FRAME.itemsize
        seq = fr["seq"]
        for peer, _link, js in groups:
            # Each peer's frames get that peer's next sequence numbers, in row order.
            first = peer.codec.next_seqs(len(js), size)
            seq[js] = (first + np.arange(len(js))) % 256
        stamp_crcs(fr, size, self._extra)
        per = max(1, DATAGRAM_MAX_BYTES // size)
        for peer, link, js in groups:
            # Several frames per datagram, as a router sends them: a vehicle's MAVLink
            # parser takes a datagram as a byte stream, whatever it holds.
            run = len(js) and js[-1] - js[0] == len(js) - 1   # consecutive rows: slices
            for c in range(0, len(js), per):
                chunk = js[c:c + per]
                data = (fr[chunk[0]:chunk[-1] + 1] if run else fr[chunk]).tobytes()
                sent = peer.write(data)
                if sent and link.tap is not None:
                    for o in range(0, len(data), size):
                        link.tap(data[o:o + size], True)
                if sent:
                    ok[chunk] = True
                    self.sent[rows[chunk]] += 1
                else:
                    for _ in chunk:
                        link.count_dropped()
                    self.dropped[rows[chunk]] += 1
        for j in slow:
            self.slow_sent += 1
            ok[j] = vehicles[rows_l[j]].send_setpoint(
                pos_ned_m=None if pos_ned_m is None else pos_ned_m[j],
                vel_ned_mps=None if vel_ned_mps is None else vel_ned_mps[j],
                acc_ned_mps2=acc_ned_mps2[j])
        return ok

    def _plan(self, rows: np.ndarray, rows_l: list[int]
              ) -> tuple[list[Any], list[int], list[tuple[Any, str]], bool]:
        """The rows grouped by the peer their frames go to (peer, link, positions in rows),
        the positions that pymavlink must build (no route yet, or a signed
        link), one (autopilot, vehicle name) per autopilot among the rows, and whether the
        rows are all rows in order; cached while no link's ``route_epoch`` moves and the rows
        are the same."""
        key = (rows.tobytes(), tuple(link.route_epoch for link in self._links))
        if self._plan_key == key:
            return self._cached_plan
        vehicles = self.vehicles
        by_peer: dict[int, tuple[Any, Any, list[int]]] = {}
        slow: list[int] = []
        for j, i in enumerate(rows_l):
            v = vehicles[i]
            link = v.link
            peer = link.route(v.sysid)
            if peer is None or link._key_for(v.sysid) is not None:
                slow.append(j)  # no route yet (the link decides), or a signed link: pymavlink
                continue
            g = by_peer.get(id(peer))
            if g is None:
                by_peer[id(peer)] = g = (peer, link, [])
            g[2].append(j)
        kinds: dict[str, tuple[Any, str]] = {}
        for i in rows_l:
            kinds.setdefault(vehicles[i].autopilot.name, (vehicles[i].autopilot,
                                                          vehicles[i].name))
        plan = ([(p, link, np.array(js, dtype=np.intp))
                 for p, link, js in by_peer.values()], slow, list(kinds.values()),
                rows_l == list(range(len(vehicles))))
        self._plan_key, self._cached_plan = key, plan
        return plan

    def _check_limits(self, rows: np.ndarray, vel: np.ndarray | None, acc: np.ndarray) -> None:
        """``Vehicle.check_limits`` for every row at once (the first offender raises)."""
        for arr, lim in ((vel, self._max_speed), (acc, self._max_accel)):
            if arr is None:
                continue
            over = np.linalg.norm(arr, axis=1) > lim[rows] * (1 + 1e-9)
            if over.any():
                j = int(np.flatnonzero(over)[0])
                v = self.vehicles[rows[j]]
                v.check_limits(None if vel is None else vel[j], acc[j])

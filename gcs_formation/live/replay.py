"""A recorded flight (``.tlog``) as a source of live-view frames, with pause, speed and seek.

The log is read once (``flightlog.tlog.rebuild`` for the flight file, the header and the
formation's ticks; one more pass here for what a viewer sees between ticks): every vehicle's
LOCAL_POSITION_NED placed in the common frame through its own GPS_GLOBAL_ORIGIN (else
HOME_POSITION), as the station did; its HEARTBEAT (mode, armed) and SYS_STATUS (battery); the
station's own event lines with their times. The replay covers the whole log, from the first
vehicle position to the last record; the leader reference (and so the slots and the formation
error) exists during the formation's ticks only.

The replay clock runs on recorded wall time (1× = as flown); ``t_s`` in its frames is the
station time (``--speedup`` included) mapped from the first tick.

What a tlog does not hold is not shown: the kinds of the events are told from their text
(``safety:`` …), a retarget or reshape moves the target and slots on the page only through the
recorded ticks of the leader, and the vehicles' ``state`` column is the station's phase.
"""

from __future__ import annotations

import asyncio
import bisect
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from gcs_formation.errors import GcsError
from gcs_formation.live.view import History, _r, make_frame, scene

MAX_SPEED = 64.0
HISTORY_STEP_S = 0.1
_WANTED = frozenset({"HEARTBEAT", "LOCAL_POSITION_NED", "GPS_GLOBAL_ORIGIN", "HOME_POSITION",
                     "SYS_STATUS", "STATUSTEXT", "DEBUG_VECT"})


def event_kind(text: str) -> str:
    """The kind of a logged event line (the tlog keeps the text, not the kind)."""
    if text.startswith("safety"):
        return "safety"
    if "out of the formation (telemetry older" in text:
        return "vehicle_lost"
    if " refused" in text or text.startswith("mission failed"):
        return "refused"
    if text.startswith("formation holding"):
        return "formation_hold"
    return "note"


class _Track:
    """One vehicle's samples, in record order: times (Unix s) and values."""

    def __init__(self) -> None:
        self.pos_t: list[float] = []
        self.pos: list[tuple[float, float, float]] = []
        self.vel: list[tuple[float, float, float]] = []
        self.hb_t: list[float] = []
        self.hb: list[tuple[str, bool]] = []
        self.batt_t: list[float] = []
        self.batt: list[float | None] = []


def _at(times: list[float], values: list[Any], t: float) -> tuple[Any, float | None]:
    """The latest value at or before ``t`` and its time (None, None before the first)."""
    k = bisect.bisect_right(times, t) - 1
    if k < 0:
        return None, None
    return values[k], times[k]


class ReplaySource:
    """Frames of a recorded flight at the replay clock (see the module docstring).
    ``speed``: the initial replay speed; ``paused``: start paused."""

    mode = "replay"

    def __init__(self, path: str | Path, *, speed: float = 1.0, paused: bool = False):
        from gcs_formation.flightlog.tlog import rebuild

        check_speed(speed)
        self.path = Path(path)
        rb = rebuild(self.path)
        self.config = rb.config
        self.header = rb.header
        self.shift_m = np.asarray(rb.header.get("shift_m") or [0.0, 0.0, 0.0], dtype=float)
        self.speedup = float(rb.header.get("speedup") or 1.0)
        self.names = list(self.config.names)
        self.offsets_m = np.asarray(self.config.offsets_m, dtype=float)
        self._scene = scene(self.config, self.shift_m)
        self._obstacles = self._scene["obstacles"]
        self._rec_start_s = 0.0   # station time of the formation record's start (rebuild's 0)
        self.tracks, self.events = self._read(rb)
        traj = rb.trajectory
        self.tick_t: list[float] = list(rb.tick_unix_s)
        if traj is not None and len(self.tick_t) == len(traj.times_s):
            self.leader = np.asarray(traj.leader_pos_m) + self.shift_m
            self.tick_station_s = np.asarray(traj.times_s, dtype=float) + self._rec_start_s
            self._tick_metrics(np.asarray(traj.positions_m) + self.shift_m)
        else:
            self.tick_t = []
            self.leader = np.zeros((0, 3))
            self.tick_station_s = np.zeros(0)
        starts = [tr.pos_t[0] for tr in self.tracks if tr.pos_t]
        if not starts:
            raise GcsError(f"{self.path}: no vehicle position in this log: nothing to replay")
        self.t0 = min(starts)
        self.t1 = max(rb.tlog.get("last_unix_s") or self.t0, self.t0)
        self.duration_s = self.t1 - self.t0
        self.speed = float(speed)
        self.paused = paused
        self._pos_s = 0.0
        self._mark: float | None = None   # loop time at which _pos_s was taken (playing)
        self._next_event = 0

    # -- reading ---------------------------------------------------------------------------

    def _read(self, rb: Any) -> tuple[list[_Track], list[dict[str, Any]]]:
        from gcs_formation.frames import CommonFrame
        from gcs_formation.mavlink.autopilots import by_name
        from gcs_formation.mavlink.telemetry import _gps_origin, _home
        from gcs_formation.mavlink.tlog import read_tlog

        vehicles = self.header["vehicles"]
        index = {int(v["sysid"]): i for i, v in enumerate(vehicles)}
        compids = {int(v["sysid"]): int(v.get("compid") or 1) for v in vehicles}
        pilots = [by_name(v.get("autopilot") or "px4") for v in vehicles]
        station = self.header.get("station", {})
        station_id = (int(station.get("sysid", 255)), int(station.get("compid", 190)))
        tracks = [_Track() for _ in vehicles]
        parts: list[dict[str, Any]] = [{"origin": None, "home": None} for _ in vehicles]
        placements: list[Any] = [None] * len(vehicles)
        frame: Any = None
        pending: list[list[tuple[float, tuple[float, ...], tuple[float, ...]]]] = [
            [] for _ in vehicles]
        events: list[dict[str, Any]] = []
        chunks: dict[int, list[bytes]] = {}
        for m in read_tlog(self.path, wanted=_WANTED):
            f = m.fields
            if (m.sysid, m.compid) == station_id:
                if (m.type == "DEBUG_VECT" and not self._rec_start_s
                        and _join_text({}, {"text": f["name"]}) == "rec_start"):
                    self._rec_start_s = f["time_usec"] / 1e6
                elif m.type == "STATUSTEXT":
                    text = _join_text(chunks, f)
                    if text is not None:
                        events.append({"t_unix_s": m.t_s, "kind": event_kind(text),
                                       "vehicle": None, "text": text})
                continue
            i = index.get(m.sysid)
            if i is None or m.compid != compids[m.sysid]:
                continue
            tr = tracks[i]
            if m.type == "LOCAL_POSITION_NED":
                pos, vel = (f["x"], f["y"], f["z"]), (f["vx"], f["vy"], f["vz"])
                if not (all(map(math.isfinite, pos)) and all(map(math.isfinite, vel))):
                    continue
                if placements[i] is None:
                    pending[i].append((m.t_s, pos, vel))   # placed once its origin is known
                    continue
                self._add(tr, placements[i], m.t_s, pos, vel)
            elif m.type in ("GPS_GLOBAL_ORIGIN", "HOME_POSITION") and placements[i] is None:
                (_gps_origin if m.type == "GPS_GLOBAL_ORIGIN" else _home)(
                    parts[i], SimpleNamespace(**f), 0.0)
                if frame is None:
                    frame = CommonFrame(self.config.origin or parts[i]["origin"])
                placements[i] = frame.place(parts[i]["origin"])
                for t, pos, vel in pending[i]:
                    self._add(tr, placements[i], t, pos, vel)
                pending[i].clear()
            elif m.type == "HEARTBEAT":
                armed = bool(int(f["base_mode"]) & 128)
                tr.hb_t.append(m.t_s)
                tr.hb.append((pilots[i].mode_name(int(f["base_mode"]), int(f["custom_mode"])),
                              armed))
            elif m.type == "SYS_STATUS":
                b = int(f["battery_remaining"])
                tr.batt_t.append(m.t_s)
                tr.batt.append(None if b < 0 else float(b))
        return tracks, events

    @staticmethod
    def _add(tr: _Track, placement: Any, t: float, pos: Any, vel: Any) -> None:
        tr.pos_t.append(t)
        tr.pos.append(tuple(float(x) for x in placement.to_common(pos)))
        tr.vel.append(tuple(float(x) for x in placement.vec_to_common(vel)))

    def _tick_metrics(self, pos: np.ndarray) -> None:
        """Per tick (formation record): formation error max, min separation, min clearance."""
        slots = self.leader[:, None, :] + self.offsets_m[None]
        self.tick_err = np.linalg.norm(pos - slots, axis=2).max(axis=1)
        n = pos.shape[1]
        if n > 1:
            d = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=3)
            iu = np.triu_indices(n, 1)
            self.tick_sep = d[:, iu[0], iu[1]].min(axis=1)
        else:
            self.tick_sep = np.full(len(pos), np.nan)
        c = np.asarray([o["center_enu_m"] for o in self._obstacles], dtype=float).reshape(-1, 3)
        if len(c):
            r = np.asarray([o["radius_m"] or 0.0 for o in self._obstacles], dtype=float)
            self.tick_clr = (np.linalg.norm(pos[:, :, None, :] - c[None, None], axis=3)
                             - r[None, None]).min(axis=(1, 2))
        else:
            self.tick_clr = np.full(len(pos), np.nan)

    # -- the replay clock ------------------------------------------------------------------

    def position_s(self) -> float:
        if self._mark is not None and not self.paused:
            now = asyncio.get_running_loop().time()
            self._pos_s += (now - self._mark) * self.speed
            self._mark = now
            if self._pos_s >= self.duration_s:
                self._pos_s = self.duration_s
                self.paused = True   # the end: stays there until seek or play
        elif not self.paused:
            self._mark = asyncio.get_running_loop().time()
        return self._pos_s

    def control(self, msg: dict[str, Any]) -> dict[str, Any]:
        """``{"action": "pause" | "play" | "speed" | "seek", "value": ...}``."""
        action = msg.get("action")
        self.position_s()
        reset = False
        if action == "pause":
            self.paused = True
            self._mark = None
        elif action == "play":
            if self._pos_s >= self.duration_s:
                self._seek(0.0)
                reset = True
            self.paused = False
            self._mark = asyncio.get_running_loop().time()
        elif action == "speed":
            value = msg.get("value")
            try:
                check_speed(value)
            except GcsError as exc:
                return {"ok": False, "error": str(exc)}
            self.speed = float(value)  # type: ignore[arg-type]
        elif action == "seek":
            value = msg.get("value")
            if (isinstance(value, bool) or not isinstance(value, int | float)
                    or not math.isfinite(value)):
                return {"ok": False, "error": f"seek: expected seconds (got {value!r})"}
            self._seek(min(max(float(value), 0.0), self.duration_s))
            reset = True
        else:
            return {"ok": False, "error": f"unknown replay action {action!r} (expected pause, "
                    "play, speed or seek)"}
        return {"ok": True, "reset": reset, "replay": self._status()}

    def _seek(self, pos_s: float) -> None:
        self._pos_s = pos_s
        if not self.paused:
            self._mark = asyncio.get_running_loop().time()
        t = self.t0 + pos_s
        self._next_event = bisect.bisect_right([e["t_unix_s"] for e in self.events], t)

    def _status(self) -> dict[str, Any]:
        return {"position_s": round(self._pos_s, 3), "duration_s": round(self.duration_s, 3),
                "paused": self.paused, "speed": self.speed, "log": self.path.name}

    # -- the source interface --------------------------------------------------------------

    def station_time(self, t_unix: float) -> float:
        if not self.tick_t:
            return t_unix - self.t0
        return float(self.tick_station_s[0] + (t_unix - self.tick_t[0]) * self.speedup)

    def _event(self, e: dict[str, Any]) -> dict[str, Any]:
        return {**e, "t_s": _r(self.station_time(e["t_unix_s"]), 3)}

    def hello(self) -> dict[str, Any]:
        t = self.t0 + self.position_s()
        hist = History()
        if self.tick_t:
            k_end = bisect.bisect_right(self.tick_t, t)
            step = max(1, round(HISTORY_STEP_S / max(self._tick_dt(), 1e-3)))
            for k in range(0, k_end, step):
                hist.samples.append({
                    "t_s": _r(self.station_time(self.tick_t[k]), 3),
                    "leader": [_r(x, 4) for x in self.leader[k]],
                    "err": _r(float(self.tick_err[k]), 4), "sep": _r(float(self.tick_sep[k]), 4),
                    "clr": _r(float(self.tick_clr[k]), 4)})
        for e in self.events[:self._next_event]:
            hist.add_event(self._event(e))
        return {"mode": self.mode, "scene": self._scene, "replay": self._status(),
                "history": {"samples": list(hist.samples), "events": list(hist.events)}}

    def _tick_dt(self) -> float:
        if len(self.tick_t) < 2:
            return HISTORY_STEP_S
        return (self.tick_t[-1] - self.tick_t[0]) / (len(self.tick_t) - 1)

    def frame(self) -> dict[str, Any]:
        t = self.t0 + self.position_s()
        k = bisect.bisect_right(self.tick_t, t) - 1
        in_formation = 0 <= k and t <= self.tick_t[-1] + 0.5
        leader = self.leader[k] if in_formation else None
        vehicles = []
        for i, (name, tr) in enumerate(zip(self.names, self.tracks, strict=True)):
            pos, pt = _at(tr.pos_t, tr.pos, t)
            vel, _ = _at(tr.pos_t, tr.vel, t)
            hb, _ = _at(tr.hb_t, tr.hb, t)
            batt, _ = _at(tr.batt_t, tr.batt, t)
            slot = None if leader is None else leader + self.offsets_m[i]
            err = (None if slot is None or pos is None
                   else float(np.linalg.norm(np.asarray(pos) - slot)))
            vehicles.append({
                "vehicle": name, "t_s": _r(self.station_time(t)), "t_unix_s": round(t, 4),
                "pos_enu_m": None if pos is None else [_r(x, 4) for x in pos],
                "vel_enu_mps": None if vel is None else [_r(x, 4) for x in vel],
                "slot_enu_m": None if slot is None else [_r(x, 4) for x in slot],
                "formation_error_m": _r(err, 4),
                "mode": None if hb is None else hb[0], "armed": None if hb is None else hb[1],
                "battery_pct": batt, "link_age_s": None if pt is None else _r(t - pt),
                "state": "formation" if in_formation else None})
        known = [np.asarray(v["pos_enu_m"]) for v in vehicles if v["pos_enu_m"] is not None]
        errs = [v["formation_error_m"] for v in vehicles if v["formation_error_m"] is not None]
        min_sep = clr = None
        if len(known) > 1:
            p = np.stack(known)
            d = np.linalg.norm(p[:, None] - p[None], axis=2)
            min_sep = float(d[np.triu_indices(len(p), 1)].min())
        if known and self._obstacles:
            c = np.asarray([o["center_enu_m"] for o in self._obstacles], dtype=float)
            r = np.asarray([o["radius_m"] or 0.0 for o in self._obstacles], dtype=float)
            clr = float((np.linalg.norm(np.stack(known)[:, None] - c[None], axis=2)
                         - r[None]).min())
        phase = ("formation" if in_formation else
                 "before formation" if k < 0 and self.tick_t else "after formation")
        formation = {
            "flight": self.config.name, "t_s": _r(self.station_time(t)), "t_unix_s": round(t, 4),
            "phase": phase,
            "leader_pos_enu_m": None if leader is None else [_r(x, 4) for x in leader],
            "target_enu_m": self._scene["target_enu_m"], "obstacles": self._obstacles,
            "vehicles": len(self.names),
            "in_formation": len(self.names) if in_formation else 0,
            "min_separation_m": _r(min_sep, 4), "min_clearance_m": _r(clr, 4),
            "formation_error_max_m": _r(max(errs), 4) if errs else None,
            "loop_rate_hz": None}
        frame = make_frame(vehicles, formation)
        frame["replay"] = self._status()
        return frame

    async def next_event(self) -> dict[str, Any]:
        while True:
            if self._next_event < len(self.events):
                e = self.events[self._next_event]
                if e["t_unix_s"] <= self.t0 + self.position_s():
                    self._next_event += 1
                    return self._event(e)
            await asyncio.sleep(0.05)


def check_speed(value: Any) -> None:
    if (isinstance(value, bool) or not isinstance(value, int | float)
            or not math.isfinite(value) or not 0 < value <= MAX_SPEED):
        raise GcsError(f"replay speed: expected a number in (0, {MAX_SPEED:g}] (got {value!r})")


def _join_text(chunks: dict[int, list[bytes]], f: dict[str, Any]) -> str | None:
    """A station event line from STATUSTEXT chunks (MAVLink 2's ``id`` / ``chunk_seq``): the
    text once its last (short) chunk is in, else None."""
    raw = f["text"]
    piece = (bytes(raw) if isinstance(raw, bytes | bytearray) else str(raw).encode())
    piece = piece.rstrip(b"\x00")
    tid = int(f.get("id") or 0)
    if tid == 0:
        return piece.decode("utf-8", "replace")
    chunks.setdefault(tid, []).append(piece)
    if len(piece) < 50:
        return b"".join(chunks.pop(tid)).decode("utf-8", "replace")
    return None

"""The station's flight as a ``.tlog``: written while flying, rebuilt into a report afterwards.

Written (:class:`FlightRecorder`): every MAVLink frame in and out (the links' tap), and the
station's own records from its sysid/compid, never sent (``gcs_formation.mavlink.tlog``):

- first, a header blob (ENCAPSULATED_DATA): JSON with the flight file's text, the start
  altitude, the speedup, the vehicles' names and sysids — so that the log alone is enough;
- every progress line (``Station.note``) as STATUSTEXT;
- ``DEBUG_VECT "rec_start"`` when the formation record starts (``time_usec``: station µs;
  x, y, z: the start-altitude shift), then one ``DEBUG_VECT "tick"`` per recorded tick
  (station µs; x, y, z: the leader reference, flight frame, ENU m) right after that tick's
  setpoints; ``NAMED_VALUE_INT "loopclose"`` when the loop-closure flag changes;
  ``NAMED_VALUE_INT "slot<i>"`` (value j) once at the formation's start: vehicle i (the
  flight file's order) flies vehicle j's slot (``station.assembly``).

Rebuilt (:func:`rebuild`): the vehicles are placed in the common frame from their own
GPS_GLOBAL_ORIGIN (else HOME_POSITION) in the log, as the station did; at each tick record the
positions and velocities are the latest finite LOCAL_POSITION_NED of each vehicle before it
(the loop's snapshot: nothing is received during a tick), the accelerations those of the
SET_POSITION_TARGET_LOCAL_NED sent at that tick. The same metrics and plot follow as from the
in-memory flight log.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import yaml

from gcs_formation.errors import GcsError

FORMAT = "gcs-formation-flight/1"


class FlightRecorder:
    """The tlog side of a :class:`~gcs_formation.station.core.Station` (see the module
    docstring). :meth:`tick` is the loop's recorder: it feeds the in-memory flight log too."""

    def __init__(self, station: Any, path: str | Path):
        from gcs_formation.mavlink.tlog import TlogWriter

        self.station = station
        st = station.config.station
        self.writer = TlogWriter(path, sysid=st.sysid, compid=st.compid)
        self._t0: float | None = None
        self._loop_closure: bool | None = None

    def write_header(self) -> None:
        import gcs_formation

        st = self.station
        cfg = st.config
        try:
            text: str | None = Path(cfg.source).read_text(encoding="utf-8")
        except OSError:
            text = None
        header = {
            "format": FORMAT, "version": gcs_formation.__version__,
            "written_unix_s": time.time(), "config_source": str(cfg.source),
            "config_yaml": text, "start_alt_m": st.start_alt_m,
            "shift_m": [float(x) for x in st.shift_m], "speedup": st.clock.speedup,
            "station": {"sysid": cfg.station.sysid, "compid": cfg.station.compid,
                        "rate_hz": cfg.station.rate_hz,
                        "signing": cfg.station.signing.mode},
            "vehicles": [{"name": v.name, "sysid": v.sysid, "compid": v.compid, "url": v.url,
                          "autopilot": v.autopilot} for v in cfg.vehicles],
        }
        self.writer.blob(json.dumps(header).encode("utf-8"))
        self.writer.event(f"flight log {FORMAT}: {cfg.source} embedded"
                          + ("" if text is not None else " (file unreadable: not embedded)"))

    def assignment(self, slot_of: Any) -> None:
        """The slot assignment chosen at the formation's start: one ``slot<i>`` per vehicle."""
        for i, j in enumerate(slot_of):
            self.writer.named_int(f"slot{i}", int(j))

    def tick(self, now_s: float, pos: Any, vel: Any, active: Any, sp: Any,
             sample_s: Any = None, age_s: Any = None) -> None:
        log = self.station.log
        before = len(log)
        # age_s: the loop passes each state's age since the faults merge; the flight log keeps it.
        log(now_s, pos, vel, active, sp, sample_s=sample_s, age_s=age_s)
        if len(log) == before:
            return
        w = self.writer
        if log.t0 != self._t0:
            self._t0 = log.t0
            shift = self.station.shift_m
            w.vector("rec_start", round((log.t0 or now_s) * 1e6), *shift)
        x = sp.leader_pos_m
        w.vector("tick", round(now_s * 1e6), x[0], x[1], x[2])
        lc = bool(sp.loop_closure_active)
        if lc != self._loop_closure:
            self._loop_closure = lc
            w.named_int("loopclose", int(lc))


# ---------------------------------------------------------------------------------- rebuild


@dataclass
class Rebuilt:
    """A flight rebuilt from a tlog: its config, trajectory (scenario frame), events."""

    config: Any
    header: dict[str, Any]
    trajectory: Any
    events: list[str] = field(default_factory=list)
    tlog: dict[str, Any] = field(default_factory=dict)
    tick_unix_s: list[float] = field(default_factory=list)
    #: Vehicle i flew vehicle ``slot_of[i]``'s slot (None: no assignment recorded).
    slot_of: list[int] | None = None

    def offsets_m(self) -> Any:
        """(n, 3) the offsets flown: the file's, in the recorded slot assignment."""
        off = self.config.offsets_m
        return off if self.slot_of is None else off[np.asarray(self.slot_of, dtype=int)]


class _Vehicle:
    def __init__(self, index: int, name: str, compid: int):
        self.index = index
        self.name = name
        self.compid = compid
        self.parts: dict[str, Any] = {"origin": None, "home": None}
        self.pos_ned: tuple[float, float, float] | None = None
        self.vel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.acc_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.placement: Any = None
        self.messages = 0
        self.signed = 0


def _text(value: Any) -> str:
    if isinstance(value, bytes | bytearray):
        return bytes(value).decode("utf-8", "replace").rstrip("\x00")
    return str(value).rstrip("\x00")


def rebuild(path: str | Path) -> Rebuilt:
    """Read a station tlog back into a flight. ``GcsError`` (one line) if the file is missing
    or was not written by the station."""
    from gcs_formation.config import parse_config
    from gcs_formation.frames import CommonFrame
    from gcs_formation.mavlink.telemetry import _gps_origin, _home
    from gcs_formation.mavlink.tlog import TlogScan, join_blob, read_tlog
    from gcs_formation.report import Trajectory

    p = Path(path)
    if not p.is_file():
        raise GcsError(f"{p}: no such flight log")
    scan = TlogScan()
    chunks: dict[int, dict[int, bytes]] = {}
    header: dict[str, Any] | None = None
    station_id: tuple[int, int] | None = None
    by_sysid: dict[int, _Vehicle] = {}
    config: Any = None
    frame: Any = None
    events: list[str] = []
    texts: dict[int, list[bytes]] = {}
    t0: float | None = None
    rows: dict[str, list[Any]] = {k: [] for k in ("t", "pos", "vel", "acc", "leader", "lc")}
    tick_unix: list[float] = []
    loop_closure = False
    slot_of: list[int] | None = None
    first_unix = last_unix = None

    for m in read_tlog(p, scan=scan):
        first_unix = m.t_s if first_unix is None else first_unix
        last_unix = m.t_s
        f = m.fields
        if header is None:
            if m.type == "ENCAPSULATED_DATA":
                chunks.setdefault(m.sysid, {})[int(f["seqnr"])] = bytes(f["data"])
                blob = join_blob(chunks[m.sysid])
                if blob is not None:
                    header, config, by_sysid = _read_header(p, blob, parse_config)
                    station_id = (m.sysid, m.compid)
            continue
        if (m.sysid, m.compid) == station_id:
            if m.type == "STATUSTEXT":
                tid, piece = int(f.get("id") or 0), _text(f["text"]).encode()
                if tid == 0:
                    events.append(piece.decode("utf-8", "replace"))
                else:
                    texts.setdefault(tid, []).append(piece)
                    if len(piece) < 50:
                        events.append(b"".join(texts.pop(tid)).decode("utf-8", "replace"))
            elif m.type == "SET_POSITION_TARGET_LOCAL_NED":
                v = by_sysid.get(int(f["target_system"]))
                if v is not None:
                    v.acc_ned = (f["afx"], f["afy"], f["afz"])
            elif m.type == "NAMED_VALUE_INT" and _text(f["name"]) == "loopclose":
                loop_closure = bool(f["value"])
            elif m.type == "NAMED_VALUE_INT" and _text(f["name"]).startswith("slot"):
                i, j = int(_text(f["name"])[4:]), int(f["value"])
                n = len(config.vehicles)
                if 0 <= i < n and 0 <= j < n:
                    slot_of = slot_of or list(range(n))
                    slot_of[i] = j
            elif m.type == "DEBUG_VECT":
                name = _text(f["name"])
                if name == "rec_start":
                    t0 = f["time_usec"] / 1e6
                elif name == "tick" and t0 is not None:
                    if frame is None:
                        frame = _place(config, by_sysid, CommonFrame)
                    _tick_row(rows, f, by_sysid, loop_closure)
                    tick_unix.append(m.t_s)
            continue
        v = by_sysid.get(m.sysid)
        if v is None or m.compid != v.compid:
            continue
        v.messages += 1
        v.signed += int(m.signed)
        ns = SimpleNamespace(**f)
        if m.type == "LOCAL_POSITION_NED":
            pos, vel = (f["x"], f["y"], f["z"]), (f["vx"], f["vy"], f["vz"])
            if all(np.isfinite(pos)) and all(np.isfinite(vel)):  # as the loop's snapshot
                v.pos_ned, v.vel_ned = pos, vel
        elif m.type == "GPS_GLOBAL_ORIGIN" and frame is None:
            _gps_origin(v.parts, ns, 0.0)
        elif m.type == "HOME_POSITION" and frame is None:
            _home(v.parts, ns, 0.0)

    if header is None:
        raise GcsError(f"{p}: not a gcs-formation flight log (no {FORMAT} header; "
                       "written by `fly`/`demo`/`run` with a tlog)")
    shift = np.asarray(header.get("shift_m") or [0.0, 0.0, 0.0], dtype=float)
    traj = None
    if rows["t"]:
        traj = Trajectory(
            times_s=np.asarray(rows["t"]) - (t0 or 0.0),
            positions_m=np.stack(rows["pos"]) - shift,
            leader_pos_m=np.stack(rows["leader"]) - shift,
            velocities_mps=np.stack(rows["vel"]), accels_mps2=np.stack(rows["acc"]),
            loop_closure=np.asarray(rows["lc"], dtype=bool))
    info = {"records": scan.records, "truncated_tail": scan.truncated_tail,
            "undecodable": scan.undecodable, "first_unix_s": first_unix,
            "last_unix_s": last_unix, "ticks": len(rows["t"]),
            "last_tick_unix_s": tick_unix[-1] if tick_unix else None,
            "vehicles": {v.name: {"messages": v.messages, "signed": v.signed}
                         for v in sorted(by_sysid.values(), key=lambda x: x.index)}}
    return Rebuilt(config=config, header=header, trajectory=traj, events=events, tlog=info,
                   tick_unix_s=tick_unix, slot_of=slot_of)


def _read_header(p: Path, blob: bytes, parse_config: Any) -> tuple[dict[str, Any], Any,
                                                                    dict[int, _Vehicle]]:
    try:
        header = json.loads(blob.decode("utf-8"))
        if header.get("format") != FORMAT:
            raise ValueError(f"format {header.get('format')!r}, expected {FORMAT}")
        text = header.get("config_yaml")
        if text is None:
            raise ValueError("the flight file was not embedded")
        config = parse_config(yaml.safe_load(text),
                              source=f"{p} (embedded {header.get('config_source')})")
    except (ValueError, yaml.YAMLError, GcsError) as exc:
        raise GcsError(f"{p}: unusable flight header: {exc}") from None
    by_sysid: dict[int, _Vehicle] = {}
    for i, v in enumerate(header["vehicles"]):
        sysid = int(v["sysid"])
        if sysid in by_sysid:
            raise GcsError(f"{p}: vehicles {by_sysid[sysid].name} and {v['name']} share sysid "
                           f"{sysid} (on different links): a tlog cannot tell them apart")
        by_sysid[sysid] = _Vehicle(i, str(v["name"]), int(v.get("compid") or 1))
    return header, config, by_sysid


def _place(config: Any, by_sysid: dict[int, _Vehicle], common_frame: Any) -> Any:
    vs = sorted(by_sysid.values(), key=lambda x: x.index)
    for v in vs:
        if v.parts["origin"] is None:
            raise GcsError(f"flight log: {v.name}: no GPS_GLOBAL_ORIGIN or HOME_POSITION "
                           "before the formation started")
    frame = common_frame(config.origin or vs[0].parts["origin"])
    for v in vs:
        v.placement = frame.place(v.parts["origin"])
    return frame


def _tick_row(rows: dict[str, list[Any]], f: dict[str, Any], by_sysid: dict[int, _Vehicle],
              loop_closure: bool) -> None:
    vs = sorted(by_sysid.values(), key=lambda x: x.index)
    n = len(vs)
    pos, vel, acc = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    for i, v in enumerate(vs):
        if v.pos_ned is not None:
            pos[i] = v.placement.to_common(v.pos_ned)
            vel[i] = v.placement.vec_to_common(v.vel_ned)
        acc[i] = v.placement.vec_to_common(v.acc_ned)
    rows["t"].append(f["time_usec"] / 1e6)
    rows["pos"].append(pos)
    rows["vel"].append(vel)
    rows["acc"].append(acc)
    rows["leader"].append(np.array([f["x"], f["y"], f["z"]], dtype=float))
    rows["lc"].append(loop_closure)


def report_from(rb: Rebuilt) -> dict[str, Any]:
    """The report keys ``fly`` writes that a tlog can give: the metrics (same definitions),
    ``variant``, ``settings`` (as logged), ``run`` (samples, events) and ``tlog``."""
    from gcs_formation.report import compute_metrics

    cfg = rb.config
    out: dict[str, Any] = {}
    if rb.trajectory is not None:
        out.update(compute_metrics(
            rb.trajectory, offsets_m=rb.offsets_m(), target_m=cfg.leader_target_m,
            obstacle_centers_m=cfg.obstacles.centers_m, obstacle_radii_m=cfg.obstacles.radii_m,
            influence_m=cfg.gains.d_o, collision_distance_m=cfg.limits.collision_distance_m))
    h = rb.header
    out["variant"] = cfg.variant
    out["settings"] = {"source": h.get("config_source"), "path": "tlog",
                       "rate_hz": h.get("station", {}).get("rate_hz"),
                       "speedup": h.get("speedup"), "start_alt_m": h.get("start_alt_m"),
                       "signing": h.get("station", {}).get("signing")}
    t = rb.trajectory
    out["run"] = {"samples": 0 if t is None else int(t.times_s.size),
                  "formation_time_s": None if t is None else float(t.times_s[-1]),
                  "events": rb.events}
    out["tlog"] = rb.tlog
    return out

"""What the live views show, as JSON-able dicts: one *frame* per refresh, one *hello* per viewer.

A frame is the station's state stream (``station.state.StateStream``: ``vehicle-state/1``
and ``formation-state/1``, the very dicts MQTT publishes) plus, per vehicle, the distance to
its nearest vehicle and to the nearest obstacle surface. Every position is the common frame
(ENU m from the formation origin, the scenario raised by the start altitude), as in the stream.

A *source* gives frames and events: :class:`LiveSource` (a station in flight) or
``live.replay.ReplaySource`` (a recorded ``.tlog``). Both have ``hello()``, ``frame()``,
``events`` (an ``EventQueue``) and ``command(msg)``.
"""

from __future__ import annotations

import collections
import math
from typing import Any

import numpy as np

SCHEMA = "gcs-formation/live-frame/1"
#: Event kinds the page and the terminal view highlight: something went wrong.
ALERT_KINDS = ("safety", "vehicle_lost", "refused", "command_rejected")
#: How much history a viewer that connects late gets (samples at the web view's rate).
HISTORY_SAMPLES = 3000
HISTORY_EVENTS = 200


def _r(x: float | None, nd: int = 3) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), nd) + 0.0


def plain(obj: Any) -> Any:
    """``obj`` as strict JSON values: non-finite floats become None, arrays lists, anything
    else unknown its ``str`` (an event's data may carry numpy values)."""
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [plain(v) for v in obj]
    if isinstance(obj, bool) or obj is None or isinstance(obj, str | int):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "tolist"):
        return plain(obj.tolist())
    return str(obj)


def nearest(positions: list[list[float] | None],
            obstacles: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per vehicle: its nearest other vehicle (name index, distance m) and its clearance to the
    nearest obstacle surface (m; negative inside). ``positions``: (x, y, z) or None per vehicle
    (unknown); ``obstacles``: ``{"center_enu_m", "radius_m"}`` dicts."""
    n = len(positions)
    known = np.array([p is not None for p in positions], dtype=bool)
    pos = np.full((n, 3), np.nan)
    for i, p in enumerate(positions):
        if p is not None:
            pos[i] = p
    out: list[dict[str, Any]] = [{"nearest_vehicle": None, "nearest_vehicle_m": None,
                                  "clearance_m": None} for _ in range(n)]
    if known.sum() > 1:
        d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
        d[~known, :] = np.inf
        d[:, ~known] = np.inf
        np.fill_diagonal(d, np.inf)
        for i in np.flatnonzero(known):
            j = int(np.argmin(d[i]))
            if math.isfinite(d[i, j]):
                out[i]["nearest_vehicle"] = j
                out[i]["nearest_vehicle_m"] = _r(float(d[i, j]))
    centers = [o["center_enu_m"] for o in obstacles if o.get("center_enu_m") is not None]
    if centers and known.any():
        c = np.asarray(centers, dtype=float).reshape(-1, 3)
        radii = np.asarray([o.get("radius_m") or 0.0 for o in obstacles
                            if o.get("center_enu_m") is not None], dtype=float)
        clear = (np.linalg.norm(pos[:, None, :] - c[None], axis=2) - radii[None]).min(axis=1)
        for i in np.flatnonzero(known):
            out[i]["clearance_m"] = _r(float(clear[i]))
    return out


def make_frame(vehicles: list[dict[str, Any]], formation: dict[str, Any]) -> dict[str, Any]:
    """One frame from the stream's dicts (the vehicle dicts gain the :func:`nearest` keys)."""
    names = [v["vehicle"] for v in vehicles]
    near = nearest([v.get("pos_enu_m") for v in vehicles], formation.get("obstacles") or [])
    rows = []
    for v, extra in zip(vehicles, near, strict=True):
        j = extra["nearest_vehicle"]
        rows.append({**v, **extra, "nearest_vehicle": None if j is None else names[j]})
    return {"type": "frame", "schema": SCHEMA, "t_s": formation.get("t_s"),
            "t_unix_s": formation.get("t_unix_s"), "formation": formation, "vehicles": rows}


def scene(config: Any, shift_m: Any) -> dict[str, Any]:
    """What does not move (or rarely): names, obstacles with their influence range, limits,
    the geofence, the start and target of the leader reference, all in the common frame."""
    shift = np.asarray(shift_m, dtype=float)
    obs = config.obstacles
    centers = np.asarray(obs.centers_m, dtype=float).reshape(-1, 3) + shift
    radii = np.asarray(obs.radii_m, dtype=float).reshape(-1)
    fence = config.geofence
    fence_d: dict[str, Any] | None = None
    if fence is not None:
        fence_d = {"kind": fence.kind,
                   "min_m": None if fence.min_m is None else np.asarray(fence.min_m).tolist(),
                   "max_m": None if fence.max_m is None else np.asarray(fence.max_m).tolist(),
                   "radius_m": fence.radius_m}
    return {
        "flight": config.name, "vehicles": list(config.names),
        "obstacles": [{"center_enu_m": [_r(x, 4) for x in c], "radius_m": _r(r, 4)}
                      for c, r in zip(centers, radii, strict=True)],
        "influence_m": _r(float(config.gains.d_o), 4),
        "collision_distance_m": _r(float(config.limits.collision_distance_m), 4),
        "leader_start_enu_m": [_r(x, 4) for x in np.asarray(config.leader_start_m) + shift],
        "target_enu_m": [_r(x, 4) for x in np.asarray(config.leader_target_m) + shift],
        "offsets_m": {n: [_r(x, 4) for x in o]
                      for n, o in zip(config.names, np.asarray(config.offsets_m), strict=True)},
        "geofence": fence_d,
    }


class History:
    """The recent past a late viewer is sent: compact samples for the plots and the leader's
    path, and the last events. Bounded (oldest dropped)."""

    def __init__(self) -> None:
        self.samples: collections.deque[dict[str, Any]] = collections.deque(
            maxlen=HISTORY_SAMPLES)
        self.events: collections.deque[dict[str, Any]] = collections.deque(
            maxlen=HISTORY_EVENTS)

    def add_frame(self, frame: dict[str, Any]) -> None:
        f = frame["formation"]
        self.samples.append({"t_s": frame.get("t_s"), "leader": f.get("leader_pos_enu_m"),
                             "err": f.get("formation_error_max_m"),
                             "sep": f.get("min_separation_m"),
                             "clr": f.get("min_clearance_m")})

    def add_event(self, ev: dict[str, Any]) -> None:
        self.events.append(ev)

    def clear(self) -> None:
        self.samples.clear()
        self.events.clear()


class LiveSource:
    """Frames of a station in flight. ``operator``: the command handler
    (``operator.commands.Operator``) the page's commands go to once a token is given."""

    mode = "live"

    def __init__(self, st: Any, operator: Any = None):
        from gcs_formation.station.state import StateStream

        self.st = st
        self.operator = operator
        self.stream = StateStream.of(st)
        self.events = self.stream.subscribe(2000)
        self.history = History()

    def close(self) -> None:
        self.stream.unsubscribe(self.events)

    def hello(self) -> dict[str, Any]:
        return {"mode": self.mode, "scene": scene(self.st.config, self.st.shift_m),
                "allowed": list(getattr(self.operator, "allowed", ())),
                "history": {"samples": list(self.history.samples),
                            "events": list(self.history.events)}}

    def frame(self) -> dict[str, Any]:
        # Mode and armed changes become events (once, whoever asks: the MQTT bridge too).
        self.stream.check_changes()
        frame = make_frame(self.stream.vehicles(), self.stream.formation())
        self.history.add_frame(frame)
        return frame

    async def next_event(self) -> dict[str, Any]:
        ev = plain(await self.events.get())
        self.history.add_event(ev)
        return ev

    async def command(self, msg: dict[str, Any]) -> dict[str, Any]:
        from gcs_formation.errors import GcsError

        if self.operator is None:
            return {"ok": False, "error": "this station takes no commands"}
        req = {"cmd": msg.get("cmd"), "vehicle": msg.get("vehicle") or None,
               "args": msg.get("args") or {}}
        self.st.event("command", f"web: {req['cmd']}"
                      + (f" {req['vehicle']}" if req["vehicle"] else ""),
                      command=req["cmd"], vehicle=req["vehicle"])
        try:
            body = await self.operator(req)
        except GcsError as exc:
            self.st.event("refused", f"web: {req['cmd']} refused: {exc}", command=req["cmd"])
            return {"ok": False, "error": str(exc)}
        return {"ok": bool(body.get("ok")), "error": body.get("error"),
                "results": body.get("results", []), "state": body.get("state")}

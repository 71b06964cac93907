"""A flight file, section by section, into :class:`FlightConfig` (``load_config``,
``parse_config``); the station's sections are in :mod:`gcs_formation.config.station`."""

from __future__ import annotations

import dataclasses
import difflib
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from gcs_formation.config._checks import (
    _boolean,
    _choice,
    _Ctx,
    _integer,
    _join,
    _list,
    _mapping,
    _number,
    _opt_number,
    _path,
    _Raw,
    _show,
    _string,
    _vector,
)
from gcs_formation.config.model import (
    ASSIGN_MODES,
    AUTOPILOTS,
    GAIN_PROFILES,
    SETPOINT_FORMS,
    TOPOLOGY_KINDS,
    VARIANTS,
    ControlConfig,
    FlightConfig,
    FormationConfig,
    Geodetic,
    Limits,
    VehicleConfig,
)
from gcs_formation.config.station import (
    _check_signing,
    _geofence,
    _safety,
    _station,
)
from gcs_formation.control import PAPER_GAINS, Gains, Obstacles, Switches, topology
from gcs_formation.errors import ConfigError

# --------------------------------------------------------------------------- sections


def _origin(ctx: _Ctx, raw: Any) -> Geodetic | None:
    if raw is None:
        return None
    m = _mapping(ctx, raw, "origin", ("lat_deg", "lon_deg", "alt_m"))
    for key in ("lat_deg", "lon_deg", "alt_m"):
        if key not in m:
            raise ctx.fail_text(_join("origin", key), "expected a number (missing)")
    lat = _number(ctx, m["lat_deg"], "origin.lat_deg")
    if not -90.0 <= lat <= 90.0:
        raise ctx.fail("origin.lat_deg", "a latitude in -90..90", m["lat_deg"])
    lon = _number(ctx, m["lon_deg"], "origin.lon_deg")
    if not -180.0 <= lon <= 180.0:
        raise ctx.fail("origin.lon_deg", "a longitude in -180..180", m["lon_deg"])
    return Geodetic(lat_deg=lat, lon_deg=lon, alt_m=_number(ctx, m["alt_m"], "origin.alt_m"))


def _leader(ctx: _Ctx, raw: Any) -> tuple[np.ndarray, np.ndarray]:
    if raw is None:
        raise ctx.fail_text("leader", "expected a mapping with target_m (missing)")
    m = _mapping(ctx, raw, "leader", ("start_m", "target_m"))
    if "target_m" not in m:
        raise ctx.fail_text("leader.target_m", "expected a list of 3 numbers (missing)")
    start = _vector(ctx, m.get("start_m", [0.0, 0.0, 0.0]), "leader.start_m")
    return start, _vector(ctx, m["target_m"], "leader.target_m")


_VEHICLE_KEYS = ("name", "offset_m", "start_m", "url", "sysid", "compid", "autopilot",
                 "signing_key_file")


def _vehicles(ctx: _Ctx, raw: Any, leader_start: np.ndarray) -> tuple[VehicleConfig, ...]:
    if raw is None:
        raise ctx.fail_text("vehicles", "expected a list of at least 1 vehicle (missing)")
    items = _list(ctx, raw, "vehicles")
    if not items:
        raise ctx.fail("vehicles", "a list of at least 1 vehicle", _Raw("an empty list"))
    out: list[VehicleConfig] = []
    names: dict[str, int] = {}
    links: dict[tuple[str, int], int] = {}
    for k, item in enumerate(items):
        p = f"vehicles[{k}]"
        m = _mapping(ctx, item, p, _VEHICLE_KEYS)
        if "name" not in m:
            raise ctx.fail_text(f"{p}.name", "expected a non-empty string (missing)")
        name = _string(ctx, m["name"], f"{p}.name")
        if name in names:
            raise ctx.fail(f"{p}.name", f"a name not used by vehicles[{names[name]}]", name)
        names[name] = k
        if "offset_m" not in m:
            raise ctx.fail_text(f"{p}.offset_m", "expected a list of 3 numbers (missing)")
        offset = _vector(ctx, m["offset_m"], f"{p}.offset_m")
        start = (_vector(ctx, m["start_m"], f"{p}.start_m") if "start_m" in m
                 else leader_start + offset)
        url = None if m.get("url") is None else _string(ctx, m["url"], f"{p}.url")
        # 255 is the ground station's id by convention; a vehicle must never use it.
        sysid = None if m.get("sysid") is None else _integer(ctx, m["sysid"], f"{p}.sysid", 1, 254)
        compid = _integer(ctx, m.get("compid", 1), f"{p}.compid", 1, 255)
        autopilot = (None if m.get("autopilot") is None
                     else _choice(ctx, m["autopilot"], f"{p}.autopilot", AUTOPILOTS))
        key_file = (None if m.get("signing_key_file") is None
                    else _path(ctx, m["signing_key_file"], f"{p}.signing_key_file"))
        if url is not None and sysid is not None:
            key = (url, sysid)
            if key in links:
                raise ctx.fail(f"{p}.sysid",
                               f"a (url, sysid) pair not used by vehicles[{links[key]}]",
                               _Raw(f"{url} sysid {sysid}"))
            links[key] = k
        out.append(VehicleConfig(name=name, offset_m=offset, start_m=start, url=url,
                                 sysid=sysid, compid=compid, autopilot=autopilot,
                                 signing_key_file=key_file))
    return tuple(out)


def _topology(ctx: _Ctx, raw: Any, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(adjacency (n, n), pinning (n,)). Default: ring over all vehicles, leader linked to all."""
    index = {name: k for k, name in enumerate(names)}
    m = _mapping(ctx, {} if raw is None else raw, "topology",
                 ("kind", "edges", "weight", "directed", "leader_links"))

    def lookup(value: Any, path: str) -> int:
        if not isinstance(value, str) or value not in index:
            close = difflib.get_close_matches(str(value), list(names), n=1, cutoff=0.5)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ctx.fail_text(path, f"expected a vehicle name (got {_show(value)}{hint})")
        return index[value]

    weight = _number(ctx, m.get("weight", 1.0), "topology.weight", minimum=0.0)
    directed = _boolean(ctx, m.get("directed", False), "topology.directed")
    if "edges" in m and "kind" in m:
        raise ctx.fail_text("topology.kind", "expected either kind or edges, not both")
    # Names are checked here (for the key path); the matrix itself is the control law's.
    if "edges" in m:
        edges = []
        for k, edge in enumerate(_list(ctx, m["edges"], "topology.edges")):
            p = f"topology.edges[{k}]"
            if not isinstance(edge, list) or len(edge) != 2:
                raise ctx.fail(p, "a pair of vehicle names [from, to]", edge)
            i, j = lookup(edge[0], f"{p}[0]"), lookup(edge[1], f"{p}[1]")
            if i == j:
                raise ctx.fail(p, "two different vehicles", _Raw(f"[{names[i]}, {names[j]}]"))
            edges.append((names[i], names[j]))
        adjacency = topology.adjacency(names, edges=edges, directed=directed, weight=weight)
    else:
        kind = _choice(ctx, m.get("kind", "ring"), "topology.kind", TOPOLOGY_KINDS)
        adjacency = topology.adjacency(names, kind, weight=weight)
    links = m.get("leader_links", "all")
    if links == "all":
        pinning = np.ones(len(names))
    else:
        pinning = np.zeros(len(names))
        for k, name in enumerate(_list(ctx, links, "topology.leader_links")):
            pinning[lookup(name, f"topology.leader_links[{k}]")] = 1.0
    return adjacency, pinning


def _formation(ctx: _Ctx, raw: Any, names: tuple[str, ...]) -> FormationConfig:
    """``formation:``: the slot assignment (auto | fixed) and the vehicles that keep theirs."""
    m = _mapping(ctx, {} if raw is None else raw, "formation", ("assign_slots", "keep_slots"))
    d = FormationConfig()
    mode = _choice(ctx, m.get("assign_slots", d.assign_slots), "formation.assign_slots",
                   ASSIGN_MODES)
    keep: list[str] = []
    if m.get("keep_slots") is not None:
        for k, name in enumerate(_list(ctx, m["keep_slots"], "formation.keep_slots")):
            p = f"formation.keep_slots[{k}]"
            if not isinstance(name, str) or name not in names:
                close = difflib.get_close_matches(str(name), list(names), n=1, cutoff=0.5)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise ctx.fail_text(p, f"expected a vehicle name (got {_show(name)}{hint})")
            if name in keep:
                raise ctx.fail(p, "each vehicle named once", name)
            keep.append(name)
        if keep and mode == "fixed":
            raise ctx.fail_text("formation.keep_slots", "expected no keep_slots with "
                                "assign_slots: fixed (every vehicle keeps its slot already)")
    return FormationConfig(assign_slots=mode, keep_slots=tuple(keep))  # type: ignore[arg-type]


def _gains(ctx: _Ctx, raw: Any) -> Gains:
    allowed = [f.name for f in dataclasses.fields(Gains)]
    m = _mapping(ctx, {} if raw is None else raw, "gains", allowed)
    values: dict[str, Any] = {}
    for key, value in m.items():
        path = _join("gains", key)
        if key == "sal_delta" and value is None:
            values[key] = None
            continue
        if key in _STRICTLY_POSITIVE_GAINS:
            values[key] = _number(ctx, value, path, minimum=0.0, strict=True)
        else:
            values[key] = _number(ctx, value, path, minimum=0.0)
        if key == "a" and not 0.0 < values[key] <= 1.0:
            raise ctx.fail(path, "a number in (0, 1]", value)
    try:
        return dataclasses.replace(PAPER_GAINS, **values)
    except ValueError as exc:  # the law's own check (ControlInputError) as a config error
        raise ctx.fail_text("gains", f"expected consistent gains (got {exc})") from exc


def _switch_overrides(ctx: _Ctx, raw: Any) -> dict[str, Any]:
    allowed = [f.name for f in dataclasses.fields(Switches)]
    m = _mapping(ctx, {} if raw is None else raw, "switches", allowed)
    defaults = Switches.for_variant("improved")
    out: dict[str, Any] = {}
    for key, value in m.items():
        path = _join("switches", key)
        if isinstance(getattr(defaults, key), bool):
            out[key] = _boolean(ctx, value, path)
        else:
            out[key] = _number(ctx, value, path, minimum=0.0)
    return out


def _obstacles(ctx: _Ctx, raw: Any) -> Obstacles:
    items = _list(ctx, [] if raw is None else raw, "obstacles")
    if not items:
        return Obstacles.none()
    centers, radii = [], []
    for k, item in enumerate(items):
        p = f"obstacles[{k}]"
        m = _mapping(ctx, item, p, ("center_m", "radius_m"))
        if "center_m" not in m:
            raise ctx.fail_text(f"{p}.center_m", "expected a list of 3 numbers (missing)")
        centers.append(_vector(ctx, m["center_m"], f"{p}.center_m"))
        radii.append(_number(ctx, m.get("radius_m", 0.0), f"{p}.radius_m", minimum=0.0))
    return Obstacles(centers_m=np.array(centers, dtype=float), radii_m=np.array(radii))


def _limits(ctx: _Ctx, raw: Any) -> Limits:
    m = _mapping(ctx, {} if raw is None else raw, "limits",
                 ("accel_mps2", "speed_mps", "collision_distance_m", "obstacle_margin_m"))
    return Limits(
        accel_mps2=_opt_number(ctx, m.get("accel_mps2"), "limits.accel_mps2",
                               minimum=0.0, strict=True),
        speed_mps=_opt_number(ctx, m.get("speed_mps"), "limits.speed_mps",
                              minimum=0.0, strict=True),
        collision_distance_m=_number(ctx, m.get("collision_distance_m", 0.2),
                                     "limits.collision_distance_m", minimum=0.0),
        obstacle_margin_m=_opt_number(ctx, m.get("obstacle_margin_m"),
                                      "limits.obstacle_margin_m", minimum=0.0),
    )


def _control(ctx: _Ctx, raw: Any) -> ControlConfig:
    keys = [f.name for f in dataclasses.fields(ControlConfig)]
    m = _mapping(ctx, {} if raw is None else raw, "control", keys)
    d = ControlConfig()
    seed = m.get("seed", d.seed)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ctx.fail("control.seed", "an integer >= 0", seed)
    return ControlConfig(
        variant=_choice(ctx, m.get("variant", d.variant), "control.variant", VARIANTS),  # type: ignore[arg-type]
        loop_period_s=_opt_number(ctx, m.get("loop_period_s"), "control.loop_period_s",
                                  minimum=0.0, strict=True),
        latency_s=_number(ctx, m.get("latency_s", d.latency_s), "control.latency_s", minimum=0.0),
        sal_threshold=_opt_number(ctx, m.get("sal_threshold"), "control.sal_threshold",
                                  minimum=0.0, strict=True),
        seed=seed,
        gain_profile=_choice(ctx, m.get("gain_profile", d.gain_profile),  # type: ignore[arg-type]
                             "control.gain_profile", GAIN_PROFILES),
        setpoint_form=_choice(ctx, m.get("setpoint_form", d.setpoint_form),  # type: ignore[arg-type]
                              "control.setpoint_form", SETPOINT_FORMS),
        predict=_boolean(ctx, m.get("predict", d.predict), "control.predict"),
        plant_lag_s=_number(ctx, m.get("plant_lag_s", d.plant_lag_s), "control.plant_lag_s",
                            minimum=0.0),
    )


# --------------------------------------------------------------------------- entry points

TOP_LEVEL_KEYS = ("name", "origin", "leader", "vehicles", "topology", "gains", "obstacles",
                  "limits", "control", "switches", "station", "geofence", "safety",
                  "formation")


def parse_config(data: Any, *, source: str | Path = "<config>") -> FlightConfig:
    """Validate an already-parsed YAML document (``data``) into a :class:`FlightConfig`.

    ``source`` names the file in error messages. Raises :class:`ConfigError`.
    """
    ctx = _Ctx(str(source))
    if data is None:
        raise ctx.fail_text("", "expected a mapping of flight settings (got an empty file)")
    m = _mapping(ctx, data, "", TOP_LEVEL_KEYS)
    name = _string(ctx, m.get("name", Path(str(source)).stem), "name")
    origin = _origin(ctx, m.get("origin"))
    leader_start, leader_target = _leader(ctx, m.get("leader"))
    vehicles = _vehicles(ctx, m.get("vehicles"), leader_start)
    names = tuple(v.name for v in vehicles)
    adjacency, pinning = _topology(ctx, m.get("topology"), names)
    gains = _gains(ctx, m.get("gains"))
    control = _control(ctx, m.get("control"))
    overrides = _switch_overrides(ctx, m.get("switches"))
    switches = dataclasses.replace(Switches.for_variant(control.variant), **overrides)
    station = _station(ctx, m.get("station"))
    _check_signing(ctx, station, vehicles)
    return FlightConfig(
        source=Path(str(source)), name=name, origin=origin,
        leader_start_m=leader_start, leader_target_m=leader_target, vehicles=vehicles,
        adjacency=adjacency, pinning=pinning, gains=gains, switches=switches,
        variant=control.variant, obstacles=_obstacles(ctx, m.get("obstacles")),
        limits=_limits(ctx, m.get("limits")), control=control,
        station=station, geofence=_geofence(ctx, m.get("geofence")),
        switch_overrides=overrides, safety=_safety(ctx, m.get("safety")),
        formation=_formation(ctx, m.get("formation"), names),
    )


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice in one mapping: PyYAML silently keeps the
    last one, so a second ``gains:`` block or a pasted ``leader:`` would quietly override."""


def _unique_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode) -> dict[Any, Any]:
    seen: set[Any] = set()
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":
            continue  # '<<' merges are overridden by explicit keys on purpose
        key = loader.construct_object(key_node)
        try:
            duplicate = key in seen
        except TypeError:
            continue  # unhashable: construct_mapping reports it
        if duplicate:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark)
        seen.add(key)
    return loader.construct_mapping(node)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def load_config(path: str | Path) -> FlightConfig:
    """Read and validate one flight file. Raises :class:`ConfigError` (one line) on any problem:
    missing file, YAML syntax (with line and column), unknown key, wrong type, non-finite number,
    negative gain, wrong vector length, duplicate vehicle, unknown vehicle in the topology."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise ConfigError("expected an existing file (got no such file)", file=str(p)) from exc
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else type(exc).__name__
        raise ConfigError(f"expected a readable UTF-8 file (got {reason})", file=str(p)) from exc
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader: no arbitrary objects
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else None
        problem = (exc.problem or str(exc)).strip()
        raise ConfigError(f"expected valid YAML (got {problem})", file=str(p),
                          key_path=where) from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"expected valid YAML (got {str(exc).splitlines()[0]})",
                          file=str(p)) from exc
    return parse_config(data, source=p)


_STRICTLY_POSITIVE_GAINS = frozenset({"b", "d_o", "r_goal", "sal_delta"})

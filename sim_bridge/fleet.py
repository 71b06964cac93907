"""The fleet: which vehicles to run, from flags or a fleet YAML, validated once into VehicleSpecs.

Fleet YAML (every key optional; flags given on the command line override the top level):

    autopilot: px4            # px4 | ardupilot: the default for vehicles
    count: 3                  # number of vehicles when `vehicles` is not given
    home: [47.397742, 8.545594, 488.0]   # lat deg, lon deg, alt m AMSL of vehicle 0's home
    offset_step_m: 2.0        # vehicle i's home is i*offset_step_m east of `home`
    model: calibrated         # calibrated | ideal (physics response model)
    noise: none               # none (estimate = truth) | sitl (SITL-like estimator error)
    link: udp                 # udp | tcp; default: udp for px4, tcp for ardupilot
    udp_base: 14540           # PX4 style: vehicle i sends to 127.0.0.1:udp_base+i
    udp_mode: send            # send: as above; serve: vehicle i binds `port` (0 = a free one,
                              # reported by --ports-file) and answers whoever writes to it
    udp_share: 0              # serve mode: N > 0 puts every N consecutive vehicles on one
                              # shared port (a router: frames of one step packed together,
                              # demultiplexed by sysid; sysids unique within a port)
    tcp_base: 5760            # ArduPilot style: vehicle i listens on tcp_base+10*i
    host: 127.0.0.1           # bind address (TCP server / UDP local socket)
    target_host: 127.0.0.1    # UDP destination host
    ready_after_s: 5.0        # simulated boot + GPS/EKF warm-up (sim s) before arming works
    params: {MPC_XY_P: 2.0}   # parameter values at boot (like PX4_PARAM_<NAME>); names must be
                              # in the vehicle's autopilot's table (sim_bridge/params.py)
    seed: 0
    faults: {loss_in: 0.0, loss_out: 0.0, latency_s: 0.0, jitter_s: 0.0,
             cut_at_s: null, restore_at_s: null, freeze_at_s: null, freeze_for_s: .inf,
             jump_at_s: null, jump_for_s: .inf, jump_north_m: 0, jump_east_m: 0,
             leave_mode_at_s: null, wind_north_mps: 0, wind_east_mps: 0, gust_std_mps: 0,
             battery_at_s: null, battery_pct: 0, home_up_m: 0}
    vehicles:                 # per vehicle; each key overrides the top level for that vehicle
      - name: v1
        autopilot: ardupilot
        sysid: 1              # default i+1; never 255
        link: tcp
        port: 5760            # TCP listen port, or UDP destination port
        home: [lat, lon, alt] # or offset_m: [north, east] from the top-level home
        faults: {loss_in: 0.2}
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import yaml

from sim_bridge.errors import FleetError
from sim_bridge.faults import TIME_KEYS, FaultSpec
from sim_bridge.geo import Geodetic, offset
from sim_bridge.params import APM_DEFAULTS, PX4_DEFAULTS
from sim_bridge.vehicle import VehicleSpec

DEFAULT_HOME = {
    "px4": Geodetic(47.397742, 8.545594, 488.0),        # PX4 SITL default (Zurich)
    "ardupilot": Geodetic(-35.363261, 149.165230, 584.0),  # ArduPilot SITL CMAC
}
TOP_KEYS = {"autopilot", "count", "home", "offset_step_m", "model", "link", "udp_base",
            "tcp_base", "host", "target_host", "ready_after_s", "seed", "faults", "vehicles",
            "speedup", "signing_key", "physics_hz", "max_stream_hz", "noise", "udp_mode",
            "udp_share", "params"}
VEHICLE_KEYS = {"name", "autopilot", "sysid", "link", "port", "home", "offset_m", "model",
                "ready_after_s", "faults", "seed", "noise", "params"}


@dataclass(frozen=True)
class Fleet:
    """What the server runs."""

    vehicles: tuple[VehicleSpec, ...]
    speedup: float = 1.0
    signing_key: str | None = None
    physics_hz: float = 100.0


def _where(file: str | None) -> dict:
    return {"file": file}


def _num(value: Any, key: str, file: str | None, *, lo: float | None = None,
         integer: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FleetError(f"expected a number (got {value!r})", file=file, key_path=key)
    v = float(value)
    if not math.isfinite(v):
        raise FleetError(f"expected a finite number (got {value!r})", file=file, key_path=key)
    if lo is not None and v < lo:
        raise FleetError(f"expected >= {lo} (got {value!r})", file=file, key_path=key)
    if integer and v != int(v):
        raise FleetError(f"expected an integer (got {value!r})", file=file, key_path=key)
    return v


def _choice(value: Any, key: str, file: str | None, options: tuple[str, ...]) -> str:
    if value not in options:
        raise FleetError(f"expected one of {', '.join(options)} (got {value!r})", file=file,
                         key_path=key)
    return value


_PARAM_NAMES = {"px4": {n for n, _, _ in PX4_DEFAULTS},
                "ardupilot": {n for n, _, _ in APM_DEFAULTS}}


def parse_params(value: Any, key: str, file: str | None, autopilot: str,
                 base: dict[str, float] | None = None) -> dict[str, float]:
    """``{NAME: number}`` over ``base``; every name must be in ``autopilot``'s table."""
    out = dict(base or {})
    if value is None:
        return out
    if not isinstance(value, dict):
        raise FleetError(f"expected a mapping NAME: value (got {value!r})", file=file,
                         key_path=key)
    for name, v in value.items():
        if str(name) not in _PARAM_NAMES[autopilot]:
            raise FleetError(f"{autopilot} has no parameter {name!r} in the emulator "
                             "(sim_bridge/params.py)", file=file, key_path=f"{key}.{name}")
        out[str(name)] = _num(v, f"{key}.{name}", file)
    return out


def parse_home(value: Any, key: str = "home", file: str | None = None) -> Geodetic:
    """``[lat, lon, alt]`` or ``"lat,lon,alt"`` to a Geodetic."""
    if isinstance(value, str):
        parts = [p.strip() for p in value.split(",")]
        try:
            value = [float(p) for p in parts]
        except ValueError:
            raise FleetError(f"expected LAT,LON,ALT (got {value!r})", file=file,
                             key_path=key) from None
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise FleetError(f"expected [lat_deg, lon_deg, alt_m] (got {value!r})", file=file,
                         key_path=key)
    lat, lon, alt = (_num(x, f"{key}[{i}]", file) for i, x in enumerate(value))
    if not -90 <= lat <= 90 or not -180 <= lon <= 180:
        raise FleetError(f"latitude/longitude out of range (got {lat}, {lon})", file=file,
                         key_path=key)
    return Geodetic(lat, lon, alt)


def parse_faults(value: Any, key: str, file: str | None, base: FaultSpec | None = None
                 ) -> FaultSpec:
    base = base or FaultSpec()
    if value is None:
        return base
    if not isinstance(value, dict):
        raise FleetError(f"expected a mapping of fault keys (got {value!r})", file=file,
                         key_path=key)
    known = set(FaultSpec.keys())
    kw: dict[str, Any] = {}
    for k, v in value.items():
        if k not in known:
            raise FleetError(f"unknown fault key (expected one of {', '.join(sorted(known))})",
                             file=file, key_path=f"{key}.{k}")
        if v is None and k in TIME_KEYS:
            kw[k] = None
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise FleetError(f"expected a number (got {v!r})", file=file, key_path=f"{key}.{k}")
        kw[k] = float(v)
    spec = replace(base, **kw)
    for k, problem in spec.validate():
        raise FleetError(problem, file=file, key_path=f"{key}.{k}")
    return spec


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice in one mapping (PyYAML silently keeps the
    last one, so ``count: 1`` pasted below ``count: 3`` would quietly win)."""


def _unique_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode) -> dict:
    seen: set = set()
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


def load_yaml(path: str | Path) -> dict:
    """Read a fleet YAML into a dict (top-level keys checked)."""
    p = Path(path)
    try:
        data = yaml.load(p.read_text(encoding="utf-8"), Loader=_UniqueKeyLoader)
    except OSError as exc:
        raise FleetError(f"cannot read fleet file: {exc.strerror}", file=str(p)) from exc
    except UnicodeDecodeError as exc:
        raise FleetError(f"cannot read fleet file: not UTF-8 text ({exc.reason} at byte "
                         f"{exc.start})", file=str(p)) from exc
    except yaml.YAMLError as exc:
        # PyYAML's message spans several lines (context, a source excerpt): keep it to one.
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise FleetError(f"{where}not valid YAML ({' '.join(str(problem).split())})",
                         file=str(p)) from exc
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise FleetError("expected a mapping at the top level", file=str(p))
    for k in data:
        if k not in TOP_KEYS:
            raise FleetError(f"unknown key (expected one of {', '.join(sorted(TOP_KEYS))})",
                             file=str(p), key_path=str(k))
    return data


def build_fleet(cfg: dict, file: str | None = None) -> Fleet:
    """Validate a merged configuration (YAML + flags) into a Fleet."""
    autopilot = _choice(cfg.get("autopilot", "px4"), "autopilot", file, ("px4", "ardupilot"))
    model = _choice(cfg.get("model", "calibrated"), "model", file, ("calibrated", "ideal"))
    noise = _choice(cfg.get("noise", "none"), "noise", file, ("none", "sitl"))
    home0 = parse_home(cfg["home"], "home", file) if cfg.get("home") is not None else None
    step = _num(cfg.get("offset_step_m", 2.0), "offset_step_m", file)
    udp_base = int(_num(cfg.get("udp_base", 14540), "udp_base", file, lo=1, integer=True))
    tcp_base = int(_num(cfg.get("tcp_base", 5760), "tcp_base", file, lo=0, integer=True))
    host = str(cfg.get("host", "127.0.0.1"))
    target_host = str(cfg.get("target_host", "127.0.0.1"))
    ready = _num(cfg.get("ready_after_s", 5.0), "ready_after_s", file, lo=0)
    seed = int(_num(cfg.get("seed", 0), "seed", file, integer=True))
    speedup = _num(cfg.get("speedup", 1.0), "speedup", file, lo=1e-3)
    physics_hz = _num(cfg.get("physics_hz", 100.0), "physics_hz", file, lo=1)
    max_stream_hz = cfg.get("max_stream_hz")
    if max_stream_hz is not None:
        max_stream_hz = _num(max_stream_hz, "max_stream_hz", file, lo=0.01)
    faults = parse_faults(cfg.get("faults"), "faults", file)
    udp_mode = _choice(cfg.get("udp_mode", "send"), "udp_mode", file, ("send", "serve"))
    udp_share = int(_num(cfg.get("udp_share", 0), "udp_share", file, lo=0, integer=True))
    if udp_share and udp_mode != "serve":
        raise FleetError("udp_share needs udp_mode: serve", file=file, key_path="udp_share")
    link_default = cfg.get("link")
    if link_default is not None:
        _choice(link_default, "link", file, ("udp", "tcp"))

    entries = cfg.get("vehicles")
    if entries is None:
        count = int(_num(cfg.get("count", 1), "count", file, lo=1, integer=True))
        entries = [{} for _ in range(count)]
    if not isinstance(entries, list) or not entries:
        raise FleetError("expected a non-empty list of vehicles", file=file, key_path="vehicles")

    specs: list[VehicleSpec] = []
    for i, e in enumerate(entries):
        kp = f"vehicles[{i}]"
        if e is None:
            e = {}
        if not isinstance(e, dict):
            raise FleetError(f"expected a mapping (got {e!r})", file=file, key_path=kp)
        for k in e:
            if k not in VEHICLE_KEYS:
                raise FleetError(f"unknown key (expected one of {', '.join(sorted(VEHICLE_KEYS))})",
                                 file=file, key_path=f"{kp}.{k}")
        ap = _choice(e.get("autopilot", autopilot), f"{kp}.autopilot", file, ("px4", "ardupilot"))
        link = _choice(e.get("link", link_default or ("udp" if ap == "px4" else "tcp")),
                       f"{kp}.link", file, ("udp", "tcp"))
        sysid = int(_num(e.get("sysid", i + 1), f"{kp}.sysid", file, lo=1, integer=True))
        if sysid >= 255:
            raise FleetError(f"a vehicle sysid must be 1..254 (got {sysid})", file=file,
                             key_path=f"{kp}.sysid")
        base_home = home0 or DEFAULT_HOME[autopilot]   # one region for a mixed fleet
        if e.get("home") is not None:
            home = parse_home(e["home"], f"{kp}.home", file)
        elif e.get("offset_m") is not None:
            off = e["offset_m"]
            if not isinstance(off, (list, tuple)) or len(off) not in (2, 3):
                raise FleetError(f"expected [north_m, east_m] (got {off!r})", file=file,
                                 key_path=f"{kp}.offset_m")
            n, ea = (_num(x, f"{kp}.offset_m[{j}]", file) for j, x in enumerate(off[:2]))
            home = offset(base_home, n, ea)
        else:
            home = offset(base_home, 0.0, i * step) if i else base_home
        # A real EKF origin comes from a GPS fix on the MAVLink grid (1e-7 deg, 1 mm): snap to
        # it so that GPS_GLOBAL_ORIGIN/HOME_POSITION carry the origin exactly.
        home = Geodetic(round(home.lat_deg * 1e7) / 1e7, round(home.lon_deg * 1e7) / 1e7,
                        round(home.alt_m * 1000) / 1000)
        if "port" in e:
            port = int(_num(e["port"], f"{kp}.port", file, lo=0, integer=True))
        elif link == "udp" and udp_mode == "serve":
            port = 0
        else:
            port = udp_base + i if link == "udp" else tcp_base + 10 * i
        if port > 65535:
            raise FleetError(f"port out of range (got {port})", file=file, key_path=f"{kp}.port")
        group = None
        if link == "udp" and udp_mode == "serve":
            # Bound here, by the emulator itself (0: the OS picks): nothing to race for.
            bind_port, target = port, None
            group = i // udp_share if udp_share else None
        elif link == "udp":
            bind_port, target = 0, (target_host, port)
        else:
            bind_port, target = port, None
        specs.append(VehicleSpec(
            index=i, sysid=sysid, name=str(e.get("name", f"v{sysid}")), autopilot=ap, home=home,
            link=link, bind_host=host, bind_port=bind_port, target=target,
            model=_choice(e.get("model", model), f"{kp}.model", file, ("calibrated", "ideal")),
            ready_after_s=_num(e.get("ready_after_s", ready), f"{kp}.ready_after_s", file, lo=0),
            faults=parse_faults(e.get("faults"), f"{kp}.faults", file, faults),
            seed=int(_num(e.get("seed", seed * 1000 + i), f"{kp}.seed", file, integer=True)),
            max_stream_hz=max_stream_hz, share_group=group,
            noise=_choice(e.get("noise", noise), f"{kp}.noise", file, ("none", "sitl")),
            params=tuple(parse_params(
                e.get("params"), f"{kp}.params", file, ap,
                parse_params(cfg.get("params"), "params", file, ap)).items())))
    # A sysid names a vehicle on its link; in serve mode every vehicle is its own link (its own
    # port, its own peers), so a fleet past 254 vehicles repeats them, as separate radios do.
    ids = [s.sysid for s in specs]
    for g in {s.share_group for s in specs} - {None}:
        in_group = [s.sysid for s in specs if s.share_group == g]
        if len(set(in_group)) != len(in_group):
            raise FleetError(f"duplicate sysids on shared port {g} (vehicles "
                             f"{g * udp_share}..{g * udp_share + len(in_group) - 1}): one port "
                             "is one link", file=file, key_path="vehicles")
    if udp_mode != "serve" and len(set(ids)) != len(ids):
        raise FleetError(f"duplicate sysids {sorted(ids)}", file=file, key_path="vehicles")
    ports = [(s.link, s.bind_port if s.target is None else s.target[1]) for s in specs
             if s.share_group is None]
    ports = [p for p in ports if p[1] != 0]   # 0: each gets its own free port
    if len(set(ports)) != len(ports):
        raise FleetError("two vehicles share a port", file=file, key_path="vehicles")
    key = cfg.get("signing_key")
    return Fleet(vehicles=tuple(specs), speedup=speedup,
                 signing_key=str(key) if key is not None else None, physics_hz=physics_hz)

"""One YAML file describes a formation flight; it is validated once, here, into frozen objects.

Why one place: the simulator, the station and the operator commands all read the same file, so
every mistake a user can make in it is caught at load time with one line naming the file, the
key path and what was expected (``FILE: vehicles[2].offset_m: expected a list of 3 numbers (got
2 items)``), raised as :class:`gcs_formation.errors.ConfigError`. Nothing downstream re-checks.

Units are SI and carried in key names; positions are ENU metres relative to the formation origin.
Every key, its type, default and meaning is documented in docs/config.md.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from gcs_formation.control import PAPER_GAINS, FormationLaw, Gains, Obstacles, Switches, topology
from gcs_formation.errors import ConfigError

__all__ = [
    "ControlConfig",
    "FlightConfig",
    "Geodetic",
    "Geofence",
    "Limits",
    "MqttConfig",
    "MqttTls",
    "SafetyConfig",
    "SigningConfig",
    "StationConfig",
    "VehicleConfig",
    "load_config",
    "parse_config",
]

Variant = Literal["paper", "improved"]
VARIANTS = ("paper", "improved")
SETPOINT_FORMS = ("accel", "vel_accel", "pos_vel_accel")
GAIN_PROFILES = ("config", "flight")
AUTOPILOTS = ("px4", "ardupilot")
TOPOLOGY_KINDS = ("ring", "chain", "complete", "none")
SAFETY_ACTIONS = ("hold", "land", "none")
BROKER_LOSS_ACTIONS = ("continue", "hold", "land")
SIGNING_MODES = ("off", "sign", "require")
LOST_LINK_FAILSAFES = ("keep", "land", "rtl")

# Gains that are divided by somewhere in the law: zero is as wrong as negative.
_STRICTLY_POSITIVE_GAINS = frozenset({"b", "d_o", "r_goal", "sal_delta"})


# --------------------------------------------------------------------------- typed result


@dataclass(frozen=True)
class Geodetic:
    """A WGS-84 point: the formation origin (ENU (0, 0, 0))."""

    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True, kw_only=True, eq=False)
class VehicleConfig:
    """One vehicle: its slot in the formation and, for real flights, how to reach it.

    ``offset_m`` (3,) ENU is the formation offset δ_i from the leader reference; ``start_m`` (3,)
    its initial position in the simulator. ``url``/``sysid``/``compid``/``autopilot`` are only
    used by the ground station (None in purely offline configs).
    """

    name: str
    offset_m: np.ndarray
    start_m: np.ndarray
    url: str | None = None
    sysid: int | None = None
    compid: int = 1
    autopilot: Literal["px4", "ardupilot"] | None = None
    #: This vehicle's MAVLink 2 signing key file (resolved against the flight file's folder);
    #: None: ``station.signing.key_file``. Only the path: the key is read when flying.
    signing_key_file: Path | None = None


@dataclass(frozen=True, kw_only=True)
class SigningConfig:
    """MAVLink 2 signing between the station and its vehicles.

    ``mode``: ``off`` (nothing signed, nothing checked), ``sign`` (everything the station
    sends is signed; what it receives is not checked) or ``require`` (signed both ways: what a
    vehicle sends must be signed with its key and fresh, else it is dropped and counted).
    ``key_file``: the key of every vehicle without its own ``vehicles[i].signing_key_file``.
    """

    mode: Literal["off", "sign", "require"] = "off"
    key_file: Path | None = None


@dataclass(frozen=True, kw_only=True)
class Limits:
    """Hard limits: acceleration norm and speed caps (None = no cap), and what counts as a
    collision (two vehicles closer than ``collision_distance_m`` centre to centre)."""

    accel_mps2: float | None = None
    speed_mps: float | None = None
    collision_distance_m: float = 0.2


@dataclass(frozen=True, kw_only=True)
class ControlConfig:
    """How the law is run: which variant, continuous or sampled, with what latency and lag.

    ``loop_period_s`` None means a continuous loop (the simulator integrates the law every dt);
    a number means a sampled loop with zero-order hold. ``sal_threshold`` overrides the law's
    sal linear-zone half-width δ (None: ``gains.sal_delta``, itself None meaning ``b``).
    ``plant_lag_s`` is the vehicle's first-order acceleration lag (0 = ideal).
    """

    variant: Variant = "improved"
    loop_period_s: float | None = None
    latency_s: float = 0.0
    sal_threshold: float | None = None
    seed: int = 0
    gain_profile: Literal["config", "flight"] = "config"
    setpoint_form: Literal["accel", "vel_accel", "pos_vel_accel"] = "accel"
    predict: bool = True
    plant_lag_s: float = 0.0


@dataclass(frozen=True, kw_only=True)
class MqttTls:
    """TLS to the broker (``station.mqtt.tls``): files are resolved against the flight file."""

    ca_file: Path | None = None
    cert_file: Path | None = None
    key_file: Path | None = None


@dataclass(frozen=True, kw_only=True)
class MqttConfig:
    """``station.mqtt``: the MQTT bridge (docs/mqtt.md). Files are resolved against the flight
    file's folder; their contents (password, operator keys) are read when the bridge starts."""

    url: str
    host: str
    port: int
    username: str | None = None
    password_file: Path | None = None
    topic_root: str | None = None        # None: gcs-formation/<name>
    rate_hz: float = 5.0
    tls: MqttTls | None = None
    operators: tuple[tuple[str, Path], ...] = ()
    max_skew_s: float = 5.0
    nonce_cache: int = 10000
    on_broker_loss: Literal["continue", "hold", "land"] = "continue"
    broker_loss_after_s: float = 10.0


@dataclass(frozen=True, kw_only=True)
class StationConfig:
    """The ground station's own MAVLink identity and loop settings."""

    sysid: int = 255
    compid: int = 190
    rate_hz: float = 50.0
    stale_after_s: float = 0.5
    connect_timeout_s: float = 30.0
    control_socket: str | None = None
    mqtt: MqttConfig | None = None
    signing: SigningConfig = field(default_factory=SigningConfig)


@dataclass(frozen=True, kw_only=True)
class SafetyConfig:
    """What the station's safety supervisor (``gcs_formation.station.supervisor``) does when
    what it measures breaks a limit. Times are station seconds.

    ``action``: the first breach (separation < ``limits.collision_distance_m``, a vehicle inside
    an obstacle, a speed above ``limits.speed_mps`` × (1 + ``speed_margin``), a formation error
    above ``formation_error_max_m``): ``hold`` (the formation holds, the offending vehicles
    leave it and hover), ``land`` (every vehicle lands) or ``none`` (logged only).
    ``second_action``: every later breach. ``debounce_s``: a condition must hold this long on
    every tick before it is a breach; ``clear_s``: an ongoing breach is reported once, and
    again only after it has been clear this long. ``tracking_error_max_m`` /
    ``tracking_timeout_s``: a vehicle farther than this from the position setpoint sent to it
    for this long is out of the formation (None: off).

    The flight-wide checks (docs/safety.md): ``jump_max_m``: a reported position that moved
    this much farther than its velocity explains between two samples (a GPS/estimate jump)
    takes the vehicle out of the formation (None: off). ``battery_low_pct``: a vehicle
    reporting less charge leaves the formation and lands (None: off). ``leader_stall_s``: the
    leader reference, released and not at its target, came less than 0.1 m closer to it in
    this long: the formation holds (None: off). ``operator_timeout_s``: no operator heartbeat
    (control socket) for this long while flying: every vehicle lands (None: off).
    ``lost_link_failsafe``: what the station sets each autopilot's own GCS-loss failsafe to
    before take-off (PX4 NAV_DLL_ACT, ArduPilot FS_GCS_ENABLE): ``keep`` (do not touch it),
    ``land`` or ``rtl``. ``landing_spacing_m``: before a planned landing the footprint is
    spread so that every two vehicles are this far apart in plan view (None: 3 ×
    ``limits.collision_distance_m``; 0: land where they are).
    """

    action: Literal["hold", "land", "none"] = "hold"
    second_action: Literal["hold", "land", "none"] = "land"
    debounce_s: float = 0.1
    clear_s: float = 1.0
    speed_margin: float = 0.1
    formation_error_max_m: float | None = None
    tracking_error_max_m: float | None = 0.4
    tracking_timeout_s: float = 5.0
    jump_max_m: float | None = 1.0
    battery_low_pct: float | None = 20.0
    leader_stall_s: float | None = 30.0
    operator_timeout_s: float | None = None
    lost_link_failsafe: Literal["keep", "land", "rtl"] = "keep"
    landing_spacing_m: float | None = None


@dataclass(frozen=True, kw_only=True, eq=False)
class Geofence:
    """Where the vehicles may be, in ENU metres around the formation origin.

    ``kind == "box"``: ``min_m``/``max_m`` (3,) corners. ``kind == "cylinder"``: vertical axis
    through the origin, ``radius_m`` horizontally, ``min_alt_m``..``max_alt_m`` in z (up).
    """

    kind: Literal["box", "cylinder"]
    min_m: np.ndarray | None = None
    max_m: np.ndarray | None = None
    radius_m: float | None = None
    min_alt_m: float | None = None
    max_alt_m: float | None = None


@dataclass(frozen=True, kw_only=True, eq=False)
class FlightConfig:
    """A validated flight file. Arrays are float64 ENU metres; ``adjacency`` (n, n),
    ``pinning`` (n,) follow the order of ``vehicles``.

    ``switches`` are the variant's switches with the file's ``switches:`` overrides applied;
    ``switch_overrides`` keeps those overrides so that :meth:`with_variant` can re-apply them.
    """

    source: Path
    name: str
    origin: Geodetic | None
    leader_start_m: np.ndarray
    leader_target_m: np.ndarray
    vehicles: tuple[VehicleConfig, ...]
    adjacency: np.ndarray
    pinning: np.ndarray
    gains: Gains
    switches: Switches
    variant: Variant
    obstacles: Obstacles
    limits: Limits
    control: ControlConfig
    station: StationConfig
    geofence: Geofence | None
    switch_overrides: Mapping[str, Any] = field(default_factory=dict)
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.vehicles)

    @property
    def offsets_m(self) -> np.ndarray:
        """(n, 3) formation offsets δ_i."""
        return np.array([v.offset_m for v in self.vehicles], dtype=float)

    @property
    def starts_m(self) -> np.ndarray:
        """(n, 3) initial positions."""
        return np.array([v.start_m for v in self.vehicles], dtype=float)

    def with_variant(self, variant: Variant) -> FlightConfig:
        """The same flight under another variant (the file's switch overrides still apply)."""
        if variant not in VARIANTS:
            raise ConfigError(f"expected one of {', '.join(VARIANTS)} (got {variant!r})",
                              file=str(self.source), key_path="control.variant")
        switches = dataclasses.replace(Switches.for_variant(variant), **self.switch_overrides)
        return dataclasses.replace(
            self, variant=variant, switches=switches,
            control=dataclasses.replace(self.control, variant=variant))

    def effective_gains(self) -> Gains:
        """The gains the law runs with: ``gains`` (profile ``config``) or the loop-design
        flight profile derived from the loop period, latency and plant lag (profile
        ``flight``), with ``control.sal_threshold`` applied as ``sal_delta`` if set."""
        gains = self.gains
        if self.control.gain_profile == "flight":
            from gcs_formation.control.tuning import flight_gains  # owned by loop-design

            period = self.control.loop_period_s or 1.0 / self.station.rate_hz
            gains = flight_gains(period_s=period, latency_s=self.control.latency_s,
                                 lag_s=self.control.plant_lag_s, predict=self.control.predict,
                                 accel_limit_mps2=self.limits.accel_mps2,
                                 relative_damping=self.switches.relative_damping,
                                 base=self.gains)
        if self.control.sal_threshold is not None:
            gains = dataclasses.replace(gains, sal_delta=self.control.sal_threshold)
        return gains

    def law(self, *, gains: Gains | None = None) -> FormationLaw:
        """The formation law this file describes (``gains`` overrides the effective gains)."""
        return FormationLaw(
            gains=gains if gains is not None else self.effective_gains(),
            switches=self.switches,
            offsets_m=self.offsets_m,
            adjacency=self.adjacency.copy(),
            pinning=self.pinning.copy(),
            obstacles=self.obstacles,
            target_m=self.leader_target_m.copy(),
        )


# --------------------------------------------------------------------------- validation helpers


class _Ctx:
    """Carries the file name so that every helper raises a fully qualified one-line error."""

    def __init__(self, file: str):
        self.file = file

    def fail(self, path: str, expected: str, got: Any) -> ConfigError:
        return ConfigError(f"expected {expected} (got {_show(got)})", file=self.file,
                           key_path=path or None)

    def fail_text(self, path: str, text: str) -> ConfigError:
        return ConfigError(text, file=self.file, key_path=path or None)


class _Raw(str):
    """A string shown verbatim in ``(got ...)`` (for counts and descriptions, not values)."""


def _show(value: Any) -> str:
    if isinstance(value, _Raw):
        return str(value)
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else str(value)
    if isinstance(value, Mapping):
        return "a mapping"
    if isinstance(value, list | tuple):
        return f"a list of {len(value)} items"
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _mapping(ctx: _Ctx, value: Any, path: str, allowed: Sequence[str]) -> dict[str, Any]:
    """Check ``value`` is a mapping whose keys are all in ``allowed``; suggest on a typo."""
    if not isinstance(value, Mapping):
        raise ctx.fail(path, "a mapping", value)
    for key in value:
        if not isinstance(key, str) or key not in allowed:
            close = difflib.get_close_matches(str(key), list(allowed), n=1, cutoff=0.5)
            if close:
                text = f"expected a known key (got {str(key)!r}; did you mean {close[0]!r}?)"
            else:
                text = f"expected one of {', '.join(allowed)} (got {str(key)!r})"
            raise ctx.fail_text(_join(path, str(key)), text)
    return dict(value)


def _number(ctx: _Ctx, value: Any, path: str, *, minimum: float | None = None,
            strict: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ctx.fail(path, "a number", value)
    number = float(value)
    if not math.isfinite(number):
        raise ctx.fail(path, "a finite number", number)
    if minimum is not None:
        if strict and number <= minimum:
            raise ctx.fail(path, f"a number > {minimum:g}", value)
        if not strict and number < minimum:
            raise ctx.fail(path, f"a number >= {minimum:g}", value)
    return number


def _opt_number(ctx: _Ctx, value: Any, path: str, **kw: Any) -> float | None:
    return None if value is None else _number(ctx, value, path, **kw)


def _integer(ctx: _Ctx, value: Any, path: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ctx.fail(path, f"an integer in {lo}..{hi}", value)
    if not lo <= value <= hi:
        raise ctx.fail(path, f"an integer in {lo}..{hi}", value)
    return int(value)


def _boolean(ctx: _Ctx, value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise ctx.fail(path, "true or false", value)
    return value


def _string(ctx: _Ctx, value: Any, path: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ctx.fail(path, "a non-empty string", value)
    return value


def _choice(ctx: _Ctx, value: Any, path: str, choices: Sequence[str]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ctx.fail(path, f"one of {', '.join(choices)}", value)
    return value


def _vector(ctx: _Ctx, value: Any, path: str, length: int = 3) -> np.ndarray:
    if not isinstance(value, list | tuple):
        raise ctx.fail(path, f"a list of {length} numbers", value)
    if len(value) != length:
        raise ctx.fail(path, f"a list of {length} numbers", _Raw(f"{len(value)} items"))
    return np.array([_number(ctx, x, f"{path}[{k}]") for k, x in enumerate(value)], dtype=float)


def _list(ctx: _Ctx, value: Any, path: str) -> list[Any]:
    if not isinstance(value, list):
        raise ctx.fail(path, "a list", value)
    return value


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


def _path(ctx: _Ctx, value: Any, path: str) -> Path:
    """A file path from the flight file, relative to the flight file's folder."""
    text = _string(ctx, value, path)
    if "\0" in text:
        raise ctx.fail(path, "a file path", value)
    p = Path(text).expanduser()
    return p if p.is_absolute() else Path(ctx.file).parent / p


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
                 ("accel_mps2", "speed_mps", "collision_distance_m"))
    return Limits(
        accel_mps2=_opt_number(ctx, m.get("accel_mps2"), "limits.accel_mps2",
                               minimum=0.0, strict=True),
        speed_mps=_opt_number(ctx, m.get("speed_mps"), "limits.speed_mps",
                              minimum=0.0, strict=True),
        collision_distance_m=_number(ctx, m.get("collision_distance_m", 0.2),
                                     "limits.collision_distance_m", minimum=0.0),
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


MQTT_KEYS = ("url", "username", "password_file", "topic_root", "rate_hz", "tls", "operators",
             "max_skew_s", "nonce_cache", "on_broker_loss", "broker_loss_after_s")


def parse_mqtt_url(url: str) -> tuple[str, int, str | None, bool]:
    """``mqtt://[user@]host[:port]`` / ``mqtts://...`` → (host, port, user, tls).

    Raises ``ValueError`` with the reason. A password in the URL is refused: it would end up
    in shell histories and logs (use ``password_file``).
    """
    from urllib.parse import urlsplit

    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise ValueError(f"{exc}") from None
    if parts.scheme not in ("mqtt", "mqtts"):
        raise ValueError(f"expected mqtt://host[:port] or mqtts://host[:port] (got scheme "
                         f"{parts.scheme or 'none'!r})")
    if not parts.hostname:
        raise ValueError("no host")
    if parts.password is not None:
        raise ValueError("a password in the URL is refused; use station.mqtt.password_file")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ValueError("expected no path, query or fragment")
    tls = parts.scheme == "mqtts"
    return parts.hostname, port or (8883 if tls else 1883), parts.username, tls


def masked_url(url: str) -> str:
    """``url`` with any password replaced by ``***`` (for messages: never echo a secret)."""
    import re

    return re.sub(r"(//[^/@:]*):[^/@]*@", r"\1:***@", url)


def _file(ctx: _Ctx, value: Any, path: str) -> Path:
    p = Path(_string(ctx, value, path)).expanduser()
    return p if p.is_absolute() else (Path(ctx.file).parent / p)


def mqtt_config(url: str, *, source: str = "--mqtt", base: MqttConfig | None = None
                ) -> MqttConfig:
    """``--mqtt URL``: the file's ``station.mqtt`` with another broker URL, or defaults."""
    try:
        host, port, user, tls = parse_mqtt_url(url)
    except ValueError as exc:
        raise ConfigError(f"{source} {masked_url(url)!r}: {exc}") from None
    if base is None:
        return MqttConfig(url=url, host=host, port=port, username=user,
                          tls=MqttTls() if tls else None)
    return dataclasses.replace(base, url=url, host=host, port=port,
                               username=user or base.username,
                               tls=base.tls or (MqttTls() if tls else None))


def _mqtt(ctx: _Ctx, raw: Any) -> MqttConfig | None:
    if raw is None:
        return None
    path = "station.mqtt"
    m = _mapping(ctx, raw, path, MQTT_KEYS)
    d = MqttConfig(url="", host="", port=0)
    if "url" not in m:
        raise ctx.fail_text(_join(path, "url"), "required (e.g. mqtt://127.0.0.1:1883)")
    url = _string(ctx, m["url"], _join(path, "url"))
    try:
        host, port, user, tls_scheme = parse_mqtt_url(url)
    except ValueError as exc:
        raise ctx.fail_text(_join(path, "url"), str(exc)) from None
    username = m.get("username")
    if username is not None:
        username = _string(ctx, username, _join(path, "username"))
    tls_raw = m.get("tls", tls_scheme)
    tls: MqttTls | None
    if isinstance(tls_raw, bool):
        tls = MqttTls() if tls_raw else None
    else:
        t = _mapping(ctx, tls_raw, _join(path, "tls"), ("ca_file", "cert_file", "key_file"))
        tls = MqttTls(**{k: _file(ctx, v, _join(path, f"tls.{k}")) for k, v in t.items()})
        if (tls.cert_file is None) != (tls.key_file is None):
            raise ctx.fail_text(_join(path, "tls"), "cert_file and key_file go together")
    ops_raw = m.get("operators") or {}
    ops = _mapping(ctx, ops_raw, _join(path, "operators"), list(ops_raw) if isinstance(
        ops_raw, Mapping) else [])
    operators = []
    for op_id, key_file in ops.items():
        if not str(op_id).replace("-", "").replace("_", "").isalnum():
            raise ctx.fail(_join(path, f"operators.{op_id}"),
                           "an operator id of letters, digits, - and _", op_id)
        operators.append((str(op_id), _file(ctx, key_file, _join(path, f"operators.{op_id}"))))
    root = m.get("topic_root")
    if root is not None:
        root = _string(ctx, root, _join(path, "topic_root")).strip("/")
        if any(c in root for c in "+#") or not root:
            raise ctx.fail(_join(path, "topic_root"), "a topic without wildcards", root)
    cache = m.get("nonce_cache", d.nonce_cache)
    return MqttConfig(
        url=url, host=host, port=port, username=username or user,
        password_file=None if m.get("password_file") is None else _file(
            ctx, m["password_file"], _join(path, "password_file")),
        topic_root=root,
        rate_hz=_number(ctx, m.get("rate_hz", d.rate_hz), _join(path, "rate_hz"), minimum=0.0,
                        strict=True),
        tls=tls, operators=tuple(operators),
        max_skew_s=_number(ctx, m.get("max_skew_s", d.max_skew_s), _join(path, "max_skew_s"),
                           minimum=0.0, strict=True),
        nonce_cache=_integer(ctx, cache, _join(path, "nonce_cache"), 16, 10_000_000),
        on_broker_loss=_choice(ctx, m.get("on_broker_loss", d.on_broker_loss),  # type: ignore[arg-type]
                               _join(path, "on_broker_loss"), BROKER_LOSS_ACTIONS),
        broker_loss_after_s=_number(ctx, m.get("broker_loss_after_s", d.broker_loss_after_s),
                                    _join(path, "broker_loss_after_s"), minimum=0.0),
    )


def _station(ctx: _Ctx, raw: Any) -> StationConfig:
    keys = [f.name for f in dataclasses.fields(StationConfig)]
    m = _mapping(ctx, {} if raw is None else raw, "station", keys)
    d = StationConfig()
    sock = m.get("control_socket")
    return StationConfig(
        mqtt=_mqtt(ctx, m.get("mqtt")),
        sysid=_integer(ctx, m.get("sysid", d.sysid), "station.sysid", 1, 255),
        compid=_integer(ctx, m.get("compid", d.compid), "station.compid", 1, 255),
        rate_hz=_number(ctx, m.get("rate_hz", d.rate_hz), "station.rate_hz",
                        minimum=0.0, strict=True),
        stale_after_s=_number(ctx, m.get("stale_after_s", d.stale_after_s),
                              "station.stale_after_s", minimum=0.0, strict=True),
        connect_timeout_s=_number(ctx, m.get("connect_timeout_s", d.connect_timeout_s),
                                  "station.connect_timeout_s", minimum=0.0, strict=True),
        control_socket=None if sock is None else _string(ctx, sock, "station.control_socket"),
        signing=_signing(ctx, m.get("signing")),
    )


def _signing(ctx: _Ctx, raw: Any) -> SigningConfig:
    m = _mapping(ctx, {} if raw is None else raw, "station.signing", ("mode", "key_file"))
    mode = _choice(ctx, m.get("mode", "off"), "station.signing.mode", SIGNING_MODES)
    key = m.get("key_file")
    return SigningConfig(mode=mode,  # type: ignore[arg-type]
                         key_file=None if key is None
                         else _path(ctx, key, "station.signing.key_file"))


def _check_signing(ctx: _Ctx, station: StationConfig,
                   vehicles: tuple[VehicleConfig, ...]) -> None:
    """Signing on: every vehicle needs a key file, its own or the station's."""
    if station.signing.mode == "off" or station.signing.key_file is not None:
        return
    for k, v in enumerate(vehicles):
        if v.signing_key_file is None:
            raise ctx.fail_text(f"vehicles[{k}].signing_key_file",
                                f"expected a key file ({v.name} has none, and "
                                f"station.signing.mode is {station.signing.mode} without "
                                "station.signing.key_file)")


def _geofence(ctx: _Ctx, raw: Any) -> Geofence | None:
    if raw is None:
        return None
    keys = ("kind", "min_m", "max_m", "radius_m", "min_alt_m", "max_alt_m")
    m = _mapping(ctx, raw, "geofence", keys)
    kind = _choice(ctx, m.get("kind"), "geofence.kind", ("box", "cylinder"))
    if kind == "box":
        for key in ("radius_m", "min_alt_m", "max_alt_m"):
            if key in m:
                raise ctx.fail_text(_join("geofence", key),
                                    "expected no such key for kind box (use min_m, max_m)")
        for key in ("min_m", "max_m"):
            if key not in m:
                raise ctx.fail_text(_join("geofence", key),
                                    "expected a list of 3 numbers (missing)")
        lo = _vector(ctx, m["min_m"], "geofence.min_m")
        hi = _vector(ctx, m["max_m"], "geofence.max_m")
        if np.any(hi <= lo):
            raise ctx.fail("geofence.max_m", "every coordinate > geofence.min_m", m["max_m"])
        return Geofence(kind="box", min_m=lo, max_m=hi)
    for key in ("min_m", "max_m"):
        if key in m:
            raise ctx.fail_text(_join("geofence", key),
                                "expected no such key for kind cylinder "
                                "(use radius_m, min_alt_m, max_alt_m)")
    for key in ("radius_m", "min_alt_m", "max_alt_m"):
        if key not in m:
            raise ctx.fail_text(_join("geofence", key), "expected a number (missing)")
    radius = _number(ctx, m["radius_m"], "geofence.radius_m", minimum=0.0, strict=True)
    lo_alt = _number(ctx, m["min_alt_m"], "geofence.min_alt_m")
    hi_alt = _number(ctx, m["max_alt_m"], "geofence.max_alt_m")
    if hi_alt <= lo_alt:
        raise ctx.fail("geofence.max_alt_m", "a number > geofence.min_alt_m", m["max_alt_m"])
    return Geofence(kind="cylinder", radius_m=radius, min_alt_m=lo_alt, max_alt_m=hi_alt)


def _safety(ctx: _Ctx, raw: Any) -> SafetyConfig:
    keys = [f.name for f in dataclasses.fields(SafetyConfig)]
    m = _mapping(ctx, {} if raw is None else raw, "safety", keys)
    d = SafetyConfig()
    return SafetyConfig(
        action=_choice(ctx, m.get("action", d.action), "safety.action",  # type: ignore[arg-type]
                       SAFETY_ACTIONS),
        second_action=_choice(ctx, m.get("second_action", d.second_action),  # type: ignore[arg-type]
                              "safety.second_action", SAFETY_ACTIONS),
        debounce_s=_number(ctx, m.get("debounce_s", d.debounce_s), "safety.debounce_s",
                           minimum=0.0),
        clear_s=_number(ctx, m.get("clear_s", d.clear_s), "safety.clear_s", minimum=0.0),
        speed_margin=_number(ctx, m.get("speed_margin", d.speed_margin), "safety.speed_margin",
                             minimum=0.0),
        formation_error_max_m=_opt_number(ctx, m.get("formation_error_max_m"),
                                          "safety.formation_error_max_m", minimum=0.0,
                                          strict=True),
        tracking_error_max_m=_opt_number(ctx, m.get("tracking_error_max_m",
                                                    d.tracking_error_max_m),
                                         "safety.tracking_error_max_m", minimum=0.0,
                                         strict=True),
        tracking_timeout_s=_number(ctx, m.get("tracking_timeout_s", d.tracking_timeout_s),
                                   "safety.tracking_timeout_s", minimum=0.0),
        jump_max_m=_opt_number(ctx, m.get("jump_max_m", d.jump_max_m), "safety.jump_max_m",
                               minimum=0.0, strict=True),
        battery_low_pct=_opt_percent(ctx, m.get("battery_low_pct", d.battery_low_pct),
                                     "safety.battery_low_pct"),
        leader_stall_s=_opt_number(ctx, m.get("leader_stall_s", d.leader_stall_s),
                                   "safety.leader_stall_s", minimum=0.0, strict=True),
        operator_timeout_s=_opt_number(ctx, m.get("operator_timeout_s"),
                                       "safety.operator_timeout_s", minimum=0.0, strict=True),
        lost_link_failsafe=_choice(ctx, m.get("lost_link_failsafe",  # type: ignore[arg-type]
                                              d.lost_link_failsafe),
                                   "safety.lost_link_failsafe", LOST_LINK_FAILSAFES),
        landing_spacing_m=_opt_number(ctx, m.get("landing_spacing_m"),
                                      "safety.landing_spacing_m", minimum=0.0),
    )


def _opt_percent(ctx: _Ctx, value: Any, path: str) -> float | None:
    v = _opt_number(ctx, value, path, minimum=0.0)
    if v is not None and v > 100.0:
        raise ctx.fail(path, "a percentage in 0..100", value)
    return v


# --------------------------------------------------------------------------- entry points

TOP_LEVEL_KEYS = ("name", "origin", "leader", "vehicles", "topology", "gains", "obstacles",
                  "limits", "control", "switches", "station", "geofence", "safety")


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

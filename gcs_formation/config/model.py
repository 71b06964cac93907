"""The typed result of a flight file: frozen objects, the only form the rest of the code sees
(parsed and checked by :mod:`gcs_formation.config.parse`; every key in docs/config.md)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from gcs_formation.control import FormationLaw, Gains, Obstacles, Switches
from gcs_formation.errors import ConfigError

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
ASSIGN_MODES = ("auto", "fixed")

# Gains that are divided by somewhere in the law: zero is as wrong as negative.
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
    """Hard limits: acceleration norm and speed caps (None = no cap), what counts as a
    collision (two vehicles closer than ``collision_distance_m`` centre to centre), and how
    close to an obstacle's surface a vehicle may come (``obstacle_margin_m``; None: the
    collision distance). The improved variant's flight loop keeps both with its safety
    filter (docs/control.md "Safety filter")."""

    accel_mps2: float | None = None
    speed_mps: float | None = None
    collision_distance_m: float = 0.2
    obstacle_margin_m: float | None = None

    @property
    def obstacle_margin(self) -> float:
        """The margin in force (m): ``obstacle_margin_m``, else the collision distance."""
        return (self.collision_distance_m if self.obstacle_margin_m is None
                else float(self.obstacle_margin_m))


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


@dataclass(frozen=True, kw_only=True)
class FormationConfig:
    """``formation:``: which vehicle flies which slot (docs/config.md ``formation``).

    ``assign_slots``: ``auto`` (default): when the formation starts, the station gives the
    file's slots (its ``offset_m`` values) to the vehicles by the minimum sum of squared
    distances from where they are measured to be (CAPT: straight synchronised paths never
    cross); the file's own assignment whenever it is already that minimum, as it is when the
    vehicles start at or near their own slots. ``fixed``: every vehicle flies its own
    ``offset_m``. ``keep_slots``: vehicles that always fly their own ``offset_m`` under
    ``auto`` (e.g. the one carrying the camera); the others share the remaining slots.
    """

    assign_slots: Literal["auto", "fixed"] = "auto"
    keep_slots: tuple[str, ...] = ()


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
    formation: FormationConfig = field(default_factory=FormationConfig)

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

    def kept_slots(self) -> np.ndarray:
        """(n,) bool: the vehicles that fly their own ``offset_m`` whatever the assignment
        (every one under ``formation.assign_slots: fixed``)."""
        if self.formation.assign_slots == "fixed":
            return np.ones(len(self.vehicles), dtype=bool)
        keep = set(self.formation.keep_slots)
        return np.array([v.name in keep for v in self.vehicles], dtype=bool)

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

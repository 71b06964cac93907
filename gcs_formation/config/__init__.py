"""One YAML file describes a formation flight; it is validated once, here, into frozen objects.

Why one place: the simulator, the station and the operator commands all read the same file, so
every mistake a user can make in it is caught at load time with one line naming the file, the
key path and what was expected (``FILE: vehicles[2].offset_m: expected a list of 3 numbers (got
2 items)``), raised as :class:`gcs_formation.errors.ConfigError`. Nothing downstream re-checks.

Units are SI and carried in key names; positions are ENU metres relative to the formation origin.
Every key, its type, default and meaning is documented in docs/config.md.

Where things are: :mod:`.model` the typed result (frozen dataclasses, the allowed values),
:mod:`.parse` the flight sections and the entry points, :mod:`.station` the station's sections
(``station``, MQTT, signing, ``geofence``, ``safety``), :mod:`._checks` the checks they share.
"""

from gcs_formation.config.model import (
    ASSIGN_MODES,
    AUTOPILOTS,
    BROKER_LOSS_ACTIONS,
    GAIN_PROFILES,
    LOST_LINK_FAILSAFES,
    SAFETY_ACTIONS,
    SETPOINT_FORMS,
    SIGNING_MODES,
    TOPOLOGY_KINDS,
    VARIANTS,
    ControlConfig,
    FlightConfig,
    FormationConfig,
    Geodetic,
    Geofence,
    Limits,
    MqttConfig,
    MqttTls,
    SafetyConfig,
    SigningConfig,
    StationConfig,
    VehicleConfig,
)
from gcs_formation.config.parse import TOP_LEVEL_KEYS, load_config, parse_config
from gcs_formation.config.station import MQTT_KEYS, masked_url, mqtt_config, parse_mqtt_url

__all__ = [
    "ASSIGN_MODES",
    "AUTOPILOTS",
    "BROKER_LOSS_ACTIONS",
    "GAIN_PROFILES",
    "LOST_LINK_FAILSAFES",
    "MQTT_KEYS",
    "SAFETY_ACTIONS",
    "SETPOINT_FORMS",
    "SIGNING_MODES",
    "TOPOLOGY_KINDS",
    "TOP_LEVEL_KEYS",
    "VARIANTS",
    "ControlConfig",
    "FlightConfig",
    "FormationConfig",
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
    "masked_url",
    "mqtt_config",
    "parse_config",
    "parse_mqtt_url",
]

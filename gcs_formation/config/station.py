"""The station's sections of a flight file: ``station`` (with MQTT and signing), ``geofence``,
``safety``; and the ``--mqtt URL`` spelling the CLI shares."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from gcs_formation.config._checks import (
    _choice,
    _Ctx,
    _integer,
    _join,
    _mapping,
    _number,
    _opt_number,
    _path,
    _string,
    _vector,
)
from gcs_formation.config.model import (
    BROKER_LOSS_ACTIONS,
    LOST_LINK_FAILSAFES,
    SAFETY_ACTIONS,
    SIGNING_MODES,
    Geofence,
    MqttConfig,
    MqttTls,
    SafetyConfig,
    SigningConfig,
    StationConfig,
    VehicleConfig,
)
from gcs_formation.errors import ConfigError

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

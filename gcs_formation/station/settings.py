"""The flight file as the station flies it: fleet checks, the start altitude's shift, loop
settings, the supervisor, the law in the flight frame, and the signing keys.

Pure functions of the ``FlightConfig`` (no I/O but reading the key files the flight file names),
shared by the station (``core.Station``), ``fly``'s pre-flight check and ``demo --compare``.

Signing: the MAVLink side (signing, verifying, counting) is ``gcs_formation.mavlink``'s; this
module reads the keys the flight file names (``station.signing``,
``vehicles[i].signing_key_file``; docs/signing.md) and turns the links' counts into the
operator's progress lines and the report's ``link.signing``.
"""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gcs_formation.config import FlightConfig
from gcs_formation.errors import ConfigError, GcsError

DEFAULT_START_ALT_M = 5.0
"""Start altitude: how far above the ground the scenario is flown (see ``scenario_shift``)."""


def scenario_shift(start_alt_m: float) -> np.ndarray:
    """The ENU vector the whole scenario is moved by for flight: ``(0, 0, start_alt_m)``.

    The paper's scenario starts on the ground (z = 0). Vehicles, leader reference, target and
    obstacles all move up by the same vector, so the relative geometry — and every metric —
    is unchanged (the law is translation invariant); the report shifts back down.
    """
    return np.array([0.0, 0.0, float(start_alt_m)])


def check_fleet(config: FlightConfig) -> None:
    """Refuse, before opening anything, what cannot fly: no acceleration cap, no URL, a
    malformed URL, or two vehicles with one sysid on one link."""
    from gcs_formation.errors import UrlError
    from gcs_formation.mavlink.url import parse_url

    if config.limits.accel_mps2 is None:
        # `simulate` may run uncapped; real vehicles never get an uncapped acceleration.
        raise GcsError(f"{config.source}: limits.accel_mps2: required to fly (every setpoint's "
                       "acceleration is capped at it, e.g. 5.0)")
    seen: dict[tuple[str, int], str] = {}
    for i, v in enumerate(config.vehicles):
        if v.url is None or v.sysid is None:
            raise GcsError(f"{config.source}: vehicles: {v.name} has no url/sysid "
                           "(needed to fly; `simulate` does not need them)")
        try:
            parse_url(v.url)
        except UrlError as exc:
            # Say which file and vehicle hold the bad URL, not only the URL itself.
            raise UrlError(f"{config.source}: vehicles[{i}].url ({v.name}): {exc}") from None
        key = (v.url, v.sysid)
        if key in seen:
            raise GcsError(f"{config.source}: vehicles: {seen[key]} and {v.name} both use "
                           f"sysid {v.sysid} on {v.url}; give each vehicle its own sysid")
        seen[key] = v.name


def fleet_autopilots(config: FlightConfig) -> list[str]:
    """Each vehicle's autopilot (px4 where the file does not say)."""
    return [v.autopilot or "px4" for v in config.vehicles]


def station_settings(config: FlightConfig,
                     guidance_accel_mps2: Sequence[float | None] | None = None) -> Any:
    """The controller's ``LoopSettings`` for flight: loop-design's ``tuning.loop_settings`` for
    each vehicle's autopilot when the file flies the flight profile (setpoint form, law input,
    drag feed-forward and acceleration cap per vehicle, period 1/rate, limits, geofence),
    else the file's own form. ``guidance_accel_mps2``: what each vehicle reported as its
    guidance acceleration limit (ArduPilot's WPNAV_ACCEL, m/s^2; None: the default)."""
    from gcs_formation.control import tuning

    fc = flight_config(config)
    autopilots = fleet_autopilots(config) if config.control.gain_profile == "flight" else None
    return tuning.loop_settings(fc, autopilots, guidance_accel_mps2=guidance_accel_mps2)


def loop_profile(config: FlightConfig, autopilot: str) -> dict[str, Any]:
    """The setpoint form the station will send for ``autopilot`` (``tuning.LOOP_PROFILES``
    under the flight profile, else ``control.setpoint_form``)."""
    if config.control.gain_profile != "flight":
        return {"setpoint_form": config.control.setpoint_form}
    from gcs_formation.control import tuning

    return dict(tuning.LOOP_PROFILES.get(autopilot,
                                         {"setpoint_form": config.control.setpoint_form}))


def setpoint_forms(config: FlightConfig) -> dict[str, str]:
    """The setpoint form per autopilot (see :func:`loop_profile`)."""
    return {ap: loop_profile(config, ap)["setpoint_form"] for ap in ("px4", "ardupilot")}


def richest_form(forms: Sequence[str]) -> str:
    order = ["accel", "vel_accel", "pos_vel_accel"]
    return max(forms, key=order.index) if forms else "accel"


def flight_config(config: FlightConfig) -> FlightConfig:
    """The config as the station flies it: a sampled loop at ``station.rate_hz`` (the file's
    ``control.loop_period_s`` when given must match it)."""
    period = 1.0 / config.station.rate_hz
    lp = config.control.loop_period_s
    if lp is not None and abs(lp - period) > 1e-9:
        raise GcsError(f"{config.source}: control.loop_period_s ({lp:g} s) and station.rate_hz "
                       f"({config.station.rate_hz:g} Hz) disagree; the station loop runs at "
                       "station.rate_hz")
    return dataclasses.replace(
        config, control=dataclasses.replace(config.control, loop_period_s=period))


def loop_settings(config: FlightConfig, form: str | None = None, shift_m: Any = None) -> Any:
    """``station_settings`` (kept for callers that name the form: it must match)."""
    settings = station_settings(config)
    if form is not None and form != settings.setpoint_form:
        settings = settings.replace(setpoint_form=form)
    return settings


def build_supervisor(config: FlightConfig, law: Any) -> Any:
    """The safety supervisor for ``config``, with ``law``'s obstacles (the flight frame: moved
    up by the start altitude, like the positions it checks)."""
    from gcs_formation.safety.supervisor import Supervisor

    return Supervisor(config.names, offsets_m=config.offsets_m,
                      collision_distance_m=config.limits.collision_distance_m,
                      speed_limit_mps=config.limits.speed_mps,
                      obstacle_centers_m=law.obstacles.centers_m,
                      obstacle_radii_m=law.obstacles.radii_m, config=config.safety,
                      geofence=config.geofence, target_m=law.target_m)


def shifted_law(config: FlightConfig, shift_m: np.ndarray, settings: Any = None) -> Any:
    """The config's law (the flight profile's gains for ``settings``) with obstacles and
    target moved up by the start altitude."""
    from gcs_formation.control import Obstacles
    from gcs_formation.control.tuning import gains_for_config

    if settings is None:
        settings = station_settings(config)
    law = config.law(gains=gains_for_config(flight_config(config), settings))
    obs = law.obstacles
    moved = Obstacles(centers_m=np.asarray(obs.centers_m, dtype=float).reshape(-1, 3) + shift_m,
                      radii_m=np.asarray(obs.radii_m, dtype=float))
    return dataclasses.replace(law, obstacles=moved, target_m=np.asarray(law.target_m) + shift_m)


# ---------------------------------------------------------------------------- signing

def signing_keys(config: FlightConfig) -> list[Any]:
    """Each vehicle's signing key (``SigningKey``; None with signing off), read from its key
    file; a missing, unsafe (group/other access) or malformed file is a one-line
    ``ConfigError`` naming the flight file, the key and the problem (never the key)."""
    from gcs_formation.mavlink.signing import KeyFileError, load_key_file

    sig = config.station.signing
    if sig.mode == "off":
        return [None] * len(config.vehicles)
    cache: dict[Path, Any] = {}
    keys = []
    for i, v in enumerate(config.vehicles):
        path = v.signing_key_file or sig.key_file
        where = (f"vehicles[{i}].signing_key_file" if v.signing_key_file is not None
                 else "station.signing.key_file")
        if path is None:  # the loader refuses this already; keep the message if not
            raise ConfigError("expected a key file", file=str(config.source), key_path=where)
        if path not in cache:
            try:
                cache[path] = load_key_file(path)
            except KeyFileError as exc:
                raise ConfigError(str(exc), file=str(config.source), key_path=where) from None
        keys.append(cache[path])
    return keys


def signing_rejected(station: Any) -> dict[str, dict[str, int]]:
    """Per vehicle name: telemetry dropped by the signing check, per reason."""
    out: dict[str, dict[str, int]] = {}
    for v in station.config.vehicles:
        link = station.links.get(v.url) if v.url is not None else None
        if link is not None and v.sysid is not None:
            out[v.name] = link.signing_rejected(v.sysid)
    return out


async def watch_signing(station: Any) -> None:
    """Once a second (wall time), a progress line per vehicle whose dropped count grew: the
    operator must know that someone is injecting, or that a key is wrong."""
    seen: dict[str, int] = {}
    while True:
        await asyncio.sleep(1.0)
        for name, counts in signing_rejected(station).items():
            total = sum(counts.values())
            if total > seen.get(name, 0):
                seen[name] = total
                detail = ", ".join(f"{n} {k}" for k, n in counts.items() if n)
                station.note(f"{name}: signing: dropped {detail} so far")

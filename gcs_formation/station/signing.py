"""Signing at the station: each vehicle's key from the flight file, the dropped counts.

The MAVLink side (signing, verifying, counting) is ``gcs_formation.mavlink``'s; this module
reads the keys the flight file names (``station.signing``, ``vehicles[i].signing_key_file``;
docs/signing.md) and turns the links' counts into the operator's progress lines and the
report's ``link.signing``.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

from gcs_formation.config import FlightConfig
from gcs_formation.errors import ConfigError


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


def rejected(station: Any) -> dict[str, dict[str, int]]:
    """Per vehicle name: telemetry dropped by the signing check, per reason."""
    out: dict[str, dict[str, int]] = {}
    for v in station.config.vehicles:
        link = station.links.get(v.url) if v.url is not None else None
        if link is not None and v.sysid is not None:
            out[v.name] = link.signing_rejected(v.sysid)
    return out


async def watch(station: Any) -> None:
    """Once a second (wall time), a progress line per vehicle whose dropped count grew: the
    operator must know that someone is injecting, or that a key is wrong."""
    seen: dict[str, int] = {}
    while True:
        await asyncio.sleep(1.0)
        for name, counts in rejected(station).items():
            total = sum(counts.values())
            if total > seen.get(name, 0):
                seen[name] = total
                detail = ", ".join(f"{n} {k}" for k, n in counts.items() if n)
                station.note(f"{name}: signing: dropped {detail} so far")

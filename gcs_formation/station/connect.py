"""Connecting the fleet: every vehicle heard and placed in the common frame, its limits and
its link's latency read, before the controller is built.

What ``Station.__aenter__`` runs (the agent runs the same for its own vehicle, after opening
its own link). Each step takes the members and what it needs of the station as arguments (the
note callback, the clock's speedup), so this module knows nothing of ``Station``:

* :func:`open_links`: one ``Link`` per distinct URL, with the vehicles' signing keys;
* :func:`open_vehicles`: one ``Vehicle`` per configured vehicle, as a ``fleet.Member``;
* :func:`wait_connected`: HEARTBEAT, streams, EKF origin and a first position from every
  vehicle at once, the live status table meanwhile (``status.LiveTable``);
* :func:`place_in_frame`: the common frame (the flight file's origin, else the first
  vehicle's EKF origin) and each vehicle's placement in it;
* :func:`read_guidance_limits`: each ArduPilot vehicle's WPNAV_ACCEL;
* :func:`read_latencies`: each link's one-way latency (TIMESYNC).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from gcs_formation.errors import GcsError, VehicleTimeout
from gcs_formation.safety.policy import GCS_HEARTBEAT_HZ
from gcs_formation.station.fleet import Member, measure_latencies
from gcs_formation.station.status import LiveTable

Note = Callable[[str], None]

#: Retries of every command the station sends (0.5 s each). A lossy link (20 % each way) loses
#: a third of the command/ack exchanges: 9 attempts fail 1e-4 of the time where the layer's 4
#: fail 2 %.
COMMAND_RETRIES = 8


async def open_links(stack: contextlib.AsyncExitStack, config: Any, keys: Sequence[Any], *,
                     tap: Callable[..., None] | None) -> dict[str, Any]:
    """One ``Link`` per distinct URL of ``config.vehicles`` (entered on ``stack``; ``tap``:
    the flight recorder's, or None), each vehicle's signing key (``keys[i]``, None: unsigned)
    set on its link. Returns URL → ``Link``."""
    from gcs_formation.mavlink import Link

    st = config.station
    links: dict[str, Any] = {}
    for v in config.vehicles:
        assert v.url is not None
        if v.url not in links:
            links[v.url] = await stack.enter_async_context(
                Link(v.url, sysid=st.sysid, compid=st.compid, tap=tap,
                     heartbeat_hz=GCS_HEARTBEAT_HZ))
    require = st.signing.mode == "require"
    for v, key in zip(config.vehicles, keys, strict=True):
        if key is not None:
            assert v.url is not None and v.sysid is not None
            links[v.url].set_signing(v.sysid, key, require=require)
    return links


async def open_vehicles(stack: contextlib.AsyncExitStack, config: Any, links: dict[str, Any],
                        forms: dict[str, str]) -> list[Member]:
    """One ``Vehicle`` per configured vehicle on its link (entered on ``stack``), as a
    ``Member`` with its autopilot's setpoint form (``forms``)."""
    from gcs_formation.mavlink import Vehicle

    st = config.station
    members = []
    for i, v in enumerate(config.vehicles):
        assert v.url is not None and v.sysid is not None
        autopilot = v.autopilot or "px4"
        vehicle = await stack.enter_async_context(
            Vehicle(links[v.url], v.sysid, name=v.name, compid=v.compid,
                    autopilot=autopilot, telemetry_rate_hz=st.rate_hz))
        vehicle.commands.retries = max(vehicle.commands.retries, COMMAND_RETRIES)
        members.append(Member(i, v.name, vehicle, autopilot, forms[autopilot]))
    return members


async def wait_connected(members: Sequence[Member], urls: Sequence[str | None],
                         timeout_s: float, *, table: LiveTable | None,
                         rows: Callable[[], list[dict[str, Any]]]) -> None:
    """Connect every vehicle at once (HEARTBEAT, streams, EKF origin, first position),
    showing ``table`` (``rows()``) meanwhile. ``urls[m.index]``: the vehicle's URL, for the
    message of a vehicle not heard. ``timeout_s`` is real (wall) seconds."""

    async def one(m: Member) -> None:
        url = urls[m.index]
        v = m.vehicle
        await v.connect(timeout_s)
        m.state = "streams"
        try:
            await v.wait_for(lambda t: t.local_position is not None, timeout_s,
                             "LOCAL_POSITION_NED")
            await v.wait_origin(timeout_s)
        except VehicleTimeout as exc:
            raise VehicleTimeout(f"{str(exc).removeprefix(m.name + ': ')} on {url}",
                                 vehicle=m.name) from None
        m.state = "ready"

    tasks = [asyncio.ensure_future(one(m)) for m in members]
    try:
        while True:
            if table is not None:
                table.update(rows())
            done = [t for t in tasks if t.done()]
            for t in done:
                if t.exception() is not None:
                    raise t.exception()  # type: ignore[misc]
            if len(done) == len(tasks):
                break
            await asyncio.wait(tasks, timeout=0.25, return_when=asyncio.FIRST_EXCEPTION)
        if table is not None:
            table.update(rows())
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if table is not None:
            table.finish()


def place_in_frame(members: Sequence[Member], origin: Any) -> Any:
    """The common frame (``origin``: the config's, else None for the first vehicle's EKF
    origin) with every member placed in it; returns the ``CommonFrame``."""
    from gcs_formation.frames import CommonFrame

    frame = CommonFrame(origin or members[0].telemetry.origin)
    for m in members:
        m.placement = frame.place(m.telemetry.origin)
        m.origin_offset_m = np.asarray(m.placement.offset_m, dtype=float)
        m.state = "connected"
    return frame


async def read_guidance_limits(members: Sequence[Member], note: Note) -> None:
    """Each ArduPilot vehicle's WPNAV_ACCEL (its GUIDED shaper's acceleration limit): its
    model is capped below it (``tuning.LOOP_PROFILES``, docs/sitl.md). Read, not assumed:
    a vehicle tuned softer than the default would otherwise be asked for more than it
    follows. A failed read keeps the default, and says so."""
    async def one(m: Member) -> None:
        if m.autopilot != "ardupilot":
            return
        try:
            value = float(await m.vehicle.get_param("WPNAV_ACCEL", timeout_s=1.0,
                                                    retries=2))
        except GcsError as exc:
            note(f"{m.name}: WPNAV_ACCEL not read ({exc}); assuming ArduPilot's "
                 "default 250 cm/s^2")
            return
        if not (value > 0 and value < 1e4):
            note(f"{m.name}: WPNAV_ACCEL = {value:g} cm/s^2 is not usable; assuming "
                 "ArduPilot's default 250 cm/s^2")
            return
        m.guidance_accel_mps2 = value / 100.0

    await asyncio.gather(*(one(m) for m in members))


async def read_latencies(members: Sequence[Member], speedup: float, note: Note) -> None:
    """The links' one-way latency (TIMESYNC): a late setpoint is followed late, and a late
    sample is older than its receive time says (docs/station.md, "Latency")."""
    lat = await measure_latencies(list(members), speedup)
    known = [x for x in lat if x is not None]
    missing = [m.name for m, x in zip(members, lat, strict=True) if x is None]
    if known:
        note("link latency (half the TIMESYNC round trip): " + ", ".join(
            f"{m.name} {1000 * x:.0f} ms" for m, x in zip(members, lat, strict=True)
            if x is not None) + (f"; {', '.join(missing)} did not answer" if missing
                                 else ""))

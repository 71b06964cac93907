"""The sim-bridge process: all vehicles in one asyncio loop, one fixed-rate physics loop.

The loop advances simulated time in fixed steps of 1/physics_hz sim seconds, paced against the
wall clock times the speed-up. When the machine cannot keep up it runs slower rather than
jumping (sim time never skips), so timeouts and rates stay consistent in sim time.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import sys
import time
from typing import Any, TextIO

from sim_bridge import fleetplant
from sim_bridge.clock import SimClock
from sim_bridge.fleet import Fleet
from sim_bridge.link import FaultyEndpoint, SharedUdp, TcpEndpoint, UdpEndpoint
from sim_bridge.signing import parse_key
from sim_bridge.stats import format_table
from sim_bridge.truth import TruthRecorder
from sim_bridge.vehicle import Vehicle, VehicleSpec

log = logging.getLogger(__name__)
MAX_CATCHUP_STEPS = 25
MIN_SLEEP_WALL_S = 0.002


def _endpoint(spec: VehicleSpec, shared: dict[int, SharedUdp]) -> Any:
    if spec.link == "udp" and spec.share_group is not None:
        group = shared.get(spec.share_group)
        if group is None:
            group = shared[spec.share_group] = SharedUdp((spec.bind_host, spec.bind_port))
        return group.port_for(spec.sysid)
    if spec.link == "udp":
        return UdpEndpoint((spec.bind_host, spec.bind_port), spec.target)
    return TcpEndpoint((spec.bind_host, spec.bind_port))


def build_vehicles(fleet: Fleet, clock: SimClock,
                   shared: dict[int, SharedUdp] | None = None) -> list[Vehicle]:
    key = parse_key(fleet.signing_key) if fleet.signing_key else None
    vehicles = []
    shared = {} if shared is None else shared
    for spec in fleet.vehicles:
        ep = _endpoint(spec, shared)
        v = Vehicle(spec, clock, signing_key=key, endpoint=ep)
        if spec.faults.active:
            # The wrapper needs the vehicle's stats; swap it in front of the raw endpoint.
            wrapped = FaultyEndpoint(ep, v.faults, clock, v.stats)
            wrapped.sink = v.on_frame
            v.endpoint = wrapped
        vehicles.append(v)
    return vehicles


async def serve(fleet: Fleet, *, truth_path: str | None = None, truth_hz: float = 50.0,
                out: TextIO = sys.stdout, stop: asyncio.Event | None = None,
                duration_s: float | None = None, ports_file: str | None = None) -> int:
    """Run until SIGINT/SIGTERM (or ``stop`` is set, or ``duration_s`` sim seconds); print stats.

    ``ports_file``: where to write every vehicle's bound port (JSON, see :func:`write_ports`)
    once all are bound, before the ready line."""
    clock = SimClock(fleet.speedup)
    shared: dict[int, SharedUdp] = {}
    vehicles = build_vehicles(fleet, clock, shared)
    # Vehicles with a plain environment step together (sim_bridge.fleetplant); a vehicle's
    # control and streams stay its own, before and after the step.
    batch = fleetplant.bind([v.plant for v in vehicles])
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    truth = TruthRecorder(truth_path, truth_hz) if truth_path else None
    started: list[Vehicle] = []
    try:
        for v in vehicles:
            await v.start()
            started.append(v)
            log.info("%s", v.describe())
        for v in vehicles:
            print(f"sim-bridge: {v.describe()}", file=out)
        if ports_file is not None:
            write_ports(ports_file, vehicles)
        print("sim-bridge: ready", file=out, flush=True)
        await _physics_loop(vehicles, clock, fleet.physics_hz, stop, truth, duration_s,
                            list(shared.values()), batch)
    finally:
        for v in started:
            v.close()
        if truth is not None:
            truth.close()
        rows = [(v.sysid, v.name, v.stats) for v in vehicles]
        print(format_table(rows), file=out, flush=True)
    return 0


def _step_fleet(fleet: fleetplant.FleetPhysics, dt: float) -> fleetplant.FleetPhysics | None:
    try:
        fleet.step(dt)
    except Exception:
        # Never expected; the scalar step is the reference, so fall back to it for good.
        log.exception("vectorised physics failed; stepping every vehicle on its own")
        fleet.unbind()
        for p, cmd in zip(fleet.plants, fleet._last_cmd, strict=True):
            if cmd is not None:
                p.step(cmd, dt)
        return None
    return fleet


def write_ports(path: str, vehicles: list[Vehicle]) -> None:
    """``{"vehicles": [{"sysid", "name", "link", "host", "port"}]}``: the ports as bound (a
    vehicle given port 0 reports the one the OS picked). Written to a temporary name and
    renamed, so a reader never sees half a file."""
    rows = [{"sysid": v.sysid, "name": v.name, "link": v.spec.link, "host": v.spec.bind_host,
             "port": int(v.endpoint.local_port)} for v in vehicles]
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump({"vehicles": rows}, f)
    os.replace(tmp, path)


async def _physics_loop(vehicles: list[Vehicle], clock: SimClock, physics_hz: float,
                        stop: asyncio.Event, truth: TruthRecorder | None,
                        duration_s: float | None, shared: list[SharedUdp] | None = None,
                        batch: fleetplant.FleetPhysics | None = None) -> None:
    dt = 1.0 / physics_hz
    max_lag_s = MAX_CATCHUP_STEPS * dt
    while not stop.is_set():
        target = clock.wall_target_s()
        if target - clock.sim_s > max_lag_s:
            # Behind (loaded machine): slow down instead of skipping sim time.
            clock.slip(target - clock.sim_s - dt)
            target = clock.wall_target_s()
        while clock.sim_s + dt <= target + 1e-12:
            clock.sim_s += dt
            for v in vehicles:
                try:
                    v.control(dt)
                except Exception:
                    v.log_error("tick failed")
                    v.stats.reject("handler_error")
            if batch is not None:
                batch = _step_fleet(batch, dt)
            for v in vehicles:
                try:
                    v.after_step(dt)
                except Exception:
                    v.log_error("tick failed")
                    v.stats.reject("handler_error")
            for group in shared or ():
                group.flush()   # every vehicle's frames of this step, packed together
            if truth is not None:
                truth.sample(clock.sim_s, vehicles)
            if duration_s is not None and clock.sim_s >= duration_s:
                stop.set()
                break
        wake = clock.wall_of(clock.sim_s + dt)
        delay = max(MIN_SLEEP_WALL_S, wake - time.monotonic())
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), timeout=delay)

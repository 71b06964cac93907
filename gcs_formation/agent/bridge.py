"""An agent's MQTT side and its process (the distributed mode, docs/distributed.md).

``AgentBridge`` is the station's ``MqttBridge`` with an agent's topics: it publishes under
``<root>/agent/<vehicle>/`` only (what the broker's ACL lets an agent write: ``online`` with
its last will, ``events``, ``ack/<operator>``, and ``nav`` at the loop rate, right after each
tick), takes the flight's signed commands from ``<root>/cmd/+`` (the same ``Verifier``: a
nonce is executed at most once for the life of the process, across reconnections) and hears
its neighbours' ``nav``. Reconnection (0.5 s doubling to 5 s) and the broker-loss policy
(``station.mqtt.on_broker_loss`` after ``broker_loss_after_s``) are the bridge's own.

``run_agent`` is the ``gcs-formation agent`` process: connect the vehicle, serve the commands
until the vehicle has flown and landed (``exit_when_landed``) or a signal, land safely on the
way out, write the agent's log.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from pathlib import Path
from typing import Any

import aiomqtt

from gcs_formation.agent.station import AgentOperator, AgentStation
from gcs_formation.errors import GcsError
from gcs_formation.mqtt.bridge import MqttBridge, _dumps, _still_running, topic_root
from gcs_formation.station.clock import StationClock


class AgentBridge(MqttBridge):
    """See the module docstring. ``st``: the ``AgentStation``."""

    def __init__(self, st: AgentStation, cfg: Any, operator: Any):
        super().__init__(st, cfg, operator)
        self.agent = st
        self.flight_root = topic_root(cfg, st.config.name)
        self.root = f"{self.flight_root}/agent/{st.vehicle_name}"
        self.cmd_root = self.flight_root
        self.stats.update(nav_published=0, nav_received=0)
        self._nav_prefix = f"{self.flight_root}/agent/"

    async def _subscribe(self, client: aiomqtt.Client) -> None:
        await super()._subscribe(client)
        for i in self.agent.sensed:
            await client.subscribe(f"{self.flight_root}/agent/{self.st.names[i]}/nav", qos=0)

    def _other_message(self, topic: str, data: bytes) -> None:
        if topic.startswith(self._nav_prefix) and topic.endswith("/nav"):
            name = topic[len(self._nav_prefix):-len("/nav")]
            self.stats["nav_received"] += 1
            self.agent.on_nav(name, data)

    async def _publish_state(self, client: aiomqtt.Client) -> None:
        """``nav`` after every tick of the loop, and at ``station.rate_hz`` while it is not
        running (before the formation, after landing), so neighbours always know where this
        vehicle is."""
        st = self.agent
        wake = st.nav_wake
        period = st.clock.to_wall_s(1.0 / st.config.station.rate_hz)
        topic = f"{self.root}/nav"
        while True:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(period):
                    await wake.wait()
            wake.clear()
            await client.publish(topic, _dumps(st.nav_message()), qos=0)
            _still_running()
            self.stats["nav_published"] += 1


async def run_agent(config: Any, vehicle: str, *, reference_from: str | None = None,
                    neighbours: str = "all", speedup: float = 1.0, start_alt_m: float = 5.0,
                    output: Path | None = None, exit_when_landed: bool = False) -> int:
    """The agent process (see the module docstring). Returns the exit status."""
    import signal
    import sys

    from gcs_formation.station import mission

    mq = config.station.mqtt
    if mq is None:
        raise GcsError(f"{config.source}: an agent needs a broker: station.mqtt in the file "
                       "or --mqtt URL")
    me = asyncio.current_task()
    assert me is not None
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop.set)
    status = 0
    async with AgentStation(config, vehicle, reference_from=reference_from,
                            neighbours=neighbours, clock=StationClock(speedup),
                            start_alt_m=start_alt_m, live_table=False) as st:
        bridge = AgentBridge(st, mq, AgentOperator(st))
        st.mqtt = bridge  # type: ignore[attr-defined]
        async with bridge:
            ref = st.names[st.reference_index]
            st.note(f"agent {vehicle}: ready; neighbours "
                    f"{', '.join(st.names[i] for i in st.sensed) or 'none'}; leader reference "
                    f"{'published here' if st.is_reference else 'from ' + ref}")
            flew = False
            while not stop.is_set():
                tel = st.me.telemetry
                if tel.armed:
                    flew = True
                if st.state in ("landing", "aborted") and flew:
                    with contextlib.suppress(GcsError):
                        await mission.wait_landed(st, timeout_s=120.0)
                if (exit_when_landed and flew and not tel.armed
                        and st.state in ("landing", "landed", "aborted")):
                    break
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(0.1):
                        await stop.wait()
            if stop.is_set():
                st.note(f"agent {vehicle}: signal: holding, then landing")
                with contextlib.suppress(GcsError):
                    await mission.safe_end(st)
                    await mission.wait_landed(st, timeout_s=120.0)
                status = 130
            st.log.stop()
            await st.stop_loop()
        if output is not None:
            write_agent_output(st, output)
            print(f"gcs-formation: agent {vehicle}: log in {output}", file=sys.stderr,
                  flush=True)
    return status


def write_agent_output(st: AgentStation, folder: Path) -> None:
    """``<folder>/<vehicle>.npz`` (the flight log as this agent saw it) and
    ``<folder>/<vehicle>.json`` (clock, loop and MQTT figures, events) for the merged report
    of ``demo --distributed``."""
    import numpy as np

    from gcs_formation.flightlog.trajectories import write_json

    folder.mkdir(parents=True, exist_ok=True)
    name = st.vehicle_name
    has_log = len(st.log) > 0
    if has_log:
        st.log.save_npz(folder / f"{name}.npz")
    loop = st.loop
    ages = st.log.ages_s() if has_log else np.zeros((0, len(st.names)))
    own = ages[:, st.own] if ages.size else np.zeros(0)
    others = np.delete(ages, st.own, axis=1) if ages.size else np.zeros((0, 0))
    others = others[np.isfinite(others)]

    def pct(a: Any, q: float) -> float | None:
        a = np.asarray(a, dtype=float)
        a = a[np.isfinite(a)]
        return float(np.percentile(a, q)) if a.size else None

    info = {
        "vehicle": name, "index": st.own, "names": list(st.names),
        "is_reference": st.is_reference, "unix_at_zero": st.unix_at_zero,
        "speedup": st.clock.speedup, "t0_s": st.log.t0, "samples": len(st.log),
        "loop": loop.stats() if loop is not None else {},
        "own_state_age_s": {"mean": float(np.mean(own)) if own.size else None,
                            "p99": pct(own, 99)},
        "neighbour_state_age_s": {"mean": float(np.mean(others)) if others.size else None,
                                  "p99": pct(others, 99), "max": pct(others, 100)},
        "mqtt": st.mqtt.stats if getattr(st, "mqtt", None) is not None else {},
        "nav_refused": {r.name: r.malformed for r in st.remotes if r is not None},
        "final_state": st.state, "vehicle_status": st.status_rows(), "events": st.events,
        "safety": st.safety_summary(), "t_unix_written": time.time(),
    }
    write_json(folder / f"{name}.json", json.loads(json.dumps(info, default=str)))

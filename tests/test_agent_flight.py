"""The distributed mode end to end: one ``gcs-formation agent`` process per vehicle, a real
mosquitto (password file, ACL), a real ``sim-bridge``, a real operator client signing commands.

tests/data/station-three.yaml as the station's flight tests fly it (ArduPilot personality,
ideal model, speedup 2, a neighbour stale after 1 s of station time).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from gcs_formation.emulator import EmulatorProcess
from gcs_formation.mqtt.auth import read_key_file, write_key_file
from gcs_formation.mqtt.broker import LocalBroker
from gcs_formation.mqtt.fleet_operator import FleetOperator
from tests.mqtt_helpers import validate
from tests.test_station_flight import scenario

SPEEDUP = 2.0


@dataclass
class Flight:
    broker: LocalBroker
    key: bytes
    names: list[str]
    procs: dict[str, subprocess.Popen[Any]]
    root: str
    out: Path

    def operator(self, agents: list[str] | None = None) -> FleetOperator:
        return FleetOperator("127.0.0.1", self.broker.port, username="operator",
                             password=self.broker.password("operator"), operator="operator",
                             key=self.key, topic_root=self.root,
                             agents=self.names if agents is None else agents)

    def info(self, name: str) -> dict[str, Any]:
        return dict(json.loads((self.out / f"{name}.json").read_text()))

    def log(self, name: str) -> str:
        return (self.out / f"{name}.log").read_text()


@contextlib.contextmanager
def flight(tmp: Path, *, broker_loss_after_s: float) -> Iterator[Flight]:
    path, fleet, _ = scenario(tmp, autopilot="ardupilot", stale_after_s=1.0, speedup=SPEEDUP)
    raw = yaml.safe_load(path.read_text())
    names = [v["name"] for v in raw["vehicles"]]
    out = tmp / "agents"
    out.mkdir()
    with LocalBroker(tmp / "mqtt", operators=["operator"], dashboards=[], agents=names) as b:
        key_file = tmp / "operator.key"
        write_key_file(key_file)
        # A long skew: a copy delivered again after the outage must be refused by the nonce
        # cache, not by the clock.
        raw["station"]["mqtt"] = {"url": b.url, "operators": {"operator": str(key_file)},
                                  "on_broker_loss": "land", "max_skew_s": 300,
                                  "broker_loss_after_s": broker_loss_after_s}
        path.write_text(yaml.safe_dump(raw))
        with EmulatorProcess(fleet, workdir=tmp):
            procs: dict[str, subprocess.Popen[Any]] = {}
            try:
                for nm in names:
                    procs[nm] = subprocess.Popen(
                        [sys.executable, "-m", "gcs_formation", "agent", str(path),
                         "--vehicle", nm, "--password-file", str(b.password_file(nm)),
                         "--output", str(out), "--exit-when-landed", "--speedup",
                         f"{SPEEDUP:g}", "--start-alt", "2"],
                        stdout=(out / f"{nm}.log").open("w"), stderr=subprocess.STDOUT,
                        env=dict(os.environ, PYTHONUNBUFFERED="1"))
                yield Flight(b, read_key_file(key_file, "operator"), names, procs,
                             f"gcs-formation/{raw['name']}", out)
            finally:
                for p in procs.values():
                    if p.poll() is None:
                        p.terminate()
                for p in procs.values():
                    try:
                        p.wait(timeout=60)
                    except subprocess.TimeoutExpired:
                        p.kill()
                        p.wait()


async def until(what: str, cond: Any, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not within {timeout_s:g} s")
        await asyncio.sleep(0.05)


def ref_speed(op: FleetOperator, name: str) -> float:
    ref = (op.nav.get(name) or {}).get("ref")
    return float(np.linalg.norm(ref["vel_enu_mps"])) if ref else 0.0


async def take_off_and_start(op: FleetOperator) -> tuple[str, bytes]:
    """arm, takeoff, start (its signed payload is returned, to replay); the reference moves."""
    await op.wait_online(90)
    for cmd in ("arm", "takeoff"):
        acks = await op.command(cmd, timeout_s=90)
        assert all(a["ok"] for a in acks.values()), acks
    cid, payload = op.sign("start")
    await op.publish(payload)
    acks = await op.acks(cid, timeout_s=60)
    assert sorted(acks) == sorted(op.agents) and all(a["ok"] for a in acks.values()), acks
    await until("the leader reference moves", lambda: ref_speed(op, "a") > 0.1, 30)
    check_navs(op)
    return cid, payload


def check_navs(op: FleetOperator) -> None:
    """Every agent's latest nav fits the schema; only the reference agent's carries a ref."""
    for nm, msg in op.nav.items():
        validate("agent_nav", msg)
        assert (msg["ref"] is not None) == (nm == "a"), msg
        assert msg["meas"] is not None and msg["law"] is not None


def wait_exit(f: Flight, names: list[str], timeout_s: float) -> None:
    for nm in names:
        try:
            f.procs[nm].wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pytest.fail(f"agent {nm} did not land and exit:\n{f.log(nm)[-3000:]}")


@pytest.mark.slow
def test_broker_lost_mid_flight_agents_hold_reconnect_resume_and_no_command_runs_twice(
        tmp_path: Path) -> None:
    with flight(tmp_path, broker_loss_after_s=20.0) as f:
        async def body() -> None:
            async with f.operator() as op:
                cid, start = await take_off_and_start(op)
            # The broker dies mid-flight and comes back on the same port 1.5 s later.
            f.broker.stop()
            await asyncio.sleep(1.5)
            f.broker.start()
            async with f.operator() as op:
                await op.wait_online(30)       # every agent reconnected by itself
                # Meanwhile every agent's neighbours went stale: the formation holds, the
                # reference braked to rest and stays held.
                await until("every agent holds", lambda: all(
                    (op.nav.get(nm) or {}).get("state") == "holding" for nm in f.names), 10)
                await until("the reference at rest", lambda: ref_speed(op, "a") == 0.0, 10)
                assert op.nav["a"]["ref"]["held"]
                check_navs(op)
                # The start sent before the outage, delivered again: refused by every agent.
                await op.publish(start)
                again = await op.acks(cid, timeout_s=30)
                assert sorted(again) == sorted(f.names), again
                assert all(not a["accepted"] and a["reason"] == "replay"
                           for a in again.values()), again
                # A new start re-admits the neighbours and releases the reference.
                acks = await op.command("start", timeout_s=30)
                assert all(a["ok"] for a in acks.values()), acks
                await until("the formation flies again", lambda: all(
                    (op.nav.get(nm) or {}).get("in_formation")
                    and op.nav[nm]["state"] == "formation" for nm in f.names)
                    and not op.nav["a"]["ref"]["held"], 20)
            # The broker dies for good: after broker_loss_after_s every agent lands (policy).
            f.broker.stop()

        asyncio.run(body())
        wait_exit(f, f.names, 120)
        for nm in f.names:
            info = f.info(nm)
            events = "\n".join(info["events"])
            assert info["final_state"] == "landed", events[-2000:]
            assert info["vehicle_status"][0]["landed"] == "on_ground"
            assert not info["vehicle_status"][0]["armed"]
            # Each signed command executed once: two different starts, the replay refused.
            assert events.count(": operator: start (id ") == 2, events
            assert events.count("rejected, not executed: replay") == 1, events
            assert "out of the formation, the formation holds" in events
            assert "mqtt: connected to" in events and " again after " in events
            assert "landing every vehicle (on_broker_loss land)" in events
            assert info["safety"]["incidents"] == 0, info["safety"]


@pytest.mark.slow
def test_a_stale_neighbour_leaves_the_formation_and_the_others_hold(tmp_path: Path) -> None:
    with flight(tmp_path, broker_loss_after_s=20.0) as f:
        async def body() -> None:
            async with f.operator() as op:
                await take_off_and_start(op)
                # Agent c dies (its process is killed): a and b stop hearing from it.
                f.procs["c"].send_signal(signal.SIGKILL)
                f.procs["c"].wait(timeout=10)
                await until("a and b hold", lambda: all(
                    (op.nav.get(nm) or {}).get("state") == "holding" for nm in ("a", "b")), 10)
                await until("the reference at rest", lambda: ref_speed(op, "a") == 0.0, 10)
            async with f.operator(["a", "b"]) as op:
                acks = await op.command("land", timeout_s=30)
                assert all(a["ok"] for a in acks.values()), acks

        asyncio.run(body())
        wait_exit(f, ["a", "b"], 120)
        for nm in ("a", "b"):
            info = f.info(nm)
            events = "\n".join(info["events"])
            assert "neighbour c: state from the broker older than 1 s: out of the formation" \
                in events, events[-2000:]
            assert info["final_state"] == "landed"
            assert info["safety"]["incidents"] == 0, info["safety"]

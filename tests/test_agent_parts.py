"""The distributed mode's parts without a flight: a neighbour's nav message (parsed whole or
refused whole), the ACL an agent flies under (a real mosquitto), the delay relay (real TCP)."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.agent.station import RemoteMember
from gcs_formation.mqtt.broker import LocalBroker
from tests.mqtt_helpers import publish_as

ROOT = "gcs-formation/f"


def nav(**over: object) -> dict:
    msg = {"vehicle": "b", "t_unix_s": 1000.0, "hold_seq": 2, "in_formation": True,
           "state": "formation",
           "meas": {"t_unix_s": 999.9, "pos_enu_m": [1, 2, 3], "vel_enu_mps": [0, 0, 0.5],
                    "latency_s": 0.002},
           "law": {"t_unix_s": 999.95, "pos_enu_m": [1, 2, 3.1], "vel_enu_mps": [0, 0, 0.5],
                   "accel_enu_mps2": [0, 0, 0]},
           "ref": None}
    msg.update(over)
    return msg


def test_a_nav_message_moves_to_the_receivers_clock():
    r = RemoteMember(1, "b")
    # The receiver's monotonic clock reads 50.0 when its wall clock reads 1000.0.
    r.update(nav(), now_mono=50.0, now_unix=1000.0)
    st = r.latest_state()
    assert st is not None
    np.testing.assert_allclose(st.pos_m, [1, 2, 3])
    assert st.stamp_mono == pytest.approx(49.9)
    assert r.latency_s == pytest.approx(0.002)
    assert r.law is not None and r.law[3] == pytest.approx(49.95)
    assert r.in_formation and r.pending_hold_seq == 2


@pytest.mark.parametrize("bad", [
    {"meas": {"t_unix_s": 999.9, "pos_enu_m": [1, 2], "vel_enu_mps": [0, 0, 0]}},
    {"meas": {"t_unix_s": 999.9, "pos_enu_m": [1, 2, float("nan")], "vel_enu_mps": [0, 0, 0]}},
    {"meas": {"pos_enu_m": [1, 2, 3], "vel_enu_mps": [0, 0, 0]}},
    {"law": {"t_unix_s": 1.0, "pos_enu_m": [1, 2, 3], "vel_enu_mps": [0, 0, 0]}},
    {"ref": {"t_unix_s": "soon", "pos_enu_m": [0, 0, 0], "vel_enu_mps": [0, 0, 0],
             "accel_enu_mps2": [0, 0, 0]}},
])
def test_a_bad_nav_message_is_refused_whole(bad: dict):
    r = RemoteMember(1, "b")
    r.update(nav(), now_mono=50.0, now_unix=1000.0)
    before = r.latest_state()
    with pytest.raises((ValueError, KeyError, TypeError)):
        r.update(nav(in_formation=False, **bad), now_mono=51.0, now_unix=1001.0)
    # Nothing of it was kept: the old state ages (and goes stale), the flags are the old ones.
    assert r.latest_state() is before and r.in_formation and r.received == 1


def test_an_agent_writes_only_its_own_topics_and_reads_the_commands(tmp_path: Path):
    with LocalBroker(tmp_path / "b", operators=["op"], dashboards=[], agents=["a", "b"]) as b:
        pw = b.password("a")
        # PUBACK 0 (delivered) or 16 (accepted, no subscriber yet); 135: not authorized.
        assert publish_as(b.port, "a", pw, f"{ROOT}/agent/a/nav", b"{}") in (0, 16)
        assert publish_as(b.port, "a", pw, f"{ROOT}/agent/b/nav", b"{}") == 135
        assert publish_as(b.port, "a", pw, f"{ROOT}/cmd/op", b"{}") == 135
        assert publish_as(b.port, "a", pw, f"{ROOT}/state/a", b"{}") == 135
        assert publish_as(b.port, "op", b.password("op"), f"{ROOT}/agent/a/nav", b"{}") == 135
    acl = (tmp_path / "b" / "mosquitto.acl").read_text()
    assert "user a\ntopic write gcs-formation/+/agent/a/#" in acl
    assert "topic read gcs-formation/+/cmd/#" in acl.split("user a\n")[1].split("user b")[0]
    assert "topic read gcs-formation/+/agent/+/ack/op" in acl


def test_the_delay_relay_carries_both_ways_in_order(tmp_path: Path):
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    got: list[bytes] = []

    def echo() -> None:
        conn, _ = srv.accept()
        with conn:
            while data := conn.recv(65536):
                got.append(data)
                conn.sendall(data.upper())

    t = threading.Thread(target=echo, daemon=True)
    t.start()
    p = subprocess.Popen([sys.executable, "-m", "gcs_formation.mqtt.delay_proxy", "--target",
                          f"127.0.0.1:{port}", "--delay-ms", "20"], stdout=subprocess.PIPE,
                         text=True)
    try:
        assert p.stdout is not None
        line = p.stdout.readline()
        assert line.startswith("delay-proxy: ready"), line
        via = int(line.split()[-1])
        with socket.create_connection(("127.0.0.1", via), timeout=10) as c:
            sent = b"".join(f"chunk {i};".encode() for i in range(200))
            for i in range(200):
                c.sendall(f"chunk {i};".encode())
            back = b""
            while len(back) < len(sent):
                back += c.recv(65536)
        assert back == sent.upper()
        assert b"".join(got) == sent
    finally:
        p.terminate()
        p.wait(timeout=10)
        srv.close()


def test_the_delay_relay_refuses_a_bad_target():
    r = subprocess.run([sys.executable, "-m", "gcs_formation.mqtt.delay_proxy", "--target",
                        "nowhere", "--delay-ms", "5"], capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 2 and "--target HOST:PORT" in r.stderr


def test_two_bridged_brokers_carry_the_agents_topics_both_ways(tmp_path: Path):
    import asyncio

    import aiomqtt

    from gcs_formation.cli.demo_distributed import bridge_conf

    async def exchange(p1: int, pw1: str, p2: int, pw2: str) -> tuple[bytes, bytes]:
        async with aiomqtt.Client("127.0.0.1", p1, username="a", password=pw1) as a, \
                aiomqtt.Client("127.0.0.1", p2, username="b", password=pw2) as b:
            await a.subscribe(f"{ROOT}/agent/b/nav")
            await b.subscribe(f"{ROOT}/agent/a/nav")
            got: dict[str, bytes] = {}

            async def first(c: aiomqtt.Client, key: str) -> None:
                async for m in c.messages:
                    got[key] = bytes(m.payload)  # type: ignore[arg-type]
                    return

            async with asyncio.timeout(30):
                ta = asyncio.create_task(first(a, "a"))
                tb = asyncio.create_task(first(b, "b"))
                while not (ta.done() and tb.done()):
                    # The bridge subscribes a moment after it connects: publish until heard.
                    await a.publish(f"{ROOT}/agent/a/nav", b"from a on broker 1", qos=1)
                    await b.publish(f"{ROOT}/agent/b/nav", b"from b on broker 2", qos=1)
                    await asyncio.sleep(0.2)
            return got["a"], got["b"]

    with LocalBroker(tmp_path / "b1", operators=[], dashboards=[], agents=["a", "b"],
                     bridges=["bridge"]) as b1, \
            LocalBroker(tmp_path / "b2", operators=[], dashboards=[], agents=["a", "b"],
                        extra_conf=bridge_conf("to-b1", b1.port, b1.password("bridge"))) as b2:
        at_a, at_b = asyncio.run(exchange(b1.port, b1.password("a"), b2.port, b2.password("b")))
    assert at_a == b"from b on broker 2" and at_b == b"from a on broker 1"


DATA = Path(__file__).parent / "data" / "station-three.yaml"


def _gcs(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gcs_formation", *args], capture_output=True,
                          text=True, timeout=60, cwd=cwd)


@pytest.mark.parametrize("edit, args, says", [
    (None, ["--vehicle", "zed", "--mqtt", "mqtt://127.0.0.1:1"], "no vehicle named 'zed'"),
    (None, ["--vehicle", "a"], "an agent needs a broker: station.mqtt"),
    ("no-origin", ["--vehicle", "a", "--mqtt", "mqtt://127.0.0.1:1"], "origin: required by"),
    (None, ["--vehicle", "a", "--mqtt", "mqtt://127.0.0.1:1", "--reference-from", "zed"],
     "--reference-from 'zed': no such vehicle"),
    (None, ["--vehicle", "a", "--mqtt", "mqtt://127.0.0.1:1", "--speedup", "0"],
     "--speedup: expected a finite number > 0"),
])
def test_agent_refuses_bad_input_with_one_line(tmp_path: Path, edit: str | None,
                                               args: list[str], says: str):
    import yaml

    raw = yaml.safe_load(DATA.read_text())
    if edit == "no-origin":
        raw.pop("origin")
    path = tmp_path / "flight.yaml"
    path.write_text(yaml.safe_dump(raw))
    r = _gcs("agent", str(path), *args, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gcs-formation: error: "), r.stderr
    assert says in lines[0], lines[0]


@pytest.mark.parametrize("args, says", [
    (["--bridged"], "--bridged and --broker-latency-ms go with --distributed"),
    (["--distributed", "--compare"], "--distributed: --signing, --mqtt and --compare"),
    (["--distributed", "--broker-latency-ms", "-5"], "--broker-latency-ms: expected 0 to"),
])
def test_demo_distributed_refuses_what_it_cannot_fly(tmp_path: Path, args: list[str],
                                                     says: str):
    r = _gcs("demo", "--scenario", str(DATA), "--output", str(tmp_path / "out"), *args,
             cwd=tmp_path)
    assert r.returncode == 2 and says in r.stderr, r.stderr


def _station(vehicle: str, **kw: object):
    import io

    from gcs_formation.agent.station import AgentStation
    from gcs_formation.config import load_config

    five = Path(__file__).resolve().parent.parent / "vehicles" / "paper-five.yaml"
    return AgentStation(load_config(five), vehicle, out=io.StringIO(), **kw)


def test_whom_an_agent_hears_and_who_publishes_the_reference():
    st = _station("follower2")
    assert st.names[st.reference_index] == "leader" and not st.is_reference
    assert [st.names[i] for i in st.sensed] == ["leader", "follower1", "follower3", "follower4"]
    # The ring: follower2 listens to follower1 and follower3; and the reference agent.
    ring = _station("follower2", neighbours="topology")
    assert [ring.names[i] for i in ring.sensed] == ["leader", "follower1", "follower3"]
    assert _station("leader").is_reference
    assert _station("leader", reference_from="follower4").names[
        _station("leader", reference_from="follower4").reference_index] == "follower4"


def test_a_malformed_nav_is_counted_and_said_and_a_good_one_kept():
    import json

    st = _station("follower1")
    st.on_nav("leader", b"not json")
    st.on_nav("leader", json.dumps([1, 2]).encode())
    st.on_nav("nobody", b"{}")          # not a vehicle of the flight: ignored
    r = st.by_name["leader"]
    assert r.malformed == 2 and r.latest_state() is None
    assert sum("nav from leader refused" in e for e in st.events) == 2
    st.on_nav("leader", json.dumps(nav(vehicle="leader")).encode())
    assert r.received == 1 and r.latest_state() is not None

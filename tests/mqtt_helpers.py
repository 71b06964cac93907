"""Real MQTT clients for the tests: a dashboard that records everything it hears (paho, in
its own network thread) and an operator that signs and sends commands (aiomqtt)."""

from __future__ import annotations

import asyncio
import json
import threading
import time
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema
import paho.mqtt.client as paho

from gcs_formation.mqtt.broker import LocalBroker
from gcs_formation.mqtt.client import send_command

SCHEMA_PATH = (Path(__file__).resolve().parent.parent / "gcs_formation" / "mqtt"
               / "schema.json")


@cache
def schema() -> dict[str, Any]:
    return json.loads(SCHEMA_PATH.read_text())


@cache
def _validator(definition: str) -> Any:
    s = schema()
    full = {"$ref": f"#/$defs/{definition}", "$defs": s["$defs"]}
    jsonschema.Draft202012Validator.check_schema(full)
    return jsonschema.Draft202012Validator(full)


def validate(definition: str, payload: dict[str, Any]) -> None:
    """Raise ``jsonschema.ValidationError`` unless ``payload`` fits ``$defs/definition``."""
    _validator(definition).validate(payload)


def definition_for(root: str, topic: str) -> str:
    rest = topic[len(root) + 1:]
    head = rest.split("/", 1)[0]
    return {"online": "online", "state": "vehicle_state", "formation": "formation_state",
            "events": "event", "ack": "ack", "cmd": "command"}[head]


class Dashboard:
    """Subscribes to ``<root>/#`` as ``user`` and keeps every message (topic, payload dict,
    retained flag, wall receive time). Reconnects by itself when the broker comes back."""

    def __init__(self, port: int, password: str, root: str, user: str = "dashboard"):
        self.root = root
        self.messages: list[tuple[str, dict[str, Any], bool, float]] = []
        self.raw_errors: list[str] = []
        self._lock = threading.Lock()
        self.connected = threading.Event()
        c = paho.Client(paho.CallbackAPIVersion.VERSION2, protocol=paho.MQTTv5)
        c.username_pw_set(user, password)
        c.reconnect_delay_set(0.2, 1.0)
        c.on_connect = self._on_connect
        c.on_message = self._on_message
        c.on_disconnect = lambda *a: self.connected.clear()
        self.client = c
        c.connect("127.0.0.1", port, keepalive=5)
        c.loop_start()
        assert self.connected.wait(10), "dashboard could not connect"

    def _on_connect(self, client: Any, userdata: Any, flags: Any, rc: Any, props: Any) -> None:
        client.subscribe(f"{self.root}/#", qos=1)
        self.connected.set()

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        try:
            data = json.loads(msg.payload)
        except ValueError:
            self.raw_errors.append(msg.topic)
            return
        with self._lock:
            self.messages.append((msg.topic, data, bool(msg.retain), time.monotonic()))

    def on(self, suffix: str) -> list[dict[str, Any]]:
        with self._lock:
            return [d for t, d, _, _ in self.messages if t == f"{self.root}/{suffix}"]

    def all(self) -> list[tuple[str, dict[str, Any], bool, float]]:
        with self._lock:
            return list(self.messages)

    def wait_for(self, what: str, cond: Any, timeout_s: float = 60.0) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = cond()
            if got:
                return got
            time.sleep(0.1)
        raise AssertionError(f"dashboard: {what}: not seen within {timeout_s:g} s")

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


def command(broker: LocalBroker, root: str, operator: str, key: bytes, cmd: str,
            args: dict[str, Any] | None = None, *, payload: bytes | None = None,
            user: str | None = None, timeout_s: float = 90.0) -> dict[str, Any]:
    """Send one signed command as ``operator`` (logged in as ``user``, default the operator)
    and return the station's ack."""
    user = user or operator
    return asyncio.run(send_command(
        "127.0.0.1", broker.port, username=user, password=broker.password(user),
        operator=operator, key=key, topic_root=root, cmd=cmd, args=args,
        timeout_s=timeout_s, payload=payload))


def publish_as(port: int, user: str, password: str, topic: str, payload: bytes,
               timeout_s: float = 10.0) -> int:
    """Publish once at QoS 1 as ``user`` and return the broker's PUBACK reason code
    (0 accepted, 135 not authorized by the ACL)."""
    done = threading.Event()
    codes: list[int] = []

    def on_publish(client: Any, userdata: Any, mid: Any, rc: Any, props: Any) -> None:
        codes.append(int(rc.value if hasattr(rc, "value") else rc))
        done.set()

    c = paho.Client(paho.CallbackAPIVersion.VERSION2, protocol=paho.MQTTv5)
    c.username_pw_set(user, password)
    c.on_publish = on_publish
    c.connect("127.0.0.1", port, keepalive=5)
    c.loop_start()
    try:
        c.publish(topic, payload, qos=1)
        assert done.wait(timeout_s), "no PUBACK"
    finally:
        c.loop_stop()
        c.disconnect()
    return codes[0]

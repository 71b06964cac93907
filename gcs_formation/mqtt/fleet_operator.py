"""An operator's client for a distributed flight: one signed command, every agent's ack.

``FleetOperator`` (async context manager) keeps one MQTT connection: it publishes signed
commands on ``<root>/cmd/<operator>`` (``mqtt.auth``), collects the acks each agent
publishes on ``<root>/agent/<vehicle>/ack/<operator>``, and keeps every agent's latest ``nav``
(what ``demo --distributed`` watches for arrival and landing). What ``demo --distributed``,
``benchmarks/distributed.py`` and the tests drive.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import secrets
import time
from collections.abc import Sequence
from typing import Any

import aiomqtt

from gcs_formation.errors import LinkError
from gcs_formation.mqtt.auth import sign_command
from gcs_formation.mqtt.bridge import NODELAY


class FleetOperator:
    """``agents``: the vehicle names whose agents must answer every command."""

    def __init__(self, host: str, port: int, *, username: str, password: str, operator: str,
                 key: bytes, topic_root: str, agents: Sequence[str]):
        self.host, self.port = host, port
        self.username, self.password = username, password
        self.operator, self.key = operator, key
        self.root = topic_root
        self.agents = list(agents)
        self.nav: dict[str, dict[str, Any]] = {}
        self.nav_t: dict[str, float] = {}
        self.online: dict[str, bool] = {}
        self._acks: dict[str, dict[str, dict[str, Any]]] = {}
        self._got = asyncio.Event()
        self._client: aiomqtt.Client | None = None
        self._task: asyncio.Task[None] | None = None
        self._stack: contextlib.AsyncExitStack | None = None

    async def __aenter__(self) -> FleetOperator:
        self._stack = contextlib.AsyncExitStack()
        try:
            self._client = await self._stack.enter_async_context(aiomqtt.Client(
                self.host, self.port, username=self.username, password=self.password,
                identifier=f"operator-{self.operator}-{secrets.token_hex(3)}",
                protocol=aiomqtt.ProtocolVersion.V5, timeout=10.0, socket_options=NODELAY))
            await self._client.subscribe(f"{self.root}/agent/+/ack/{self.operator}", qos=1)
            await self._client.subscribe(f"{self.root}/agent/+/nav", qos=0)
            await self._client.subscribe(f"{self.root}/agent/+/online", qos=1)
        except aiomqtt.MqttError as exc:
            await self._stack.aclose()
            raise LinkError(f"MQTT broker {self.host}:{self.port}: {exc}") from exc
        self._task = asyncio.create_task(self._receive(), name="operator: receive")
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, aiomqtt.MqttError):
                await self._task
        if self._stack is not None:
            with contextlib.suppress(aiomqtt.MqttError):
                await self._stack.aclose()

    async def _receive(self) -> None:
        assert self._client is not None
        pre = f"{self.root}/agent/"
        async for m in self._client.messages:
            topic = str(m.topic)
            if not topic.startswith(pre):
                continue
            name, _, kind = topic[len(pre):].partition("/")
            try:
                body = json.loads(m.payload if isinstance(m.payload, bytes | bytearray | str)
                                  else str(m.payload))
            except json.JSONDecodeError:
                continue
            if not isinstance(body, dict):
                continue
            if kind == "nav":
                self.nav[name] = body
                self.nav_t[name] = time.monotonic()
            elif kind == "online":
                self.online[name] = bool(body.get("online"))
            elif kind.startswith("ack/"):
                self._acks.setdefault(str(body.get("id")), {})[name] = body
                self._got.set()

    def sign(self, cmd: str, args: dict[str, Any] | None = None, vehicle: str | None = None,
             command_id: str | None = None) -> tuple[str, bytes]:
        """(id, payload) of a signed command (kept by a test to replay it)."""
        cid = command_id or secrets.token_hex(6)
        topic = f"{self.root}/cmd/{self.operator}"
        return cid, sign_command(self.key, operator=self.operator, topic=topic, cmd=cmd,
                                 args=args, vehicle=vehicle, command_id=cid)

    async def publish(self, payload: bytes) -> None:
        assert self._client is not None
        await self._client.publish(f"{self.root}/cmd/{self.operator}", payload, qos=1)

    async def acks(self, command_id: str, *, timeout_s: float, want: int | None = None
                   ) -> dict[str, dict[str, Any]]:
        """The acks of ``command_id`` by agent, once ``want`` (default: every agent) arrived
        or ``timeout_s`` passed."""
        need = len(self.agents) if want is None else want
        deadline = time.monotonic() + timeout_s
        while len(self._acks.get(command_id, {})) < need:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            self._got.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(min(left, 0.5)):
                    await self._got.wait()
        return dict(self._acks.get(command_id, {}))

    async def command(self, cmd: str, args: dict[str, Any] | None = None,
                      vehicle: str | None = None, *, timeout_s: float = 60.0
                      ) -> dict[str, dict[str, Any]]:
        """Sign and send ``cmd``; every agent's ack. Raises ``LinkError`` if one is missing
        after ``timeout_s``."""
        cid, payload = self.sign(cmd, args, vehicle)
        await self.publish(payload)
        got = await self.acks(cid, timeout_s=timeout_s)
        missing = [a for a in self.agents if a not in got]
        if missing:
            raise LinkError(f"{cmd}: no ack from {', '.join(missing)} within {timeout_s:g} s")
        return got

    async def wait_online(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not all(self.online.get(a) and a in self.nav for a in self.agents):
            if time.monotonic() > deadline:
                missing = [a for a in self.agents if not self.online.get(a)]
                raise LinkError(f"agents not online after {timeout_s:g} s: "
                                f"{', '.join(missing) or '(no nav yet)'}")
            await asyncio.sleep(0.1)


def failed(acks: dict[str, dict[str, Any]]) -> list[str]:
    """``agent: why`` for every ack that is not ok."""
    return [f"{a}: {b.get('reason') or b.get('error') or b.get('results')}"
            for a, b in acks.items() if not b.get("ok")]

"""The MQTT bridge: the state stream out, authenticated commands in (docs/mqtt.md).

One consumer of ``station.state.StateStream``. Topics under ``<root>`` (``station.mqtt.
topic_root``, default ``gcs-formation/<flight name>``):

=====================  =====  ======  ===================================================
topic                  QoS    retain  payload (schema in ``schema.json``)
=====================  =====  ======  ===================================================
``online``             1      yes     ``online/1``; the broker publishes ``online: false``
                                      as the station's last will if it vanishes
``state/<vehicle>``    0      no      ``vehicle-state/1`` at ``rate_hz`` (station time)
``formation``          0      no      ``formation-state/1`` at ``rate_hz``
``events``             1      no      ``event/1``: modes, refusals, failsafes, safety, ...
``cmd/<operator>``     1      no      signed commands in (``mqtt.auth``)
``ack/<operator>``     1      no      ``ack/1``: one per command, per-vehicle results
=====================  =====  ======  ===================================================

Broker lost (the policy, docs/mqtt.md#broker-lost): MQTT is a supervisory channel, never part
of the formation loop, so the flight goes on under the station's own mission and safety
supervisor; state samples are not queued (stale by the time they could go), events and acks
are (bounded, oldest dropped and counted) and go out after the reconnection. The bridge
retries every 0.5 s doubling to 5 s. After ``broker_loss_after_s`` without the broker,
``on_broker_loss`` applies once per outage: ``continue`` (default) nothing more, ``hold``
stops the formation where it is (the leader reference stops; streaming goes on), ``land``
lands every vehicle. A command is executed at most once: its nonce is remembered across
reconnections, so a redelivered or replayed copy is refused.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import ssl
import time
from typing import Any

import aiomqtt

from gcs_formation.config import MqttConfig
from gcs_formation.errors import ConfigError, GcsError
from gcs_formation.mqtt.auth import AuthError, Verifier, read_key_file, read_secret_file
from gcs_formation.station.core import Station
from gcs_formation.station.state import (
    SCHEMA_PREFIX,
    WATCH_PERIOD_S,
    EventQueue,
    StateStream,
)

RECONNECT_FIRST_S = 0.5
RECONNECT_MAX_S = 5.0
KEEPALIVE_S = 5
#: Acks and commands are small: without TCP_NODELAY each may wait ~40 ms for a delayed ACK.
NODELAY = ((socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),)


def _still_running() -> None:
    """Raise ``CancelledError`` if this task was cancelled but the cancellation got lost.

    Python 3.11's ``asyncio.wait_for`` (which aiomqtt awaits in ``publish`` and on exit)
    drops a cancellation that arrives as its inner future completes; a loop that goes on
    after that would keep the bridge (and the station's exit) waiting forever.
    """
    task = asyncio.current_task()
    if task is not None and task.cancelling():
        raise asyncio.CancelledError


def topic_root(cfg: MqttConfig, flight_name: str) -> str:
    return cfg.topic_root or f"gcs-formation/{flight_name}"


def tls_context(cfg: MqttConfig) -> ssl.SSLContext | None:
    if cfg.tls is None:
        return None
    try:
        ctx = ssl.create_default_context(
            cafile=None if cfg.tls.ca_file is None else str(cfg.tls.ca_file))
        if cfg.tls.cert_file is not None and cfg.tls.key_file is not None:
            ctx.load_cert_chain(str(cfg.tls.cert_file), str(cfg.tls.key_file))
    except (OSError, ssl.SSLError) as exc:
        raise ConfigError(f"station.mqtt.tls: {exc}") from None
    return ctx


def password(cfg: MqttConfig) -> str | None:
    if cfg.password_file is None:
        return None
    return read_secret_file(cfg.password_file, "station.mqtt.password_file")


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()


class MqttBridge:
    """An async context manager: on enter it reads the password and operator keys (a bad
    file raises ``ConfigError`` before anything connects) and starts its tasks in its own
    TaskGroup; on exit it publishes ``online: false`` and cancels them. Not re-entrant.

    ``operator``: the command handler (``operator.commands.Operator``).
    """

    def __init__(self, st: Station, cfg: MqttConfig, operator: Any):
        self.st = st
        self.cfg = cfg
        self.operator = operator
        self.root = topic_root(cfg, st.config.name)
        #: Where commands come from (``<cmd_root>/cmd/<operator>``): the flight's root; an
        #: agent (station/agent_mqtt.py) publishes under its own root but takes the flight's
        #: commands.
        self.cmd_root = self.root
        self.connected = False
        self.stats: dict[str, int] = {"state_published": 0, "formation_published": 0,
                                      "events_published": 0, "acks_published": 0,
                                      "commands_accepted": 0, "commands_rejected": 0,
                                      "connections": 0, "state_skipped": 0}
        self._stack: contextlib.AsyncExitStack | None = None
        self._closing = False
        self._tg: asyncio.TaskGroup | None = None
        self._client: aiomqtt.Client | None = None
        self._lost_at: float | None = None
        self._policy_applied = False
        self._commands: set[asyncio.Task[None]] = set()
        self._wake = asyncio.Event()   # an ack or an event is queued
        self._acks = EventQueue(1000, wake=self._wake)
        self._events: EventQueue | None = None
        self._stream: StateStream | None = None
        self._verifier: Verifier | None = None
        self._password: str | None = None
        self._tls: ssl.SSLContext | None = None

    # -- lifecycle -------------------------------------------------------------------------

    async def __aenter__(self) -> MqttBridge:
        if self._stack is not None:
            raise RuntimeError("MqttBridge is not re-entrant")
        cfg = self.cfg
        self._password = password(cfg)
        keys = {op: read_key_file(path, op) for op, path in cfg.operators}
        self._verifier = Verifier(keys, max_skew_s=cfg.max_skew_s, cache_size=cfg.nonce_cache)
        self._tls = tls_context(cfg)
        self._stream = StateStream.of(self.st)
        self._events = self._stream.subscribe(1000, wake=self._wake)
        self._stack = contextlib.AsyncExitStack()
        self._tg = await self._stack.enter_async_context(asyncio.TaskGroup())
        self._tg.create_task(self._connection(), name="mqtt: connection")
        self._tg.create_task(self._watch_loss(), name="mqtt: changes, broker-loss policy")
        ops = ", ".join(self._verifier.operators) or "none (every command will be refused)"
        self.st.note(f"mqtt: bridge to {cfg.url} as {cfg.username or '(anonymous)'}, topics "
                     f"{self.root}/..., state at {cfg.rate_hz:g} Hz; operators: {ops}",
                     kind="broker")
        return self

    async def __aexit__(self, *exc: object) -> None:
        self._closing = True
        client = self._client
        if client is not None and self.connected:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._flush_and_close(client), timeout=3.0)
        assert self._tg is not None and self._stack is not None
        tasks = list(self._tg._tasks)  # type: ignore[attr-defined]
        for _ in range(10):
            for t in tasks:
                t.cancel()
            # A cancellation lost inside aiomqtt (see _still_running) is simply repeated.
            _, pending = await asyncio.wait(tasks, timeout=0.5)
            if not pending:
                break
            tasks = list(pending)
        await self._stack.aclose()
        if self._stream is not None and self._events is not None:
            self._stream.unsubscribe(self._events)

    async def _flush_and_close(self, client: aiomqtt.Client) -> None:
        # What is queued (the last acks and events) goes before the goodbye.
        assert self._events is not None
        while len(self._acks) or len(self._events):
            await self._send_one(client)
        await client.publish(f"{self.root}/online", self._online(False), qos=1, retain=True)

    # -- payloads --------------------------------------------------------------------------

    def _online(self, online: bool, reason: str = "") -> bytes:
        return _dumps({"schema": f"{SCHEMA_PREFIX}/online/1", "flight": self.st.config.name,
                       "online": online, "t_unix_s": round(time.time(), 4),
                       "reason": reason or ("running" if online else "station stopped"),
                       "station": {"host": socket.gethostname(), "pid": os.getpid()},
                       "vehicles": list(self.st.names), "topic_root": self.root,
                       "state_rate_hz": self.cfg.rate_hz})

    # -- the connection --------------------------------------------------------------------

    def _client_for(self) -> aiomqtt.Client:
        cfg = self.cfg
        will = aiomqtt.Will(f"{self.root}/online",
                            self._online(False, "connection lost (last will)"), qos=1,
                            retain=True)
        client = aiomqtt.Client(
            cfg.host, cfg.port, username=cfg.username, password=self._password,
            identifier=f"gcs-formation-{self.st.config.name}-{os.getpid()}",
            protocol=aiomqtt.ProtocolVersion.V5, will=will, tls_context=self._tls,
            keepalive=KEEPALIVE_S, timeout=10.0, socket_options=NODELAY)
        # One state sample is a publish per vehicle at once: not a "concerning" backlog.
        client.pending_calls_threshold = 2 * (len(self.st.members) + 1) + 20
        return client

    async def _session(self) -> None:
        """One connection: announce, subscribe, publish and receive until it fails."""
        async with self._client_for() as client:
            self._client = client
            await client.publish(f"{self.root}/online", self._online(True), qos=1, retain=True)
            await self._subscribe(client)
            self.connected = True
            self.stats["connections"] += 1
            outage = self._lost_at
            self._lost_at = None
            self._policy_applied = False
            again = ("" if outage is None
                     else f" again after {self.st.clock.now_s() - outage:.1f} s")
            self.st.note(f"mqtt: connected to {self.cfg.url}{again}", kind="broker")
            try:
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(self._publish_state(client), name="mqtt: state")
                    tg.create_task(self._publish_queue(client), name="mqtt: events, acks")
                    tg.create_task(self._receive(client), name="mqtt: commands")
            except Exception as exc:
                # Lost now, not once aiomqtt's exit has given up on its DISCONNECT (up to its
                # timeout): the broker-loss policy counts from here.
                self._mark_lost(_reason(exc))
                raise

    def _mark_lost(self, reason: str) -> None:
        """Note the outage once (the first failure after a connection, or the first failed
        attempt) and start its clock."""
        if not self.connected and self._lost_at is not None:
            return
        what = "lost" if self.connected else "not reachable"
        self.connected = False
        self._client = None
        self._lost_at = self.st.clock.now_s()
        self.st.note(f"mqtt: broker {self.cfg.url} {what} ({reason}); the flight goes on "
                     f"(on_broker_loss {self.cfg.on_broker_loss} after "
                     f"{self.cfg.broker_loss_after_s:g} s); reconnecting", kind="broker")

    async def _connection(self) -> None:
        delay = RECONNECT_FIRST_S
        me = asyncio.current_task()
        while True:
            # A failed session can leave this task's cancel count raised (its TaskGroup and
            # aiomqtt cancel it as the connection dies); a stale count would change how the
            # next session's TaskGroup treats a failing child. A real cancellation still
            # arrives (it is pending, not counted) and _closing says when it is ours.
            while me is not None and me.cancelling():
                me.uncancel()
            before = self.stats["connections"]
            try:
                await self._session()
                reason = "connection closed"
            except Exception as exc:  # the broker went away (or a bug): never stop flying
                reason = _reason(exc)
            if self._closing:
                # Our exit's cancellation was lost inside aiomqtt (see _still_running; the
                # task's own cancelling() count is no guide here: the session's TaskGroup
                # cancels and uncancels this task when a child fails).
                raise asyncio.CancelledError
            if self.stats["connections"] > before:
                delay = RECONNECT_FIRST_S   # it had connected: retry soon
            self._mark_lost(reason)
            await asyncio.sleep(delay)
            delay = min(RECONNECT_MAX_S, 2 * delay)

    async def _watch_loss(self) -> None:
        from gcs_formation.station import mission

        assert self._stream is not None
        while True:
            await self.st.clock.sleep(WATCH_PERIOD_S)
            # Mode and armed changes become events whether or not the broker is there.
            self._stream.check_changes()
            lost = self._lost_at
            if lost is None or self._policy_applied:
                continue
            if self.st.clock.now_s() - lost < self.cfg.broker_loss_after_s:
                continue
            self._policy_applied = True
            policy = self.cfg.on_broker_loss
            st = self.st
            if policy == "continue":
                continue
            flying = st.loop is not None and st.loop_running
            if policy == "hold" and flying and st.loop is not None:
                st.loop.hold_formation("MQTT broker lost (on_broker_loss hold)")
                st.state = "holding"
            elif policy == "land" and flying:
                st.note("mqtt: broker lost: landing every vehicle (on_broker_loss land)",
                        kind="broker")
                try:
                    await mission.land(st)
                except GcsError as exc:
                    st.note(f"mqtt: landing failed: {exc}", kind="refused")

    async def _publish_state(self, client: aiomqtt.Client) -> None:
        assert self._stream is not None
        period = 1.0 / self.cfg.rate_hz
        clock = self.st.clock
        t0 = clock.now_s()
        k = 0
        while True:
            k += 1
            due = t0 + k * period
            now = clock.now_s()
            if now - due > period:
                # Fell behind (a stall): skip the missed samples rather than burst them.
                missed = int((now - due) / period)
                self.stats["state_skipped"] += missed
                k += missed
                due = t0 + k * period
            await clock.sleep(max(0.0, due - clock.now_s()))
            states = self._stream.vehicles()
            # All at once: each publish waits for its turn on the event loop (a formation
            # tick, the MAVLink readers), so one after another they took ~10 ms each and 25
            # vehicles could not be sampled at 5 Hz (benchmarks/bench_mqtt.py).
            await asyncio.gather(
                *(client.publish(f"{self.root}/state/{v['vehicle']}", _dumps(v), qos=0)
                  for v in states),
                client.publish(f"{self.root}/formation", _dumps(self._stream.formation()),
                               qos=0))
            _still_running()
            self.stats["state_published"] += len(states)
            self.stats["formation_published"] += 1

    async def _send_one(self, client: aiomqtt.Client) -> bool:
        """Publish the oldest queued ack (first) or event; False if none is queued. A failed
        publish puts it back, first in line for the next connection."""
        assert self._events is not None
        if len(self._acks):
            ack = await self._acks.get()
            body = {k: v for k, v in ack.items() if k != "operator_topic"}
            try:
                await client.publish(f"{self.root}/ack/{ack['operator_topic']}", _dumps(body),
                                     qos=1)
            except BaseException:
                self._acks.put_front(ack)
                raise
            self.stats["acks_published"] += 1
            return True
        if len(self._events):
            ev = await self._events.get()
            try:
                await client.publish(f"{self.root}/events", _dumps(ev), qos=1)
            except BaseException:
                self._events.put_front(ev)
                raise
            self.stats["events_published"] += 1
            return True
        return False

    async def _publish_queue(self, client: aiomqtt.Client) -> None:
        while True:
            self._wake.clear()
            if not await self._send_one(client):
                await self._wake.wait()
            _still_running()

    # -- commands --------------------------------------------------------------------------

    async def _subscribe(self, client: aiomqtt.Client) -> None:
        await client.subscribe(f"{self.cmd_root}/cmd/+", qos=1)

    def _other_message(self, topic: str, data: bytes) -> None:
        """A message on a topic other than the commands' (an agent's neighbours)."""

    async def _receive(self, client: aiomqtt.Client) -> None:
        prefix = f"{self.cmd_root}/cmd/"
        async for message in client.messages:
            _still_running()
            topic = str(message.topic)
            payload = message.payload
            data = payload if isinstance(payload, bytes | bytearray) else str(payload).encode()
            if not topic.startswith(prefix):
                self._other_message(topic, bytes(data))
                continue
            assert self._tg is not None
            # Each command in its own task: a takeoff waits for the climb, and an abort must
            # not wait behind it. The bridge's TaskGroup owns it: a reconnect does not cancel
            # a command in progress (its ack goes out once the broker is back).
            task = self._tg.create_task(self._command(topic, bytes(data)),
                                        name=f"mqtt: command on {topic}")
            self._commands.add(task)
            task.add_done_callback(self._commands.discard)

    def _queue_ack(self, topic_operator: str, ack: dict[str, Any]) -> None:
        self._acks.put({"schema": f"{SCHEMA_PREFIX}/ack/1", "flight": self.st.config.name,
                        "t_unix_s": round(time.time(), 4), **ack,
                        "operator_topic": topic_operator})

    async def _command(self, topic: str, payload: bytes) -> None:
        assert self._verifier is not None
        topic_op = topic.rsplit("/", 1)[-1]
        st = self.st
        try:
            cmd = self._verifier.verify(topic, payload)
            if cmd.operator != topic_op:
                raise AuthError("wrong_topic", f"operator {cmd.operator} on {topic_op}'s topic",
                                operator=cmd.operator, command_id=cmd.command_id)
        except AuthError as exc:
            self.stats["commands_rejected"] += 1
            st.event("command_rejected", f"mqtt: command on {topic} rejected, not executed: "
                     f"{exc.reason}: {exc}", reason=exc.reason, topic=topic,
                     operator=exc.operator, command_id=exc.command_id)
            self._queue_ack(topic_op, {"id": exc.command_id, "operator": exc.operator,
                                       "cmd": None, "accepted": False, "ok": False,
                                       "reason": exc.reason, "error": str(exc),
                                       "results": [], "state": st.state})
            return
        self.stats["commands_accepted"] += 1
        st.event("command", f"mqtt: {cmd.operator}: {cmd.cmd} (id {cmd.command_id})",
                 operator=cmd.operator, command=cmd.cmd, command_id=cmd.command_id)
        try:
            body = await self.operator({"cmd": cmd.cmd, "vehicle": cmd.vehicle,
                                        "args": cmd.args})
        except GcsError as exc:
            st.event("refused", f"mqtt: {cmd.operator}: {cmd.cmd} refused: {exc}",
                     operator=cmd.operator, command=cmd.cmd, command_id=cmd.command_id)
            body = {"ok": False, "error": str(exc)}
        except Exception as exc:  # a bug must not take the bridge down mid-flight
            st.event("refused", f"mqtt: {cmd.cmd}: internal error: {type(exc).__name__}: "
                     f"{exc}", command=cmd.cmd, command_id=cmd.command_id)
            body = {"ok": False, "error": f"internal error: {type(exc).__name__}: {exc}"}
        ack = {"id": cmd.command_id, "operator": cmd.operator, "cmd": cmd.cmd,
               "accepted": True, "ok": bool(body.get("ok")), "reason": None,
               "error": body.get("error"), "results": body.get("results", []),
               "state": body.get("state", st.state)}
        if "status" in body:
            ack["status"] = json.loads(json.dumps(body["status"], default=_plain))
        self._queue_ack(topic_op, ack)


def _reason(exc: BaseException) -> str:
    leaves = _leaves(exc)
    if all(isinstance(e, aiomqtt.MqttError | OSError | ssl.SSLError) for e in leaves):
        return "; ".join(f"{e}" or type(e).__name__ for e in leaves)
    return "internal error: " + "; ".join(f"{type(e).__name__}: {e}" for e in leaves)


def _leaves(exc: BaseException) -> list[BaseException]:
    if isinstance(exc, BaseExceptionGroup):
        return [e for sub in exc.exceptions for e in _leaves(sub)]
    return [exc]


def _plain(obj: object) -> object:
    if hasattr(obj, "tolist"):
        return obj.tolist()  # type: ignore[no-any-return]
    return str(obj)

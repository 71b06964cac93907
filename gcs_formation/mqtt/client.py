"""An operator's MQTT client: sign one command, publish it, wait for its ack.

What ``gcs-formation <command> --mqtt URL`` uses, and what the tests drive as a real client.
"""

from __future__ import annotations

import asyncio
import json
import secrets
import ssl
from typing import Any

import aiomqtt

from gcs_formation.errors import LinkError
from gcs_formation.mqtt.auth import sign_command
from gcs_formation.mqtt.bridge import NODELAY


async def send_command(host: str, port: int, *, username: str | None, password: str | None,
                       operator: str, key: bytes, topic_root: str, cmd: str,
                       args: dict[str, Any] | None = None, vehicle: str | None = None,
                       timeout_s: float = 60.0, tls: ssl.SSLContext | None = None,
                       payload: bytes | None = None) -> dict[str, Any]:
    """Publish ``cmd`` (signed under ``key``) on ``<topic_root>/cmd/<operator>`` and return
    the station's ack. ``payload``: send these bytes instead (a test's forged or replayed
    command); the ack is then the first one on the operator's ack topic.

    Raises ``LinkError`` when the broker refuses or no ack comes within ``timeout_s``.
    """
    topic = f"{topic_root}/cmd/{operator}"
    cid = secrets.token_hex(6)
    data = payload if payload is not None else sign_command(
        key, operator=operator, topic=topic, cmd=cmd, args=args, vehicle=vehicle,
        command_id=cid)
    want = None if payload is not None else cid
    try:
        async with aiomqtt.Client(host, port, username=username, password=password,
                                  protocol=aiomqtt.ProtocolVersion.V5, tls_context=tls,
                                  timeout=10.0, socket_options=NODELAY) as client:
            await client.subscribe(f"{topic_root}/ack/{operator}", qos=1)
            await client.publish(topic, data, qos=1)
            async with asyncio.timeout(timeout_s):
                async for message in client.messages:
                    raw = message.payload
                    try:
                        ack = json.loads(raw if isinstance(raw, bytes | bytearray | str)
                                         else str(raw))
                    except json.JSONDecodeError:
                        continue
                    if want is None or ack.get("id") == want:
                        return dict(ack)
    except TimeoutError:
        raise LinkError(f"no ack for {cmd} on {topic_root}/ack/{operator} within "
                        f"{timeout_s:g} s (is the station running, and this operator "
                        "allowed to publish there?)") from None
    except aiomqtt.MqttError as exc:
        raise LinkError(f"MQTT broker {host}:{port}: {exc}") from exc
    raise LinkError(f"MQTT broker {host}:{port} closed the connection before the ack")

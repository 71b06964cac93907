"""HMAC-SHA256 command authentication, beyond the broker's login (docs/mqtt.md#commands).

Why a second layer: the broker's ACL says who may publish on the command topics, but a broker
is shared infrastructure (its admin, a bridge, a leaked password). Each command therefore
carries an operator id, a timestamp and a nonce, signed under that operator's own key; the
station executes it only if the signature is right, the timestamp within ``max_skew_s`` of
its own clock, and the nonce not seen before.

Wire form (one MQTT payload, UTF-8 JSON)::

    {"body": "<the command as JSON text>", "hmac_sha256": "<64 hex digits>"}

The signature covers the ``body`` string's exact UTF-8 bytes, so no canonical JSON is needed
(two JSON libraries never agree on float text). The body is an object::

    {"operator": "alice", "topic": "<the topic it was published on>", "id": "c-17",
     "cmd": "retarget", "vehicle": null, "args": {...}, "t_unix_s": 1734420000.25,
     "nonce": "<16..64 hex digits>"}

``topic`` binds the command to one flight and one operator's topic, so a signed command cannot
be replayed to another flight. Verification order: operator known → signature (constant-time
compare) → topic → timestamp → nonce. The nonce is remembered only after the signature
checked out, so forged messages cannot fill the cache; it is kept as long as a command
carrying it could still pass the timestamp check (2 × ``max_skew_s``). Commands signed
before the station started are refused, so a restart (which empties the cache) opens no
replay window.

Key files: a hex string (at least 32 hex digits: 128 bits; ``openssl rand -hex 32`` makes
one), readable by its owner only (mode 0600 or stricter: like ssh, a key others can read is
refused). Keys are never printed or logged.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import stat
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gcs_formation.errors import ConfigError, GcsError

MIN_KEY_BYTES = 16
MAX_PAYLOAD_BYTES = 64 * 1024


class AuthError(GcsError):
    """A command refused by authentication; ``reason`` is the short word for the log and the
    ack (``unsigned``, ``malformed``, ``unknown_operator``, ``bad_signature``, ``wrong_topic``,
    ``stale``, ``replay``, ``busy``)."""

    def __init__(self, reason: str, message: str, *, operator: str | None = None,
                 command_id: Any = None):
        super().__init__(message)
        self.reason = reason
        self.operator = operator
        self.command_id = command_id


def read_secret_file(path: Path, what: str) -> str:
    """The file's text (stripped), refusing a file that group or others can read."""
    try:
        st = path.stat()
    except OSError as exc:
        raise ConfigError(f"{what} {path}: cannot read ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"{what} {path}: not a regular file")
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(f"{what} {path}: readable by others (mode "
                          f"{stat.S_IMODE(st.st_mode):04o}); chmod 600 it")
    try:
        return path.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{what} {path}: cannot read ({exc})") from None


def read_key_file(path: Path, operator: str) -> bytes:
    text = read_secret_file(path, f"operator {operator}'s key file")
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ConfigError(f"operator {operator}'s key file {path}: expected hex digits "
                          "(make one with `openssl rand -hex 32`)") from None
    if len(key) < MIN_KEY_BYTES:
        raise ConfigError(f"operator {operator}'s key file {path}: {len(key)} bytes is too "
                          f"short (at least {MIN_KEY_BYTES}: `openssl rand -hex 32`)")
    return key


def write_key_file(path: Path) -> None:
    """A new random 256-bit key, hex, mode 0600 (created so, never readable by others)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(32) + "\n")
    os.chmod(path, 0o600)


def sign_command(key: bytes, *, operator: str, topic: str, cmd: str,
                 args: dict[str, Any] | None = None, vehicle: str | None = None,
                 command_id: str | None = None, t_unix_s: float | None = None,
                 nonce: str | None = None) -> bytes:
    """The MQTT payload of one signed command (what an operator's client publishes)."""
    body = json.dumps({
        "operator": operator, "topic": topic, "id": command_id or secrets.token_hex(6),
        "cmd": cmd, "vehicle": vehicle, "args": args or {},
        "t_unix_s": time.time() if t_unix_s is None else float(t_unix_s),
        "nonce": nonce or secrets.token_hex(16)}, allow_nan=False)
    mac = hmac.new(key, body.encode(), hashlib.sha256).hexdigest()
    return json.dumps({"body": body, "hmac_sha256": mac}).encode()


@dataclass(frozen=True)
class Command:
    """A command that passed authentication."""

    operator: str
    command_id: str
    cmd: str
    vehicle: str | None
    args: dict[str, Any]
    t_unix_s: float
    nonce: str


class Verifier:
    """Checks signed commands; keeps the nonce cache. ``keys``: operator id → key bytes.

    ``clock``: wall-clock seconds (``time.time``; a test may pass its own).
    """

    def __init__(self, keys: dict[str, bytes], *, max_skew_s: float, cache_size: int,
                 clock: Any = time.time):
        self._keys = dict(keys)
        self.max_skew_s = float(max_skew_s)
        self.cache_size = int(cache_size)
        self._clock = clock
        self.started_unix_s = float(clock())
        self._seen: OrderedDict[tuple[str, str], float] = OrderedDict()

    @property
    def operators(self) -> list[str]:
        return sorted(self._keys)

    def verify(self, topic: str, payload: bytes) -> Command:
        """The command, or ``AuthError`` with the reason. Records the nonce on success."""
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise AuthError("malformed", f"payload of {len(payload)} bytes > "
                            f"{MAX_PAYLOAD_BYTES}")
        try:
            env = json.loads(payload)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise AuthError("malformed", f"payload is not JSON: {exc}") from None
        if not isinstance(env, dict) or not isinstance(env.get("body"), str):
            raise AuthError("malformed", "expected {\"body\": \"<json>\", \"hmac_sha256\": "
                            "\"<hex>\"}")
        mac = env.get("hmac_sha256")
        try:
            body = json.loads(env["body"])
        except json.JSONDecodeError as exc:
            raise AuthError("malformed", f"body is not JSON: {exc}") from None
        if not isinstance(body, dict):
            raise AuthError("malformed", "body must be a JSON object")
        operator = body.get("operator")
        cid = body.get("id")
        if not isinstance(mac, str) or not mac:
            raise AuthError("unsigned", "no hmac_sha256: unsigned commands are refused",
                            operator=operator if isinstance(operator, str) else None,
                            command_id=cid)
        if not isinstance(operator, str) or operator not in self._keys:
            raise AuthError("unknown_operator", f"unknown operator {operator!r}",
                            command_id=cid)
        want = hmac.new(self._keys[operator], env["body"].encode(), hashlib.sha256).hexdigest()
        if not hmac.compare_digest(want, mac.lower()):
            raise AuthError("bad_signature", f"bad signature for operator {operator}",
                            operator=operator, command_id=cid)
        # From here on the body is the operator's own words.
        if body.get("topic") != topic:
            raise AuthError("wrong_topic", f"signed for topic {body.get('topic')!r}, "
                            f"received on {topic!r}", operator=operator, command_id=cid)
        t = body.get("t_unix_s")
        if isinstance(t, bool) or not isinstance(t, int | float) or t != t:
            raise AuthError("malformed", "t_unix_s: expected a number", operator=operator,
                            command_id=cid)
        now = float(self._clock())
        skew = now - float(t)
        if abs(skew) > self.max_skew_s:
            raise AuthError("stale", f"timestamp {skew:+.1f} s off the station's clock "
                            f"(more than max_skew_s {self.max_skew_s:g} s)",
                            operator=operator, command_id=cid)
        if float(t) < self.started_unix_s - 1e-6:
            raise AuthError("stale", "signed before the station started (a replay across a "
                            "restart is refused)", operator=operator, command_id=cid)
        nonce = body.get("nonce")
        if (not isinstance(nonce, str) or not 16 <= len(nonce) <= 64
                or any(c not in "0123456789abcdefABCDEF" for c in nonce)):
            raise AuthError("malformed", "nonce: expected 16..64 hex digits",
                            operator=operator, command_id=cid)
        self._expire(now)
        key = (operator, nonce.lower())
        if key in self._seen:
            raise AuthError("replay", f"nonce {nonce[:8]}… already used by {operator}: "
                            "replayed command refused", operator=operator, command_id=cid)
        if len(self._seen) >= self.cache_size:
            # Dropping a live nonce would let its command be replayed: refuse instead.
            raise AuthError("busy", f"more than {self.cache_size} commands within "
                            f"{2 * self.max_skew_s:g} s", operator=operator, command_id=cid)
        cmd = body.get("cmd")
        if not isinstance(cmd, str):
            raise AuthError("malformed", "cmd: expected a string", operator=operator,
                            command_id=cid)
        args = body.get("args") or {}
        vehicle = body.get("vehicle")
        if not isinstance(args, dict) or not (vehicle is None or isinstance(vehicle, str)):
            raise AuthError("malformed", "args must be an object and vehicle a name or null",
                            operator=operator, command_id=cid)
        self._seen[key] = now
        return Command(operator, str(cid), cmd, vehicle, args, float(t), nonce)

    def _expire(self, now: float) -> None:
        keep = 2.0 * self.max_skew_s
        while self._seen:
            k, t = next(iter(self._seen.items()))
            if now - t <= keep:
                break
            del self._seen[k]

"""HMAC-SHA256 command authentication (station/mqtt_auth.py): every refusal has its reason,
and nothing refused is remembered or returned."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from gcs_formation.errors import ConfigError
from gcs_formation.mqtt.auth import (
    AuthError,
    Verifier,
    read_key_file,
    sign_command,
    write_key_file,
)

KEY = bytes.fromhex("11" * 32)
OTHER = bytes.fromhex("22" * 32)
TOPIC = "gcs-formation/f/cmd/alice"


class Clock:
    def __init__(self, t: float = 1_000_000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def verifier(clock: Clock, cache: int = 100) -> Verifier:
    return Verifier({"alice": KEY}, max_skew_s=5.0, cache_size=cache, clock=clock)


def signed(clock: Clock, **kw: object) -> bytes:
    args = {"operator": "alice", "topic": TOPIC, "cmd": "stop", "t_unix_s": clock.t}
    args.update(kw)
    key = args.pop("key", KEY)
    return sign_command(key, **args)  # type: ignore[arg-type]


def reason(v: Verifier, payload: bytes, topic: str = TOPIC) -> str:
    with pytest.raises(AuthError) as e:
        v.verify(topic, payload)
    return e.value.reason


def test_a_signed_command_passes_once_and_its_replay_is_refused() -> None:
    clock = Clock()
    v = verifier(clock)
    p = signed(clock, cmd="retarget", args={"target_m": [1, 2, 3]}, command_id="c1")
    cmd = v.verify(TOPIC, p)
    assert (cmd.operator, cmd.cmd, cmd.command_id, cmd.args) == (
        "alice", "retarget", "c1", {"target_m": [1, 2, 3]})
    clock.t += 1.0
    assert reason(v, p) == "replay"


@pytest.mark.parametrize("case", ["bad_signature", "unsigned", "unknown_operator",
                                  "wrong_topic", "malformed"])
def test_forged_commands_are_refused_with_their_reason(case: str) -> None:
    clock = Clock()
    v = verifier(clock)
    topic = TOPIC
    if case == "bad_signature":
        p = signed(clock, key=OTHER)
    elif case == "unsigned":
        env = json.loads(signed(clock))
        p = json.dumps({"body": env["body"]}).encode()
    elif case == "unknown_operator":
        p = signed(clock, operator="mallory")
    elif case == "wrong_topic":
        p = signed(clock)
        topic = "gcs-formation/other-flight/cmd/alice"
    else:
        p = b"{not json"
    assert reason(v, p, topic) == case


def test_a_tampered_body_fails_the_signature() -> None:
    clock = Clock()
    v = verifier(clock)
    env = json.loads(signed(clock, cmd="stop"))
    env["body"] = env["body"].replace('"stop"', '"abort"')
    assert reason(v, json.dumps(env).encode()) == "bad_signature"


def test_commands_outside_the_skew_or_from_before_the_start_are_stale() -> None:
    clock = Clock()
    v = verifier(clock)
    clock.t += 100.0
    assert reason(v, signed(clock, t_unix_s=clock.t - 5.5)) == "stale"   # too old
    assert reason(v, signed(clock, t_unix_s=clock.t + 5.5)) == "stale"   # from the future
    v.verify(TOPIC, signed(clock, t_unix_s=clock.t - 4.5))              # within: passes
    fresh = verifier(Clock(clock.t))
    # Signed a second before this verifier (the station) started: a replay across a restart.
    assert reason(fresh, signed(clock, t_unix_s=clock.t - 1.0)) == "stale"


def test_refused_commands_leave_no_nonce_and_a_full_cache_refuses_rather_than_forgets() -> None:
    clock = Clock()
    v = verifier(clock, cache=16)
    forged = signed(clock, key=OTHER, nonce="ab" * 8)
    assert reason(v, forged) == "bad_signature"
    v.verify(TOPIC, signed(clock, nonce="ab" * 8))   # the forgery did not burn the nonce
    for _ in range(15):
        v.verify(TOPIC, signed(clock))
    assert reason(v, signed(clock)) == "busy"
    clock.t += 10.1   # 2 × max_skew_s later every nonce has expired: room again
    v.verify(TOPIC, signed(clock))


def test_key_files_must_be_private_hex_and_long_enough(tmp_path: Path) -> None:
    good = tmp_path / "alice.key"
    write_key_file(good)
    assert oct(good.stat().st_mode & 0o777) == "0o600"
    assert len(read_key_file(good, "alice")) == 32
    os.chmod(good, 0o640)
    with pytest.raises(ConfigError, match=r"readable by others \(mode 0640\); chmod 600 it"):
        read_key_file(good, "alice")
    short = tmp_path / "short.key"
    short.write_text("abcd\n")
    os.chmod(short, 0o600)
    with pytest.raises(ConfigError, match="2 bytes is too short"):
        read_key_file(short, "bob")
    text = tmp_path / "text.key"
    text.write_text("not hex at all\n")
    os.chmod(text, 0o600)
    with pytest.raises(ConfigError, match="expected hex digits"):
        read_key_file(text, "carol")
    with pytest.raises(ConfigError, match="cannot read"):
        read_key_file(tmp_path / "missing.key", "dave")

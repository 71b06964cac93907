"""MAVLink 2 signing: outgoing signed; unsigned, forged and replayed incoming rejected."""

from __future__ import annotations

import struct
import time

import pytest

from tests.emulator_process import Client, mavlink, running_sim_bridge

KEY_HEX = "42" * 32
KEY = bytes.fromhex(KEY_HEX)
PING = mavlink.MAV_CMD_REQUEST_MESSAGE


def signed_codec(key: bytes, timestamp: int) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 3
    mav.signing.timestamp = timestamp
    return mav


def request_version(mav: mavlink.MAVLink) -> bytes:
    msg = mavlink.MAVLink_command_long_message(1, 1, PING, 0, 148, 0, 0, 0, 0, 0, 0)
    return bytes(msg.pack(mav))


def now_ts() -> int:
    return int((time.time() - 1420070400) * 100_000)


def got_version(c: Client, timeout_s: float = 1.5) -> bool:
    try:
        c.recv("AUTOPILOT_VERSION", timeout_s)
        return True
    except TimeoutError:
        return False


def test_signing_rejects_unsigned_forged_replayed_and_future_forgery_does_not_block():
    with running_sim_bridge("--signing-key", KEY_HEX, speedup=2, ready_after_s=0.5) as sb:
        c = Client(sb.url(0))
        # The vehicle's packets verify with the key (pymavlink checks them when signing is set).
        c.conn.setup_signing(KEY, sign_outgoing=False)
        hb = c.recv("HEARTBEAT", 10)
        assert hb._signed and hb.get_header().incompat_flags & 1
        # Unsigned: ignored.
        c.conn.write(bytes(mavlink.MAVLink_command_long_message(
            1, 1, PING, 0, 148, 0, 0, 0, 0, 0, 0).pack(mavlink.MAVLink(None, 255, 190))))
        assert not got_version(c)
        # Forged (wrong key), with a timestamp far in the future: ignored, and it must not
        # advance the stream timestamp (pymavlink's own check would let it block the stream).
        c.conn.write(request_version(signed_codec(b"\x01" * 32, now_ts() + 10**9)))
        assert not got_version(c)
        # Authentic: accepted, even after the future-dated forgery.
        good = request_version(signed_codec(KEY, now_ts()))
        c.conn.write(good)
        assert got_version(c, 5.0)
        # Replayed: the same frame again is rejected.
        c.conn.write(good)
        assert not got_version(c)
    reasons = sb.stats[1]["reasons"]
    assert reasons.get("unsigned", 0) >= 1
    assert reasons.get("bad_signature", 0) >= 1
    assert reasons.get("replay", 0) >= 1


def test_bad_signing_key_is_one_line_error(tmp_path):
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "--signing-key", "abc",
                        "--udp-base", "1"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert r.stderr.strip().startswith("sim-bridge: error: signing key")
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("tamper", ["payload", "timestamp"])
def test_tampered_signed_frame_rejected(tamper):
    with running_sim_bridge("--signing-key", KEY_HEX, speedup=2, ready_after_s=0.5) as sb:
        c = Client(sb.url(0))
        c.conn.setup_signing(KEY, sign_outgoing=False)
        c.recv("HEARTBEAT", 10)
        frame = bytearray(request_version(signed_codec(KEY, now_ts())))
        if tamper == "payload":
            frame[10] ^= 0x01       # first payload byte; CRC recomputed below
            from pymavlink.generator.mavcrc import x25crc
            crc = x25crc(bytes(frame[1:-15]))
            crc.accumulate([mavlink.MAVLink_command_long_message.crc_extra])
            frame[-15:-13] = struct.pack("<H", crc.crc)
        else:
            frame[-12] ^= 0x01      # timestamp byte
        c.conn.write(bytes(frame))
        assert not got_version(c)
    assert sb.stats[1]["reasons"].get("bad_signature", 0) >= 1

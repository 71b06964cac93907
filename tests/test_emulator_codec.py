"""sim_bridge's fast MAVLink 2 framing is byte-identical to pymavlink's (plain and signed)."""

from __future__ import annotations

import pytest

from sim_bridge.codec import encode, make_sender
from sim_bridge.codec import mavlink as M


def messages() -> list:
    return [M.MAVLink_heartbeat_message(2, 12, 129, 0x60000, 3, 3),
            M.MAVLink_attitude_message(123, 0.1, -0.2, 3.0, 0.0, 0.0, 0.0),
            M.MAVLink_global_position_int_message(5, 473977420, 85455940, 488000, 0, 0, 0, 0, 0),
            M.MAVLink_sys_status_message(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),  # all zeros
            M.MAVLink_statustext_message(6, b"hello", 0, 0),
            M.MAVLink_param_value_message(b"MIS_TAKEOFF_ALT", 2.5, 9, 20, 1),
            M.MAVLink_command_ack_message(400, 0, 0, 0, 255, 190),
            M.MAVLink_autopilot_version_message(0xFFFF, 1, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                1, 2, 3, [0] * 18)]


@pytest.mark.parametrize("signed", [False, True])
def test_fast_encode_matches_pymavlink(signed):
    ours, ref = make_sender(7), make_sender(7)
    if signed:
        for m in (ours, ref):
            m.signing.secret_key = bytes(range(32))
            m.signing.sign_outgoing = True
            m.signing.link_id = 2
            m.signing.timestamp = 123456
    for _ in range(300):   # sequence numbers wrap
        for msg, twin in zip(messages(), messages(), strict=True):
            want = bytes(twin.pack(ref))        # pymavlink's own framing
            ref.seq = (ref.seq + 1) % 256
            assert encode(ours, msg) == want, msg.get_type()
    # And pymavlink parses what we produce.
    parser = M.MAVLink(None)
    if signed:
        parser.signing.secret_key = bytes(range(32))
    out = parser.parse_buffer(encode(ours, messages()[1]))
    assert out and out[0].get_type() == "ATTITUDE" and out[0].roll == pytest.approx(0.1)

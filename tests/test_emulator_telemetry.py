"""The emulator's fast paths give pymavlink's bytes and messages.

* Telemetry (sim_bridge.telemetry): LOCAL_POSITION_NED, HEARTBEAT, SYS_STATUS and
  EXTENDED_SYS_STATE packed with struct must be byte-identical to the vehicle's pymavlink
  builder packed by pymavlink's own ``pack`` (not the emulator's framing), for PX4 and
  ArduPilot vehicles on the ground and in the air, before and after ready, unsigned and signed.
* Incoming setpoints (sim_bridge.rxfast): a datagram of SET_POSITION_TARGET_LOCAL_NED frames
  split by headers gives the messages pymavlink's parser gives (fields, header, buffer, CRC);
  every other datagram is left to the parser.
"""

from __future__ import annotations

import math
import os

import pytest

os.environ["MAVLINK20"] = "1"

from sim_bridge import rxfast, signing
from sim_bridge.clock import SimClock
from sim_bridge.codec import encode_payload, make_parser, make_sender, mavlink
from sim_bridge.fleet import build_fleet
from sim_bridge.physics import replace_state
from sim_bridge.server import build_vehicles
from sim_bridge.telemetry import FAST

KEY = bytes(range(32))
STATES = [  # (sim time s, pos, vel, armed, battery %)
    (0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), False, 100.0),
    (0.25, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), False, 100.0),          # before ready
    (7.31, (12.5, -3.25, -10.0), (1.5, -0.75, 0.2), True, 73.4),
    (1234.567, (-1e4, 3.3e3, -120.0), (-12.0, 0.0, 3.0), True, 0.4),
    (42.0, (1e-7, 0.0, 0.0), (0.0, 0.0, 0.0), True, 50.5),         # trailing zeros cut
]


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
@pytest.mark.parametrize("signed", [False, True])
def test_fast_telemetry_bytes_are_pymavlinks(autopilot: str, signed: bool) -> None:
    fleet = build_fleet({"autopilot": autopilot, "model": "ideal", "count": 2,
                         "ready_after_s": 0.5})
    clock = SimClock()
    vehicles = build_vehicles(fleet, clock)
    checked = 0
    for t, pos, vel, armed, pct in STATES:
        clock.sim_s = t
        for v in vehicles:
            v.plant.state = replace_state(v.plant.state, pos=pos, vel=vel, time_s=t,
                                          on_ground=pos[2] >= 0.0)
            v._est_stale = True
            v.autopilot.armed = armed
            v.battery_pct = pct
            for msgid, (crc_extra, fast) in FAST.items():
                ours, ref = make_sender(v.sysid), make_sender(v.sysid)
                if signed:
                    signing.enable_outgoing(ours, KEY, link_id=0)
                    signing.enable_outgoing(ref, KEY, link_id=0)
                    ref.signing.timestamp = ours.signing.timestamp
                ours.seq = ref.seq = (msgid + 7) % 256
                msg = v._builders[msgid]()
                want = msg.pack(ref)        # pymavlink's own framing
                got = encode_payload(ours, msgid, crc_extra, fast(v))
                assert got == want, (autopilot, t, msg.get_type())
                assert ours.seq == (ref.seq + 1) % 256
                checked += 1
    assert checked == len(STATES) * 2 * len(FAST)


def _setpoints(n: int, seed: int = 3) -> list[bytes]:
    mav = make_sender(255, 190)
    frames = []
    for i in range(n):
        zeros = i % 3 == 0   # a payload ending in zero bytes is sent shortened
        vals = [0.0] * 11 if zeros else [(i + 1) * 0.37 * (-1) ** k for k in range(11)]
        mav.seq = (seed * 31 + i) % 256
        m = mavlink.MAVLink_set_position_target_local_ned_message(
            1000 * i, i % 250 + 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0C3F, *vals)
        frames.append(m.pack(mav))
    return frames


def _same(a, b) -> None:
    assert a.get_type() == b.get_type()
    assert a.to_dict() == b.to_dict()
    assert bytes(a.get_msgbuf()) == bytes(b.get_msgbuf())
    assert (a.get_seq(), a.get_srcSystem(), a.get_srcComponent(), a.get_crc()) == \
        (b.get_seq(), b.get_srcSystem(), b.get_srcComponent(), b.get_crc())
    assert bytes(a.get_payload()) == bytes(b.get_payload())
    assert a.get_signed() == b.get_signed()


def test_fast_setpoint_split_gives_the_parsers_messages() -> None:
    for k in (1, 2, 25):
        data = b"".join(_setpoints(k, seed=k))
        fast = rxfast.split(data)
        ref = make_parser().parse_buffer(data)
        assert fast is not None and len(fast) == len(ref) == k
        for a, b in zip(fast, ref, strict=True):
            _same(a, b)
        assert math.isclose(fast[-1].afx, ref[-1].afx)


def test_other_datagrams_are_left_to_the_parser() -> None:
    sp = _setpoints(2)
    mav = make_sender(255, 190)
    hb = mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav)
    bad_crc = sp[1][:-1] + bytes([sp[1][-1] ^ 0xFF])
    signer = make_sender(255, 190)
    signing.enable_outgoing(signer, KEY)
    signed = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 0x0C3F, *([0.5] * 11)).pack(signer)
    v1 = mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0x0C3F,
                                                                *([0.5] * 11))
    mav1 = mavlink.MAVLink(None, 255, 190)
    mav1.WIRE_PROTOCOL_VERSION = "1.0"
    for data in (sp[0] + hb, hb, sp[0] + bad_crc, sp[0] + sp[1][:20], b"\x00garbage",
                 signed, sp[0] + b"\xfd", v1.pack(mav1, force_mavlink1=True)):
        assert rxfast.split(data) is None, data
    assert rxfast.split(b"") == []

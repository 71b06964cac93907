"""The message objects of the receive fast path, and which message ids take which object.

A datagram's frames, split and CRC-checked by :class:`~gcs_formation.mavlink.codec.PeerCodec`,
become a :class:`RawFrame` (the station only records it: pymavlink's getters over its bytes),
a :class:`FieldFrame` (scalar fields decoded by one struct call), a LOCAL_POSITION_NED
:data:`PositionSample` (a tuple, no object) or :class:`LocalPositionFrame`, or a
:class:`RefusedFrame` (dropped for its content); everything else goes through pymavlink.
"""

from __future__ import annotations

import struct
from typing import Any, NamedTuple

import numpy as np

from gcs_formation.mavlink.dialect import _MSG_CLASSES, mavlink

#: Telemetry whose numbers the station uses: a frame with a NaN/inf there is not a sample
#: (PX4 and ArduPilot never send one), so it is dropped and counted as invalid before anything
#: (telemetry, the sender's sequence) sees it. Other messages may carry NaN by convention
#: ("unused" command parameters, HOME_POSITION's approach vector): left alone.
FINITE_FIELDS: dict[int, tuple[str, ...]] = {
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: ("x", "y", "z", "vx", "vy", "vz"),
    mavlink.MAVLINK_MSG_ID_ATTITUDE: ("roll", "pitch", "yaw", "rollspeed", "pitchspeed",
                                      "yawspeed"),
}

#: Messages a vehicle sends over and over unchanged in steady flight (its mode, its landed
#: state): on the C walk a frame equal to its sender's last is only reported, and the link
#: hands on the message it decoded last time, received now.
REPEATABLE_IDS = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT,
                            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE})
_LPN = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_LPN_STRUCT = struct.Struct("<I6f")

#: Frames the station never reads a field of (it records them, counts them, follows their
#: sequence): kept raw on the fast path. Everything not here and not decoded below goes
#: through pymavlink.
RAW_IDS: frozenset[int] = frozenset({
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, mavlink.MAVLINK_MSG_ID_VFR_HUD,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
    mavlink.MAVLINK_MSG_ID_ALTITUDE, mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS,
    mavlink.MAVLINK_MSG_ID_VIBRATION, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET, mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    mavlink.MAVLINK_MSG_ID_RC_CHANNELS, mavlink.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT, mavlink.MAVLINK_MSG_ID_ODOMETRY,
    mavlink.MAVLINK_MSG_ID_UTM_GLOBAL_POSITION, mavlink.MAVLINK_MSG_ID_PING,
})


class RawFrame:
    """A checked frame the station only records: pymavlink's getters over its bytes."""

    __slots__ = ("_buf", "_compid", "_msgid", "_seq", "_sysid")

    def __init__(self, buf: bytes, msgid: int) -> None:
        self._buf = buf
        self._msgid = msgid
        self._seq = buf[4]
        self._sysid = buf[5]
        self._compid = buf[6]

    def get_srcSystem(self) -> int:
        return self._sysid

    def get_srcComponent(self) -> int:
        return self._compid

    def get_msgId(self) -> int:
        return self._msgid

    def get_seq(self) -> int:
        return self._seq

    def get_msgbuf(self) -> bytes:
        return self._buf

    def get_type(self) -> str:
        cls = _MSG_CLASSES.get(self._msgid)
        return cls.msgname if cls is not None else f"MSG{self._msgid}"


class FieldFrame(RawFrame):
    """A frame of scalar fields decoded with its struct (pymavlink's field names and
    values; see :data:`FIELD_IDS`)."""

    __slots__ = ("__dict__",)

    def __init__(self, buf: bytes, msgid: int, payload: bytes) -> None:
        super().__init__(buf, msgid)
        names, unpacker, spans = _FIELDS[msgid]
        size = unpacker.size
        if len(payload) < size:
            payload += bytes(size - len(payload))
        vals = unpacker.unpack(payload[:size])
        if spans is None:
            self.__dict__.update(zip(names, vals, strict=True))
        else:   # a numeric array is a list, as pymavlink gives it
            self.__dict__.update((n, vals[t] if k == 1 else list(vals[t:t + k]))
                                 for n, (t, k) in zip(names, spans, strict=True))


def _no_strings(cls: Any) -> bool:
    return not any(t == "char" for t in cls.fieldtypes)


def _layout(cls: Any) -> tuple[list[str], struct.Struct, list[tuple[int, int]] | None]:
    """Wire-order names, the struct, and (first value, count) per field when some field is
    an array (``lengths`` is in wire order, as pymavlink's decode reads it)."""
    names = list(cls.ordered_fieldnames)
    if all(k == 1 for k in cls.lengths):
        return names, cls.unpacker, None
    spans, t = [], 0
    for k in cls.lengths:
        spans.append((t, k))
        t += k
    return names, cls.unpacker, spans


#: What the station reads fields of, often: decoded by one struct call on the fast path.
#: Only messages without strings (numbers and arrays of numbers), where the struct's values
#: are exactly pymavlink's; PARAM_VALUE, STATUSTEXT... stay with pymavlink.
FIELD_IDS: frozenset[int] = frozenset(i for i in (
    mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mavlink.MAVLINK_MSG_ID_COMMAND_ACK,
    mavlink.MAVLINK_MSG_ID_TIMESYNC, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION)
    if _no_strings(_MSG_CLASSES[i]))
_FIELDS: dict[int, tuple[list[str], struct.Struct, list[tuple[int, int]] | None]] = {
    i: _layout(_MSG_CLASSES[i]) for i in FIELD_IDS}


class LocalPositionFrame(RawFrame):
    """LOCAL_POSITION_NED with the fields pymavlink would give (see :func:`position_frame`)."""

    __slots__ = ("time_boot_ms", "vx", "vy", "vz", "x", "y", "z")


#: A LOCAL_POSITION_NED from :meth:`PeerCodec.decode_datagram`: sysid, compid, the frame's
#: start and end in the datagram, its 28-byte payload (zeros restored), time_boot_ms, x, y,
#: z, vx, vy, vz.
PositionSample = tuple[int, int, int, int, bytes, int, float, float, float, float, float,
                       float]

#: The payload of LOCAL_POSITION_NED as numpy reads many of them at once.
POSITION_PAYLOAD = np.dtype([("time_boot_ms", "<u4"), ("pos_vel_ned", "<f4", (6,))])


def _position_payload(data: bytes, o: int, plen: int) -> bytes:
    """The 28-byte payload of the LOCAL_POSITION_NED frame at ``o`` (MAVLink 2 strips
    trailing zero bytes: they are put back)."""
    if plen >= 28:
        return data[o + 10:o + 38]
    return data[o + 10:o + 10 + plen] + bytes(28 - plen)


class RefusedFrame(NamedTuple):
    """A whole frame dropped for its content (an id this dialect lacks, a NaN where the
    station reads numbers), as :meth:`PeerCodec.decode` reports it with ``refused=True``: who
    sent it and its sequence number, for :meth:`PeerCodec.follow`."""

    sysid: int
    compid: int
    seq: int


def position_frame(data: bytes, sample: PositionSample) -> LocalPositionFrame:
    """The message object of a :data:`PositionSample` taken from ``data``."""
    m = LocalPositionFrame(data[sample[2]:sample[3]], _LPN)
    m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy, m.vz = sample[5:]
    return m


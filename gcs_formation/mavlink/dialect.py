"""pymavlink's MAVLink 2 dialect (ardupilotmega), and the names of its enums.

``MAVLINK20=1`` must be set before pymavlink is first imported, otherwise its dialect modules
speak MAVLink 1 without signing: this module sets it and is the only place in gcs_formation
that imports pymavlink's dialect (everything else takes ``mav`` from here or from
:mod:`gcs_formation.mavlink.codec`).
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

# The dialect module: message constructors, enums and constants live here.
mav = mavlink


def enum_name(enum: str, value: int) -> str:
    """Name of ``value`` in MAVLink enum ``enum`` (``MAV_RESULT``...), else ``ENUM(n)``."""
    entry = mavlink.enums.get(enum, {}).get(int(value))
    return entry.name if entry is not None else f"{enum}({int(value)})"


def command_name(command: int) -> str:
    """``MAV_CMD_*`` name of a command number."""
    return enum_name("MAV_CMD", command)


def result_name(result: int) -> str:
    """``MAV_RESULT_*`` name of a result number."""
    return enum_name("MAV_RESULT", result)


#: Every message class of the dialect by id, and its CRC extra byte (a frame's CRC covers it).
_MSG_CLASSES: dict[int, Any] = dict(mavlink.mavlink_map)
_CRC_EXTRA: dict[int, bytes] = {i: bytes((c.crc_extra,)) for i, c in _MSG_CLASSES.items()}

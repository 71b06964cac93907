"""What a personality asks of the vehicle it runs on (:class:`Host`), and who sent a message.

``sim_bridge.vehicle.Vehicle`` satisfies :class:`Host`; the personalities (``base``, ``px4``,
``ardupilot``) name only this Protocol, so the vehicle can build them without either side
importing the other in a loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from sim_bridge.clock import SimClock
from sim_bridge.faults import FaultInjector
from sim_bridge.geo import Geodetic
from sim_bridge.plant import Plant
from sim_bridge.stats import VehicleStats


@dataclass(frozen=True)
class Sender:
    """Who sent a message: for acks (target the sender) and GCS-heartbeat accounting."""

    sysid: int
    compid: int


class BootSpec(Protocol):
    """The part of a vehicle's spec a personality reads: parameter values at boot (a
    read-only property here, as the frozen ``VehicleSpec`` field is)."""

    @property
    def params(self) -> tuple[tuple[str, float], ...]: ...


class Host(Protocol):
    """The vehicle as its personality sees it: identity, airframe, counters, faults, and the
    outgoing side (send a message, send one of the vehicle's own messages now, streams)."""

    sysid: int
    home: Geodetic
    clock: SimClock
    plant: Plant
    stats: VehicleStats
    faults: FaultInjector

    @property
    def spec(self) -> BootSpec:
        """The vehicle's spec (a ``VehicleSpec``), read-only."""
        ...

    def send(self, msg: Any) -> None:
        """Pack and send one pymavlink message."""
        ...

    def send_now(self, msgid: int) -> None:
        """Build and send the vehicle's own message ``msgid`` (e.g. AUTOPILOT_VERSION)."""
        ...

    def can_send(self, msgid: int) -> bool:
        """Whether the vehicle can build message ``msgid``."""
        ...

    def can_stream(self, msgid: int) -> bool:
        """Whether message ``msgid`` may be streamed."""
        ...

    def set_stream(self, msgid: int, interval_s: float | None) -> None:
        """Stream ``msgid`` every ``interval_s`` sim seconds (None stops it)."""
        ...

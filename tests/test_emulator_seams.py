"""The Protocols that keep sim_bridge free of import loops are what the real objects offer.

The lower modules name a Protocol instead of importing the upper class (``autopilot.host.Host``
for ``vehicle.Vehicle``, ``telemetry.Source`` too, ``plant.FleetRows`` for
``fleetplant.FleetPhysics``); nothing type-checks the suite, so this test is what notices a
member one side stopped offering.
"""

from __future__ import annotations

import typing

import pytest

from sim_bridge.autopilot.host import BootSpec, Host
from sim_bridge.clock import SimClock
from sim_bridge.fleet import build_fleet
from sim_bridge.fleetplant import FleetPhysics
from sim_bridge.plant import FleetRows, Plant
from sim_bridge.server import build_vehicles
from sim_bridge.telemetry import Modes, Source


def _members(proto: type) -> set[str]:
    """The attributes, properties and methods a Protocol class declares."""
    names = set(getattr(proto, "__annotations__", {}))
    names |= {n for n, v in vars(proto).items()
              if not n.startswith("__") and (callable(v) or isinstance(v, property))}
    return names - set(dir(typing.Protocol))


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_vehicle_offers_what_its_personality_and_telemetry_ask(autopilot: str) -> None:
    fleet = build_fleet({"autopilot": autopilot, "model": "ideal", "count": 1})
    (vehicle,) = build_vehicles(fleet, SimClock())
    for proto, obj in ((Host, vehicle), (BootSpec, vehicle.spec), (Source, vehicle),
                       (Modes, vehicle.autopilot)):
        members = _members(proto)
        assert members, proto
        missing = sorted(m for m in members if not hasattr(obj, m))
        assert not missing, f"{type(obj).__name__} lacks {proto.__name__}: {missing}"
    vehicle.close()


def test_fleet_physics_offers_what_a_plant_asks() -> None:
    fleet = FleetPhysics([Plant("px4", "ideal"), Plant("ardupilot", "ideal")])
    members = _members(FleetRows)
    assert members == {"s", "state_of", "set_state", "set_command"}
    assert all(hasattr(fleet, m) for m in members)

"""PX4's takeoff reaches the start slot whatever HOME_POSITION said before arming.

PX4 moves its home by itself: its commander "corrects" the home altitude in steps of over 1 m
for 120 s after each takeoff, and re-homes a disarmed vehicle only once 1.5 m away, so after a
flight the home it reports can lie 1.2 m above or below the ground (measured on PX4 SIH with
benchmarks/px4_takeoff_repeat.py, docs/sitl.md); it is set where the vehicle stands when it
arms. The station once counted the climb from the home read before arming and sent param7 from
the one after: the SITL tier's third flight climbed 1.2 m short and timed out. Here the
emulator's ``home_up_m`` fault reports such a home until arming (a: 1.4 m above the ground,
b: 1.4 m below), and the station, in process, arms and takes off to the slots: every vehicle
must settle at its slot's height (the old code left a 1.4 m short, b 1.4 m high).
"""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

import numpy as np
import pytest
import yaml

from gcs_formation.config import load_config
from gcs_formation.emulator import EmulatorProcess
from gcs_formation.station import mission
from gcs_formation.station.clock import StationClock
from gcs_formation.station.core import Station
from gcs_formation.station.landing import land, wait_landed
from tests.test_station_safety_flight import flight

os.environ["MAVLINK20"] = "1"

SPEEDUP = 2.0
START_ALT_M = 3.0
HOME_UP_M = {"a": 1.4, "b": -1.4}   # measured on SIH after a landing: up to 1.2 m either way


async def _fly(path: Path) -> dict[str, object]:
    st = Station(load_config(path), clock=StationClock(SPEEDUP), start_alt_m=START_ALT_M,
                 live_table=False)
    async with st:
        before = {m.name: m.telemetry.home for m in st.members}
        assert mission.results_ok(await mission.arm(st))
        asked = mission.takeoff_altitudes(st, st.members, None)
        results = await mission.takeoff(st, timeout_s=20.0)
        # Let the climbs settle (PX4 loiters at its takeoff altitude), then read the heights.
        await st.clock.sleep(3.0)
        up = {m.name: float(st.positions_m()[m.index, 2]) for m in st.members}
        slots = {m.name: float(st.config.vehicles[m.index].start_m[2] + st.shift_m[2])
                 for m in st.members}
        await land(st)
        await wait_landed(st, timeout_s=30.0)
    return {"before": before, "asked": asked, "results": results, "up": up, "slots": slots}


@pytest.mark.slow
def test_px4_takeoff_reaches_the_slot_from_a_home_off_the_ground(tmp_path: Path) -> None:
    names = yaml.safe_load(Path("tests/data/station-three.yaml").read_text())["vehicles"]
    faults = {i: {"home_up_m": HOME_UP_M[v["name"]]} for i, v in enumerate(names)
              if v["name"] in HOME_UP_M}
    path, fleet, _ = flight(tmp_path, autopilot="px4", mutate=lambda raw: None, faults=faults,
                            speedup=SPEEDUP)
    with EmulatorProcess(fleet, workdir=tmp_path):
        out = asyncio.run(_fly(path))
    # The fault was seen: the home read before arming lies off the ground as configured.
    for name, off in HOME_UP_M.items():
        home = out["before"][name]   # type: ignore[index]
        assert home is not None and abs(-float(home.pos_ned_m[2]) - off) < 0.01, (name, home)
    results = out["results"]
    assert all(r.ok for r in results), results   # type: ignore[attr-defined]
    up, slots = out["up"], out["slots"]
    for name in slots:   # type: ignore[attr-defined]
        err = up[name] - slots[name]   # type: ignore[index]
        assert abs(err) < mission.CLIMB_TOL_M, (name, up, slots, out["asked"])
    assert np.isfinite(list(up.values())).all()   # type: ignore[attr-defined]

"""Fly the same PX4 SIH vehicles several flights in a row and log every takeoff's altitudes.

    python3 benchmarks/px4_takeoff_repeat.py
        [--vehicles 3] [--flights 3] [--formation-s 20] [--out DIR]

Starts ``--vehicles`` PX4 SIH instances with the SITL kit (tests/sitl/kit.py, which takes the
machine-wide SITL lock itself: do not wrap it in flock; into a temporary
``SITL_DIR``/``SITL_RUN`` unless ``SITL_DIR`` is set), then ``--flights`` times opens a station
(one per flight, as each ``gcs-formation fly`` is its own process) and flies ``fly_mission``:
arm, take off to the start slots, formation ``--formation-s`` s toward a target 8 m north,
land. Per vehicle it prints at arming, at NAV_TAKEOFF and once the climb is over: the
HOME_POSITION (alt AMSL, local z, its height in the common frame), the takeoff altitude, the
EKF origin's altitude, LOCAL_POSITION_NED z, GLOBAL_POSITION_INT alt / relative_alt and the
NAV_TAKEOFF param7 sent; and every HOME_POSITION change PX4 sends during the flight. This is
how the third-flight short climb of the SITL tier's link cut was traced (docs/sitl.md).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import yaml  # noqa: E402

from gcs_formation.config.parse import parse_config  # noqa: E402
from gcs_formation.errors import GcsError  # noqa: E402
from gcs_formation.mavlink.autopilots import MAV_CMD_NAV_TAKEOFF  # noqa: E402
from gcs_formation.mavlink.vehicle import Vehicle  # noqa: E402
from gcs_formation.station import mission  # noqa: E402
from gcs_formation.station.core import Station  # noqa: E402
from gcs_formation.station.landing import safe_end, wait_landed  # noqa: E402
from tests.sitl import kit  # noqa: E402

NAMES = ["left2", "left1", "leader", "right1", "right2"]


def flight_doc(vehicles: list[kit.Vehicle]) -> dict[str, Any]:
    raw = yaml.safe_load((REPO / "vehicles" / "chevron.yaml").read_text())
    raw["vehicles"] = raw["vehicles"][:len(vehicles)]
    raw["obstacles"] = []
    doc = kit.flight_yaml(raw, vehicles)
    lead = doc["vehicles"][-1]
    doc["leader"] = {"start_m": lead["start_m"],
                     "target_m": [lead["start_m"][0], 8.0, 0.0]}
    for v in doc["vehicles"]:
        v["offset_m"] = [v["start_m"][0] - lead["start_m"][0], 0.0, 0.0]
    return doc


def snapshot(st: Station, m: Any, what: str) -> str:
    t = m.telemetry
    home, lp, gp, org = t.home, t.local_position, t.global_position, t.origin
    slot_up = float(st.config.vehicles[m.index].start_m[2] + st.shift_m[2])
    pos_up = float(st.positions_m()[m.index, 2])
    # The ground the station counts the takeoff from: where the vehicle stands (it was the
    # home's height in the common frame before 2026-12-25, "home_up" below).
    home_up = (float(m.placement.to_common(home.pos_ned_m)[2])
               if home is not None and m.placement is not None else None)

    def f(x: float | None) -> str:
        return "-" if x is None else f"{x:8.3f}"
    return (f"{what:10s} {m.name:7s} home.alt {f(home and home.alt_m)} "
            f"home.z {f(home and home.pos_ned_m[2])} home_up {f(home_up)} "
            f"takeoff_alt {slot_up - pos_up:7.3f} origin.alt {f(org and org.alt_m)} "
            f"lpos.z {f(lp and lp.pos_ned_m[2])} up {pos_up:7.3f} "
            f"gpos.alt {f(gp and gp.alt_amsl_m)} rel_alt {f(gp and gp.relative_alt_m)} "
            f"mode {t.mode} landed {t.landed and t.landed.state}")


async def one_flight(doc: dict[str, Any], k: int, formation_s: float) -> bool:
    st = Station(parse_config(doc), live_table=False, out=sys.stdout)
    sent: dict[str, float] = {}
    orig = Vehicle.command

    async def command(self: Vehicle, cmd: int, *params: float, **kw: Any) -> Any:
        if cmd == MAV_CMD_NAV_TAKEOFF:
            sent[self.name] = params[6]
            print(f"  NAV_TAKEOFF {self.name}: param7 {params[6]:.3f}", flush=True)
        return await orig(self, cmd, *params, **kw)
    Vehicle.command = command  # type: ignore[method-assign]
    ok = True
    async with st:
        homes: dict[str, Any] = {}

        async def watch() -> None:
            while True:
                for m in st.members:
                    h = m.telemetry.home
                    if h is not None and h is not homes.get(m.name):
                        if m.name in homes:
                            print(f"  HOME_POSITION {m.name}: alt {h.alt_m:.3f} z "
                                  f"{h.pos_ned_m[2]:.3f} ({m.telemetry.mode}, "
                                  f"armed {m.telemetry.armed})", flush=True)
                        homes[m.name] = h
                await asyncio.sleep(0.2)
        w = asyncio.get_running_loop().create_task(watch())
        orig_takeoff = mission.takeoff

        async def takeoff(st_: Station, *a: Any, **kw: Any) -> Any:
            for m in st_.members:
                print(snapshot(st_, m, f"f{k} armed"), flush=True)
            try:
                return await orig_takeoff(st_, *a, **kw)
            finally:
                for m in st_.members:
                    print(snapshot(st_, m, f"f{k} climbed"), flush=True)
        mission.takeoff = takeoff  # type: ignore[assignment]
        try:
            await mission.fly_mission(st, mission.FlyOptions(duration_s=formation_s))
        except GcsError as exc:
            ok = False
            print(f"FLIGHT {k} FAILED: {exc}", flush=True)
            await safe_end(st)
            await wait_landed(st, timeout_s=120.0)
        finally:
            mission.takeoff = orig_takeoff  # type: ignore[assignment]
            Vehicle.command = orig  # type: ignore[method-assign]
            for m in st.members:
                print(snapshot(st, m, f"f{k} landed"), flush=True)
            w.cancel()
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=3)
    ap.add_argument("--flights", type=int, default=3)
    ap.add_argument("--formation-s", type=float, default=20.0)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="px4-takeoff-"))
    out = a.out or tmp
    sitl_dir = Path(os.environ["SITL_DIR"]) if "SITL_DIR" in os.environ else tmp / "sitl"
    if not (sitl_dir / kit.PX4_REL).is_file():
        kit.install(sitl_dir)
    spec = [(NAMES[i], "px4") for i in range(a.vehicles)]
    fleet = kit.SitlFleet(spec, sitl_dir, out / "run", px4_params=kit.read_px4_params())
    fleet.start()
    results = []
    try:
        fleet.wait_armable()
        doc = flight_doc(fleet.vehicles)
        for k in range(1, a.flights + 1):
            t0 = time.monotonic()
            results.append(asyncio.run(one_flight(doc, k, a.formation_s)))
            print(f"flight {k}: {'ok' if results[-1] else 'FAILED'} "
                  f"({time.monotonic() - t0:.0f} s)", flush=True)
    finally:
        fleet.stop()
    print("run folder:", out / "run")
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main())

"""Cost of the station's formation loop for 5, 25 and 100 emulated vehicles.

The emulator (``sim-bridge``, ideal model, PX4 style: one UDP port per vehicle) runs in its own
process; this process is the station: it connects every vehicle, builds the formation
(a grid 3 m apart, ring topology, the flight gain profile at 50 Hz) and runs the real
``FormationLoop`` (snapshot → common frame → controller → safety → send) for ``--seconds``
with every vehicle streaming, the reference held. Printed per fleet size:

- ``cost/vehicle``: mean tick time (compute + send, wall) divided by the number of vehicles;
- ``tick mean`` / ``tick p99``: wall time of one tick;
- ``rate``: ticks per second achieved (target 50 Hz) and ``overruns``;
- ``age p99``: telemetry age at use (what the controller predicts over);
- ``CPU``: the station process's CPU time over the run (receive path, tick, tlog, signing)
  as a share of one core.

Usage: ``python3 benchmarks/bench_station.py [--sizes 5,25,100] [--seconds 10] [--tlog]
[--signing require]``: ``--tlog`` writes the flight log as ``fly`` does (a .tlog of every frame,
in a temporary folder), ``--signing sign|require`` signs both ways with a random key (the
emulator too).
Numbers depend on the machine and on its load; the emulator's own cost shares the cores.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gcs_formation.config import load_config  # noqa: E402
from gcs_formation.emulator import (  # noqa: E402
    EmulatorProcess,
    fleet_for,
    served_urls,
)
from gcs_formation.station.clock import StationClock  # noqa: E402
from gcs_formation.station.core import Station  # noqa: E402

HOME = (47.397742, 8.545594, 488.0)


def fleet_yaml(n: int, urls: list[str]) -> dict:
    base = yaml.safe_load((ROOT / "tests" / "data" / "station-three.yaml").read_text())
    side = int(np.ceil(np.sqrt(n)))
    vehicles = []
    for i in range(n):
        off = [3.0 * (i % side), 3.0 * (i // side), 0.0]
        vehicles.append({"name": f"v{i + 1}", "offset_m": off, "start_m": off, "url": urls[i],
                         "sysid": i + 1, "autopilot": "px4"})
    base.update(name=f"bench-{n}", vehicles=vehicles, obstacles=[],
                leader={"start_m": [0, 0, 0], "target_m": [10, 10, 5]})
    base["station"]["connect_timeout_s"] = 60
    base["station"]["stale_after_s"] = 5.0  # measure cost, not staleness
    return base


async def measure(cfg, seconds: float, tlog: Path | None = None) -> dict:
    quiet = sys.stderr if os.environ.get("BENCH_VERBOSE") else io.StringIO()
    kw = {"tlog": tlog} if tlog is not None else {}
    async with Station(cfg, clock=StationClock(), live_table=False, out=quiet, **kw) as st:
        loop = st.loop
        assert loop is not None
        loop.streaming[:] = True
        st.start_loop()
        prof = None
        if os.environ.get("BENCH_PROFILE"):  # the measured window only, not the connect
            import cProfile

            prof = cProfile.Profile()
            prof.enable()
        c0 = time.process_time()
        await asyncio.sleep(seconds)
        if prof is not None:
            prof.disable()
            prof.dump_stats(os.environ["BENCH_PROFILE"])
        stats = loop.stats()
        stats["cpu_share"] = (time.process_time() - c0) / seconds
        await st.stop_loop()
    return stats


def run(n: int, seconds: float, tlog: bool = False, signing: str = "off") -> dict:
    import os

    with tempfile.TemporaryDirectory(prefix="bench-station-") as tmp:
        # The emulator binds its own ports (udp_mode serve) and reports them; the station
        # connects to them (udpout): nothing is picked by one process and bound by another.
        raw = fleet_yaml(n, ["udpout://127.0.0.1:0"] * n)
        extra: dict = {"ready_after_s": 0.5, "udp_mode": "serve"}
        if signing != "off":
            key = os.urandom(32)
            keyfile = Path(tmp) / "bench.key"
            keyfile.write_text(key.hex())
            keyfile.chmod(0o600)
            raw["station"]["signing"] = {"mode": signing, "key_file": str(keyfile)}
            extra["signing_key"] = key.hex()
        starts = np.array([v["start_m"] for v in raw["vehicles"]], float)
        fleet = fleet_for([v["name"] for v in raw["vehicles"]], starts, autopilot="px4",
                          home=HOME, model="ideal", extra=extra)
        for v in fleet["vehicles"]:
            v.pop("port")
        emu_dir = Path(tmp) / "emu"
        emu_dir.mkdir()
        with EmulatorProcess(fleet, workdir=emu_dir, ready_timeout_s=120) as emu:
            for v, url in zip(raw["vehicles"], served_urls(emu.ports),
                              strict=True):
                v["url"] = url
            path = Path(tmp) / "fleet.yaml"
            path.write_text(yaml.safe_dump(raw))
            cfg = load_config(path)
            t0 = time.monotonic()
            stats = asyncio.run(measure(cfg, seconds, Path(tmp) / "bench.tlog" if tlog
                                        else None))
            stats["wall_s"] = time.monotonic() - t0
    return stats


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="5,25,100")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--tlog", action="store_true", help="write the .tlog as fly does")
    ap.add_argument("--signing", choices=("off", "sign", "require"), default="off")
    args = ap.parse_args()
    sizes = [int(x) for x in args.sizes.split(",")]
    print(f"# tlog {'on' if args.tlog else 'off'}, signing {args.signing}")
    print(f"{'vehicles':>8} {'cost/vehicle':>13} {'tick mean':>10} {'tick p99':>9} "
          f"{'rate':>8} {'overruns':>8} {'age p99':>8} {'CPU':>6}")
    for n in sizes:
        s = run(n, args.seconds, tlog=args.tlog, signing=args.signing)
        mean = 1e3 * s["tick_time_mean_s"]
        print(f"{n:>8} {mean / n:>10.3f} ms {mean:>7.2f} ms "
              f"{1e3 * s['tick_time_p99_s']:>6.2f} ms {s['achieved_rate_hz']:>5.1f} Hz "
              f"{s['overruns']:>8} {1e3 * s['telemetry_age_p99_s']:>5.0f} ms "
              f"{100 * s['cpu_share']:>5.1f}%", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

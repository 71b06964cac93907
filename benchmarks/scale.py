"""Scale: the station's formation loop for many vehicles, side by side with a MAVSDK loop.

Per fleet size, three processes: ``sim-bridge`` (ideal model, PX4 style, ``udp_mode: serve``
with ``udp_share`` 250: the emulator binds its ports itself and reports them, so nothing
races, and up to 250 vehicles answer on one port, as behind a router, demultiplexed by sysid),
the station (this script as ``--worker station``: the real ``Station`` — links, vehicles,
common frame, the ``FormationLoop`` at 50 Hz with the flight gain profile, a grid 3 m apart,
ring topology, streaming to every vehicle, the reference held, vehicles on the ground), then a
loop written on MAVSDK 4.x (``--worker mavsdk``) against an emulator process of the same
configuration holding only the vehicles it flies (a client must not pay for the telemetry of
vehicles it does not fly): one ``Mavsdk`` instance, one ``System`` per vehicle over
``udpout://``, positions from ``subscribe_position_velocity_ned`` at 50 Hz (ATTITUDE and
GLOBAL_POSITION_INT lowered to 2 Hz and GPS_RAW_INT to 1 Hz through its telemetry API, as the
station lowers or stops them), a PD law to each slot, one ``offboard.set_acceleration_ned``
per vehicle per tick at 50 Hz, all vehicles' calls awaited together. Neither arms the
vehicles: both measure the cost of the loop, not the flight.

Printed per size: achieved loop rate, tick p50 / p99 (wall time of one tick), telemetry age at
use (p50 / p99), CPU seconds of each process over the measured window (station, emulator,
MAVSDK), vehicle-updates (setpoints sent, each computed from the latest position) per CPU-second
of the client process, and the ratio station / MAVSDK. MAVSDK's C++ core runs inside its Python
process (ctypes, its own threads; MAVSDK 4 has no ``mavsdk_server`` process), so that process's
CPU time (``time.process_time``, all threads) counts all of it; the worker also checks that it
has no child process.

Usage: ``python3 benchmarks/scale.py [--sizes 5,50,200,500] [--seconds S] [--json OUT]
[--mavsdk-max N] [--no-mavsdk] [--pin] [--supervise] [--tlog] [--python-walk] [--no-filter]``.
The station runs the improved variant's safety filter (control/barrier.py) every tick, as in
flight; ``--no-filter`` turns it off (its cost, side by side). ``--tlog``:
the station records a flight log, as ``fly`` and ``demo`` do; ``--python-walk``: it receives
through the Python walk, as where no C compiler built the C one. ``--pin``: the client (station or
MAVSDK, with all its threads) on one core and the emulator on another, as on two machines
(unpinned, the OS often runs both on one core for a while: the station's tick waits for the
emulator, and MAVSDK's threads hop cores). ``--supervise``: the station runs its safety
supervisor every tick, as in flight. MAVSDK runs at min(size, ``--mavsdk-max``, default 25)
vehicles. ``--json`` writes ``{"<size>": {"rate_hz", "tick_p99_ms", "updates_per_cpu_s",
"mavsdk_updates_per_cpu_s", "ratio", ...}}``. Run it alone on the machine (other load shows
up in every figure).
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

HOME = (47.397742, 8.545594, 488.0)
RATE_HZ = 50.0
WARMUP_S = 2.0


def _proc_cpu_s(pid: int) -> float:
    """utime + stime of a process (and its finished children), seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = sum(int(x) for x in fields[11:15])
    return ticks / os.sysconf("SC_CLK_TCK")


PIN: tuple[int, int] | None = None
"""(client core, emulator core) when ``--pin``: each process on a core of its own, as on two
machines; the orchestrator (idle while measuring) stays with the emulator."""

SHARE = 250
"""Vehicles per emulator UDP port (``udp_share``): one port is one link, like a router or a
radio carrying many vehicles, demultiplexed by sysid (so at most 254 per port)."""


def sysid(i: int) -> int:
    """Vehicle i's sysid: unique on its shared port, repeated on the next one."""
    return i % SHARE + 1


def grid(n: int) -> list[list[float]]:
    side = int(np.ceil(np.sqrt(n)))
    return [[3.0 * (i % side), 3.0 * (i // side), 0.0] for i in range(n)]


def station_yaml(n: int, urls: list[str], use_filter: bool = True) -> dict[str, Any]:
    base = yaml.safe_load((ROOT / "tests" / "data" / "station-three.yaml").read_text())
    vehicles = [{"name": f"v{i + 1}", "offset_m": off, "start_m": off, "url": urls[i],
                 "sysid": sysid(i), "autopilot": "px4"} for i, off in enumerate(grid(n))]
    base.update(name=f"scale-{n}", vehicles=vehicles, obstacles=[],
                leader={"start_m": [0, 0, 0], "target_m": [10, 10, 5]})
    base["station"]["connect_timeout_s"] = 120
    base["station"]["stale_after_s"] = 5.0  # measure cost, not staleness
    base["station"]["rate_hz"] = RATE_HZ
    if not use_filter:   # the improved variant's safety filter off (its cost, A/B)
        base["switches"] = {"safety_filter": False}
    return base


# ------------------------------------------------------------------------- station worker

async def _station(cfg_path: str, seconds: float, supervise: bool = False,
                   tlog: str | None = None, python_walk: bool = False) -> dict[str, Any]:
    from gcs_formation.config import load_config
    from gcs_formation.mavlink import codec
    from gcs_formation.station.clock import StationClock
    from gcs_formation.station.core import Station

    if python_walk:   # as on a machine where no C compiler built the walk
        codec._fastwalk = None
    cfg = load_config(cfg_path)
    async with Station(cfg, clock=StationClock(), live_table=False, out=io.StringIO(),
                       tlog=tlog) as st:
        loop = st.loop
        assert loop is not None
        loop.streaming[:] = True
        # The safety supervisor as in flight: separation, obstacles, speed, the mode watch
        # (armed once a vehicle is seen in its setpoint mode: these stay on the ground).
        loop.supervising = supervise
        st.start_loop()
        await asyncio.sleep(WARMUP_S)
        stats = loop.scheduler.stats
        ticks0, busy0, ages0 = stats.ticks, len(stats._busy), len(loop.ages._chunks)
        sent0 = sum(m.sent for m in st.members)
        print("START", flush=True)
        c0, t0 = time.process_time(), time.monotonic()
        await asyncio.sleep(seconds)
        c1, t1 = time.process_time(), time.monotonic()
        print("END", flush=True)
        sent = sum(m.sent for m in st.members) - sent0
        busy = np.asarray(stats._busy[busy0:])
        ages = np.concatenate(loop.ages._chunks[ages0:]) if loop.ages._chunks[ages0:] \
            else np.zeros(1)
        out = {"rate_hz": (stats.ticks - ticks0) / (t1 - t0),
               "tick_p50_ms": 1e3 * float(np.percentile(busy, 50)),
               "tick_p99_ms": 1e3 * float(np.percentile(busy, 99)),
               "age_p50_ms": 1e3 * float(np.percentile(ages, 50)),
               "age_p99_ms": 1e3 * float(np.percentile(ages, 99)),
               "overruns": stats.overruns, "cpu_s": c1 - c0, "wall_s": t1 - t0,
               "updates": sent, "vehicles": len(st.members),
               "slow_frames": st.batch.sender.slow_sent if st.batch is not None else None,
               "active_at_end": int(loop.active.sum()), "supervised": loop.supervising,
               "safety_events": len(loop.stats()["safety_events"])}
        await st.stop_loop()
    return out


# ------------------------------------------------------------------------- MAVSDK worker

async def _mavsdk(urls: list[str], seconds: float) -> dict[str, Any]:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    n = len(urls)
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    for url in dict.fromkeys(urls):
        await m.add_any_connection(url)
    deadline = time.monotonic() + 120
    while await m.system_count() < n:
        if time.monotonic() > deadline:
            raise SystemExit(f"MAVSDK saw {await m.system_count()} of {n} systems")
        await asyncio.sleep(0.2)
    systems = await m.get_systems()
    index = {}
    for s in systems:
        index[await s.get_system_id()] = s
    slots = np.array(grid(n))[:, (1, 0, 2)] * [1, 1, -1]   # NED
    state = np.zeros((n, 6))
    stamp = np.full(n, np.nan)
    offboards = []
    tasks = []

    async def follow(i: int, tel: Any) -> None:
        async for pv in tel.subscribe_position_velocity_ned():
            state[i] = (pv.position.north_m, pv.position.east_m, pv.position.down_m,
                        pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s)
            stamp[i] = time.monotonic()

    for i in range(n):
        s = index[sysid(i)]
        tel = TelemetryAsync(s)
        await tel.set_rate_position_velocity_ned(RATE_HZ)
        # What the station lowers, lowered here too where MAVSDK's API can (like for like):
        # ATTITUDE and GLOBAL_POSITION_INT to 2 Hz, GPS_RAW_INT to 1 Hz.
        for set_rate, hz in ((tel.set_rate_attitude_euler, 2.0), (tel.set_rate_position, 2.0),
                             (tel.set_rate_raw_gps, 1.0)):
            try:
                await set_rate(hz)
            except Exception as exc:  # a refused rate is reported, not fatal
                print(f"MAVSDK: {getattr(set_rate, '__name__', set_rate)}: {exc}",
                      file=sys.stderr)
        offboards.append(OffboardAsync(s))
        tasks.append(asyncio.ensure_future(follow(i, tel)))
    period = 1.0 / RATE_HZ
    ages: list[np.ndarray] = []
    busy: list[float] = []
    counts = {"updates": 0, "ticks": 0}

    async def tick() -> None:
        b0 = time.perf_counter()
        ages.append(time.monotonic() - stamp)
        acc = 1.0 * (slots - state[:, :3]) - 2.0 * state[:, 3:]
        await asyncio.gather(*(offboards[i].set_acceleration_ned(
            AccelerationNed(float(acc[i, 0]), float(acc[i, 1]), float(acc[i, 2])))
            for i in range(n)))
        counts["updates"] += n
        counts["ticks"] += 1
        busy.append(time.perf_counter() - b0)

    async def run_for(duration: float) -> None:
        start = time.monotonic()
        k = 0
        while time.monotonic() - start < duration:
            await tick()
            k += 1
            await asyncio.sleep(max(0.0, start + k * period - time.monotonic()))

    await run_for(WARMUP_S)
    ages.clear()
    busy.clear()
    counts.update(updates=0, ticks=0)
    print("START", flush=True)
    c0, t0 = time.process_time(), time.monotonic()
    await run_for(seconds)
    c1, t1 = time.process_time(), time.monotonic()
    print("END", flush=True)
    children = _children(os.getpid())
    for t in tasks:
        t.cancel()
    a = np.concatenate(ages) if ages else np.zeros(1)
    a = a[np.isfinite(a)]
    return {"rate_hz": counts["ticks"] / (t1 - t0),
            "tick_p50_ms": 1e3 * float(np.percentile(busy, 50)),
            "tick_p99_ms": 1e3 * float(np.percentile(busy, 99)),
            "age_p50_ms": 1e3 * float(np.percentile(a, 50)) if a.size else None,
            "age_p99_ms": 1e3 * float(np.percentile(a, 99)) if a.size else None,
            "cpu_s": c1 - c0, "wall_s": t1 - t0, "updates": counts["updates"],
            "vehicles": n, "child_processes": len(children)}


def _children(pid: int) -> list[str]:
    """Processes whose parent is ``pid`` (MAVSDK 4 should start none)."""
    return [p.name for p in Path("/proc").iterdir() if p.name.isdigit() and _ppid(p) == pid]


def _ppid(p: Path) -> int:
    try:
        return int((p / "stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return -1


# ------------------------------------------------------------------------- orchestration

def _run_worker(args: list[str], emu_pid: int, timeout_s: float) -> dict[str, Any]:
    """Run a worker process; the emulator's CPU is sampled at its START and END lines."""
    cmd = [sys.executable, str(Path(__file__).resolve()), *args]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    log = tempfile.TemporaryFile(mode="w+")   # MAVSDK's core logs every system it sees
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True, env=env)
    if PIN is not None:
        os.sched_setaffinity(proc.pid, {PIN[0]})   # its threads, started later, inherit it
    emu0 = emu1 = None
    result = None
    assert proc.stdout is not None
    try:
        for line in proc.stdout:
            line = line.strip()
            if line == "START":
                emu0 = _proc_cpu_s(emu_pid)
            elif line == "END":
                emu1 = _proc_cpu_s(emu_pid)
            elif line.startswith("RESULT "):
                result = json.loads(line[7:])
        proc.wait(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if result is None:
        log.seek(0)
        tail = log.read()[-2000:]
        raise SystemExit(f"worker {args[:2]} failed (exit {proc.returncode}):\n{tail}")
    log.close()
    if emu0 is not None and emu1 is not None:
        result["emulator_cpu_s"] = emu1 - emu0
    return result


class _Emulator:
    """``sim-bridge`` with ``n`` vehicles on shared, self-bound UDP ports (see ``SHARE``)."""

    def __init__(self, n: int, tmp: Path):
        from gcs_formation.emulator import EmulatorProcess, fleet_for

        names = [f"v{i + 1}" for i in range(n)]
        fleet = fleet_for(names, np.array(grid(n)), autopilot="px4", home=HOME, model="ideal",
                          extra={"ready_after_s": 0.5, "udp_mode": "serve",
                                 "udp_share": SHARE})
        for i, v in enumerate(fleet["vehicles"]):
            v.pop("port")
            v["sysid"] = sysid(i)
        tmp.mkdir()
        self.proc = EmulatorProcess(fleet, workdir=tmp, ready_timeout_s=300)

    def __enter__(self) -> tuple[int, list[str]]:
        from gcs_formation.emulator import served_urls

        emu = self.proc.__enter__()
        assert emu.proc is not None
        if PIN is not None:
            os.sched_setaffinity(emu.proc.pid, {PIN[1]})
        return emu.proc.pid, served_urls(emu.ports)

    def __exit__(self, *exc: object) -> None:
        self.proc.__exit__(*exc)


def measure(n: int, seconds: float, mavsdk_n: int, supervise: bool = False,
            tlog: bool = False, python_walk: bool = False, use_filter: bool = True
            ) -> dict[str, Any]:
    """The station against ``n`` emulated vehicles, then MAVSDK against ``mavsdk_n`` (its own
    emulator process, the same fleet settings: a client must not pay for the telemetry of
    vehicles it does not fly)."""
    with tempfile.TemporaryDirectory(prefix="scale-") as tmp:
        out: dict[str, Any] = {}
        with _Emulator(n, Path(tmp) / "emu") as (pid, urls):
            cfg = Path(tmp) / "station.yaml"
            cfg.write_text(yaml.safe_dump(station_yaml(n, urls, use_filter)))
            out["station"] = _run_worker(
                ["--worker", "station", "--config", str(cfg), "--seconds", str(seconds),
                 *(["--supervise"] if supervise else []),
                 *(["--tlog-path", str(Path(tmp) / "station.tlog")] if tlog else []),
                 *(["--python-walk"] if python_walk else [])], pid, 600)
        if mavsdk_n:
            with _Emulator(mavsdk_n, Path(tmp) / "emu-mavsdk") as (pid, urls):
                out["mavsdk"] = _run_worker(
                    ["--worker", "mavsdk", "--urls", ",".join(urls), "--seconds",
                     str(seconds)], pid, 600)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="5,50,200,500")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--json", help="write the figures per size to this file")
    ap.add_argument("--mavsdk-max", type=int, default=25,
                    help="the MAVSDK loop flies min(size, this) vehicles (default 25)")
    ap.add_argument("--no-mavsdk", action="store_true")
    ap.add_argument("--pin", nargs="?", const="auto", default=None, metavar="CLIENT,EMULATOR",
                    help="pin the client and the emulator to cores of their own (default the "
                         "first two cores, client first; e.g. --pin 1,0 swaps them)")
    ap.add_argument("--supervise", action="store_true",
                    help="run the station's safety supervisor every tick, as in flight")
    ap.add_argument("--tlog", action="store_true",
                    help="the station records a .tlog, as fly and demo do by default")
    ap.add_argument("--python-walk", action="store_true",
                    help="the station receives through the Python walk (as without a C "
                         "compiler)")
    ap.add_argument("--no-filter", action="store_true",
                    help="the station flies without the improved variant's safety filter "
                         "(control/barrier.py; on by default, as in flight)")
    ap.add_argument("--worker", choices=("station", "mavsdk"), help=argparse.SUPPRESS)
    ap.add_argument("--config", help=argparse.SUPPRESS)
    ap.add_argument("--urls", help=argparse.SUPPRESS)
    ap.add_argument("--tlog-path", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker == "station":
        print("RESULT " + json.dumps(asyncio.run(_station(args.config, args.seconds,
                                                          args.supervise, args.tlog_path,
                                                          args.python_walk))),
              flush=True)
        return 0
    if args.worker == "mavsdk":
        print("RESULT " + json.dumps(asyncio.run(_mavsdk(args.urls.split(","), args.seconds))),
              flush=True)
        return 0
    try:
        sizes = [int(x) for x in args.sizes.split(",")]
    except ValueError:
        ap.error(f"--sizes: expected numbers like 5,50,200 (got {args.sizes!r})")
    if any(s < 1 or s > 1000 for s in sizes):
        ap.error("--sizes: each size must be 1..1000")
    global PIN
    cores = sorted(os.sched_getaffinity(0))
    if args.pin is not None and args.pin != "auto":
        try:
            client, emulator = (int(x) for x in args.pin.split(","))
        except ValueError:
            ap.error(f"--pin: expected two core numbers like 1,0 (got {args.pin!r})")
        if client == emulator or not {client, emulator} <= set(cores):
            ap.error(f"--pin: two different cores of {cores} (got {args.pin!r})")
        PIN = (client, emulator)
    elif args.pin is not None and len(cores) >= 2:
        PIN = (cores[0], cores[1])
    if PIN is not None:
        os.sched_setaffinity(0, {PIN[1]})
    load = os.getloadavg()
    print(f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, nproc {os.cpu_count()}, "
          f"load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; {args.seconds:g} s per "
          f"measurement at {RATE_HZ:g} Hz; "
          + (f"client on core {PIN[0]}, emulator on core {PIN[1]}" if PIN else "not pinned")
          + ("; safety filter off" if args.no_filter else "; safety filter on"))
    print(f"{'vehicles':>8} {'loop':>6} {'rate':>8} {'tick p50':>9} {'tick p99':>9} "
          f"{'age p50/p99':>12} {'CPU s':>6} {'emu CPU s':>9} {'updates/CPU-s':>13} "
          f"{'ratio':>6}")
    results: dict[str, Any] = {}
    for n in sizes:
        mn = 0 if args.no_mavsdk else min(n, args.mavsdk_max, SHARE)
        r = measure(n, args.seconds, mn, args.supervise, args.tlog,
                    args.python_walk, not args.no_filter)
        s = r["station"]
        s_ups = s["updates"] / s["cpu_s"]
        row = {"rate_hz": s["rate_hz"], "tick_p50_ms": s["tick_p50_ms"],
               "tick_p99_ms": s["tick_p99_ms"], "age_p50_ms": s["age_p50_ms"],
               "age_p99_ms": s["age_p99_ms"], "station_cpu_s": s["cpu_s"],
               "emulator_cpu_s": s.get("emulator_cpu_s"), "updates_per_cpu_s": s_ups,
               "overruns": s["overruns"], "mavsdk_updates_per_cpu_s": None, "ratio": None}
        _print(n, "station", s, s_ups, None)
        if "mavsdk" in r:
            mv = r["mavsdk"]
            m_ups = mv["updates"] / mv["cpu_s"]
            row.update(mavsdk_updates_per_cpu_s=m_ups, ratio=s_ups / m_ups,
                       mavsdk_vehicles=mv["vehicles"], mavsdk_rate_hz=mv["rate_hz"],
                       mavsdk_tick_p99_ms=mv["tick_p99_ms"], mavsdk_cpu_s=mv["cpu_s"],
                       mavsdk_emulator_cpu_s=mv.get("emulator_cpu_s"),
                       mavsdk_child_processes=mv["child_processes"])
            _print(mv["vehicles"], "MAVSDK", mv, m_ups, s_ups / m_ups)
        results[str(n)] = row
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


def _print(n: int, what: str, s: dict[str, Any], ups: float, ratio: float | None) -> None:
    age = (f"{s['age_p50_ms']:.0f}/{s['age_p99_ms']:.0f} ms" if s.get("age_p50_ms") is not None
           else "-")
    emu = s.get("emulator_cpu_s")
    print(f"{n:>8} {what:>6} {s['rate_hz']:>5.1f} Hz {s['tick_p50_ms']:>6.2f} ms "
          f"{s['tick_p99_ms']:>6.2f} ms {age:>12} {s['cpu_s']:>6.2f} "
          f"{emu if emu is not None else float('nan'):>9.2f} {ups:>13,.0f} "
          f"{'' if ratio is None else f'{ratio:.1f}x':>6}", flush=True)


if __name__ == "__main__":
    sys.exit(main())

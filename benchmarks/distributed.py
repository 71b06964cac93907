"""Centralised vs distributed: the demo flown by the station, then by one agent per vehicle.

    python3 benchmarks/distributed.py [--scenario FILE] [--rows central,dist,lat50,bridged]
                                      [--speedup K] [--output DIR] [--json PATH]

Each row is one real flight against the emulator (``gcs-formation demo``, PX4 personality,
calibrated model; the paper's five vehicles unless ``--scenario``):

``central``  ``demo``: the station flies every vehicle;
``dist``     ``demo --distributed``: one ``gcs-formation agent`` process per vehicle, a local
             mosquitto between them;
``lat50``    the same with every agent behind a relay adding 50 ms each way to the broker
             (a neighbour's state is then at least 100 ms old);
``bridged``  the same with two mosquitto brokers bridged to each other, the agents split
             between them (the multi-machine case on one machine).

Columns: arrival, post-avoidance formation error, minimum separation and obstacle clearance,
collisions, landed, how often the demo's operator had to resume a formation that held (a
neighbour's state older than ``stale_after_s``; docs/distributed.md); per-tick latency: the
loop's compute time per tick (p99; the worst agent)
and the age of the states the law used (mean and p99: the station's telemetry; an agent's
neighbours' states from the broker). Run it under the machine's lock, one row at a time if
the lock is shared (``--json`` each, then ``--table A.json B.json ...`` prints them together):
``flock /work/notes/heavy.lock python3 benchmarks/distributed.py --rows dist --json dist.json``.

``--nav-latency``: fly nothing; five MQTT clients publish a nav-sized message at 50 Hz each and
every client hears every other, through a local mosquitto directly and through the 50 ms
relay (``mqtt.delay_proxy``): the broker's share of a neighbour's state age (8 s each).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROWS = {
    "central": ("centralised (station)", []),
    "dist": ("distributed (agents)", ["--distributed"]),
    "lat50": ("distributed, +50 ms broker", ["--distributed", "--broker-latency-ms", "50"]),
    "bridged": ("distributed, 2 bridged brokers", ["--distributed", "--bridged"]),
}


def fly(row: str, out: Path, args: argparse.Namespace) -> dict[str, Any]:
    label, flags = ROWS[row]
    cmd = [sys.executable, "-m", "gcs_formation", "demo", "--output", str(out), "--no-table",
           "--speedup", f"{args.speedup:g}", *flags]
    if args.scenario:
        cmd += ["--scenario", args.scenario]
    t0 = time.monotonic()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=1800,
                       env=dict(os.environ, PYTHONUNBUFFERED="1"))
    (out / "stderr.txt").write_text(r.stderr)
    (out / "stdout.txt").write_text(r.stdout)
    rep_path = out / "report.json"
    rep = json.loads(rep_path.read_text()) if rep_path.is_file() else {}
    res: dict[str, Any] = {"row": row, "label": label, "rc": r.returncode,
                           "wall_s": time.monotonic() - t0}
    for k in ("arrival_time_s", "post_avoidance_error_mean_m", "min_separation_m",
              "min_obstacle_clearance_m", "collisions"):
        res[k] = rep.get(k)
    landed = [ln for ln in r.stdout.splitlines() if ln.startswith("landed and disarmed:")]
    res["landed"] = landed[-1].split(":")[1].split(";")[0].strip() if landed else "?"
    res["resumes"] = len(rep.get("run", {}).get("resumes") or [])
    if "distributed" in rep:
        d = rep["distributed"]
        res["tick_p99_s"] = d.get("tick_time_p99_s")
        res["age_mean_s"] = d.get("neighbour_state_age_mean_s")
        res["age_p99_s"] = d.get("neighbour_state_age_p99_s")
        res["holds"] = sum(sum(1 for e in ev if "formation holding" in e)
                           for ev in rep.get("run", {}).get("events", {}).values())
    else:
        link = rep.get("link", {})
        res["tick_p99_s"] = link.get("tick_time_p99_s")
        res["age_mean_s"] = link.get("telemetry_age_mean_s")
        res["age_p99_s"] = link.get("telemetry_age_p99_s")
        res["holds"] = sum(1 for e in rep.get("run", {}).get("events", [])
                           if "formation holding" in e)
    return res


def nav_latency(delay_ms: float, *, clients: int = 5, seconds: float = 8.0) -> str:
    """Publish-to-receive time of nav-sized messages among ``clients`` agents' clients."""
    import asyncio
    import tempfile

    import aiomqtt
    import numpy as np

    from gcs_formation.cli.demo_distributed import start_proxy
    from gcs_formation.mqtt.bridge import NODELAY
    from gcs_formation.mqtt.broker import LocalBroker

    names = [f"a{i}" for i in range(clients)]

    async def run(port: int, pw: dict[str, str]) -> list[float]:
        lat: list[float] = []
        cs = [aiomqtt.Client("127.0.0.1", port, username=n, password=pw[n],
                             protocol=aiomqtt.ProtocolVersion.V5, socket_options=NODELAY)
              for n in names]
        for c in cs:
            await c.__aenter__()
            await c.subscribe("gcs-formation/f/agent/+/nav")

        async def rx(c: aiomqtt.Client) -> None:
            async for m in c.messages:
                lat.append(time.time() - json.loads(m.payload)["t"])  # type: ignore[arg-type]

        async def tx(n: str, c: aiomqtt.Client) -> None:
            for _ in range(int(seconds * 50)):
                await c.publish(f"gcs-formation/f/agent/{n}/nav",
                                json.dumps({"t": time.time(), "pad": "x" * 600}))
                await asyncio.sleep(0.02)

        tasks = [asyncio.create_task(rx(c)) for c in cs]
        await asyncio.gather(*(tx(n, c) for n, c in zip(names, cs, strict=True)))
        await asyncio.sleep(0.5)
        for t in tasks:
            t.cancel()
        for c in cs:
            await c.__aexit__(None, None, None)
        return lat

    with tempfile.TemporaryDirectory() as tmp, \
            LocalBroker(Path(tmp) / "b", agents=names, verbose=False) as b:
        port, proc = b.port, None
        if delay_ms > 0:
            proc, port = start_proxy(b.port, delay_ms, Path(tmp) / "proxy.log")
        try:
            a = 1000 * np.asarray(asyncio.run(run(port, {n: b.password(n) for n in names})))
        finally:
            if proc is not None:
                proc.terminate()
                proc.wait()
    return (f"| {clients} clients, {delay_ms:g} ms relay | {a.size} | {np.median(a):.1f} ms | "
            f"{np.percentile(a, 99):.1f} ms | {a.max():.1f} ms |")


def fmt(x: Any, unit: str = "", scale: float = 1.0, nd: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, int | float):
        return f"{x * scale:.{nd}f}{unit}"
    return str(x)


def table(rows: list[dict[str, Any]]) -> str:
    head = ("| run | arrival | post-avoidance error | min separation | min clearance | "
            "collisions | landed | operator resumes | tick p99 | state age mean / p99 |")
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        lines.append(
            f"| {r['label']} | {fmt(r['arrival_time_s'], ' s', nd=1)} | "
            f"{fmt(r['post_avoidance_error_mean_m'], ' m', nd=4)} | "
            f"{fmt(r['min_separation_m'], ' m')} | {fmt(r['min_obstacle_clearance_m'], ' m')} | "
            f"{fmt(r['collisions'], nd=0)} | {r['landed']} | {r.get('resumes', 0)} | "
            f"{fmt(r['tick_p99_s'], ' ms', 1000, 1)} | "
            f"{fmt(r['age_mean_s'], '', 1000, 0)} / {fmt(r['age_p99_s'], ' ms', 1000, 0)} |")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scenario", default=None, help="another demo scenario (default the paper's)")
    p.add_argument("--rows", default="central,dist,lat50,bridged",
                   help="comma-separated subset of: " + ", ".join(ROWS))
    p.add_argument("--speedup", type=float, default=1.0)
    p.add_argument("--output", default="distributed-bench", help="one folder per row here")
    p.add_argument("--json", default=None, help="also write the rows as JSON here")
    p.add_argument("--nav-latency", action="store_true",
                   help="fly nothing: the broker's share of a neighbour's state age")
    p.add_argument("--table", nargs="+", metavar="JSON", default=None,
                   help="fly nothing: print the table of rows written earlier with --json")
    args = p.parse_args()
    if args.table:
        print(table([r for f in args.table for r in json.loads(Path(f).read_text())]))
        return 0
    if args.nav_latency:
        print("| broker path | messages | median | p99 | max |\n|---|---|---|---|---|")
        for d in (0.0, 50.0):
            print(nav_latency(d), flush=True)
        return 0
    rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    bad = [r for r in rows if r not in ROWS]
    if bad:
        print(f"distributed.py: unknown row(s) {', '.join(bad)} (expected {', '.join(ROWS)})",
              file=sys.stderr)
        return 2
    out = Path(args.output)
    results = []
    for row in rows:
        d = out / row
        d.mkdir(parents=True, exist_ok=True)
        print(f"distributed.py: flying {row} ({ROWS[row][0]})...", file=sys.stderr, flush=True)
        res = fly(row, d, args)
        results.append(res)
        print(f"distributed.py: {row}: rc {res['rc']}, {res['wall_s']:.0f} s wall, "
              f"formation holds {res['holds']}", file=sys.stderr, flush=True)
    print(table(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0 if all(r["rc"] == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())

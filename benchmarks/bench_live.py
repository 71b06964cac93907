"""The live view's push rate and cost during a real demo flight, as a table.

Flies ``demo --scenario tests/data/station-three.yaml --model ideal --web 0`` (three PX4
vehicles; ``--scenario`` / ``--speedup`` change it), connects ``--viewers`` websocket clients
to the page's ``/ws`` and records, per client, every frame's arrival (wall clock) and size;
prints the frame rate, the gaps between frames (median, p99, max), the bytes per frame, how
far the frame's own timestamp is behind its arrival, and the flight's loop statistics (the
station's report: achieved rate, overruns) beside a run without the page, for the cost.

    python3 benchmarks/bench_live.py [--runs 1] [--viewers 1] [--speedup 1]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


async def _watch(url: str, n: int, stats: list[dict[str, list[float]]]) -> None:
    from websockets.asyncio.client import connect

    async def one(rec: dict[str, list[float]]) -> None:
        try:
            async with connect(url.replace("http://", "ws://") + "ws", max_size=None) as ws:
                async for raw in ws:
                    now = time.time()
                    msg = json.loads(raw)
                    if msg.get("type") == "frame":
                        rec["t"].append(now)
                        rec["bytes"].append(len(raw))
                        rec["lag"].append(now - float(msg["t_unix_s"]))
        except Exception:
            return   # the demo ended

    await asyncio.gather(*(one(r) for r in stats[:n]))


def fly(scenario: Path, speedup: float, viewers: int) -> dict[str, object]:
    out = Path(tempfile.mkdtemp(prefix="bench-live-"))
    args = [sys.executable, "-m", "gcs_formation", "demo", "--scenario", str(scenario),
            "--model", "ideal", "--speedup", str(speedup), "--start-alt", "2",
            "--output", str(out), "--no-table", "--no-tlog"]
    if viewers:
        args += ["--web", "0"]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         cwd=out, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    stats: list[dict[str, list[float]]] = [{"t": [], "bytes": [], "lag": []}
                                          for _ in range(viewers)]
    assert p.stderr is not None
    if viewers:
        for line in p.stderr:
            m = re.search(r"live view: (http://\S+/)", line)
            if m:
                asyncio.run(_watch(m.group(1), viewers, stats))
                break
    p.communicate(timeout=600)
    report = json.loads((out / "report.json").read_text())
    link = report.get("link", {})
    row: dict[str, object] = {"viewers": viewers,
                              "loop_hz": link.get("achieved_rate_hz"),
                              "overruns": link.get("overruns"),
                              "jitter_p99_ms": 1000 * float(link.get("jitter_p99_s") or 0)}
    if viewers:
        t = np.concatenate([np.diff(s["t"]) for s in stats if len(s["t"]) > 1])
        span = np.mean([s["t"][-1] - s["t"][0] for s in stats if len(s["t"]) > 1])
        frames = np.mean([len(s["t"]) for s in stats])
        row.update(frames=int(frames), rate_hz=(frames - 1) / span,
                   gap_p50_ms=1000 * np.median(t), gap_p99_ms=1000 * np.percentile(t, 99),
                   gap_max_ms=1000 * t.max(),
                   bytes=int(np.mean(np.concatenate([s["bytes"] for s in stats]))),
                   lag_p99_ms=1000 * np.percentile(np.concatenate([s["lag"] for s in stats]),
                                                   99))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default=str(ROOT / "tests" / "data" / "station-three.yaml"))
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--viewers", type=int, default=1)
    ap.add_argument("--runs", type=int, default=1)
    a = ap.parse_args()
    rows = []
    for _ in range(a.runs):
        rows.append(fly(Path(a.scenario), a.speedup, 0))
        rows.append(fly(Path(a.scenario), a.speedup, a.viewers))
    cols = ("viewers", "frames", "rate_hz", "gap_p50_ms", "gap_p99_ms", "gap_max_ms", "bytes",
            "lag_p99_ms", "loop_hz", "overruns", "jitter_p99_ms")
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join("-" if r.get(c) is None else
                         (f"{r[c]:.1f}" if isinstance(r[c], float) else str(r[c]))
                         for c in cols))


if __name__ == "__main__":
    main()

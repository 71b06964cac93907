"""100,000 fuzzed frames into the station's links while it flies, beside a clean flight.

Flies tests/data/station-three.yaml (three PX4 vehicles over UDP, or with ``--autopilot
ardupilot`` three ArduPilot vehicles over TCP; calibrated model, real time) through a relay
(tests/udp_relay.py, tests/tcp_relay.py) twice: once clean, once with ``--frames`` fuzz frames
(tests/station_fuzz.py: random bytes, bit flips, truncations, wrong CRCs, wrong lengths,
unknown message ids, NaN telemetry from the vehicles themselves, foreign systems, MAVLink 1)
sent from each vehicle's own peer over the flight. Prints what was sent, what the station
counted, and the flight's metrics side by side; exits 1 if the fuzzed flight crashed, hung,
did not complete or missed the bars (0 collisions, separation > 1 m, post-avoidance error
< 0.3 m, all landed).

Usage: ``python3 benchmarks/fuzz_station.py [--frames 100000] [--hold 20] [--seed 1]
[--autopilot px4|ardupilot]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.station_fuzz import KINDS, fly_fuzzed  # noqa: E402

METRICS = ("post_avoidance_error_mean_m", "min_separation_m", "min_obstacle_clearance_m",
           "collisions", "arrival_time_s", "peak_speed_mps")


def ok(run: dict) -> bool:
    rep = run["report"]
    return (not run["hung"] and run["returncode"] == 0 and bool(rep.get("run", {}).get(
        "completed")) and rep.get("collisions") == 0 and rep.get("min_separation_m", 0) > 1.0
        and rep.get("post_avoidance_error_mean_m", 1) < 0.3
        and all(v["landed"] == "on_ground" and not v["armed"]
                for v in rep.get("run", {}).get("vehicles", [])))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--hold", type=float, default=20.0,
                    help="hold at the target this long (s) so that the fuzz spreads over a "
                         "longer flight (default 20)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                    help="px4: the links are UDP; ardupilot: TCP (default px4)")
    args = ap.parse_args()
    runs = {}
    for name, frames in (("clean", 0), ("fuzzed", args.frames)):
        with tempfile.TemporaryDirectory(prefix=f"fuzz-station-{name}-") as tmp:
            print(f"flying {name} ...", file=sys.stderr, flush=True)
            # The fuzz ends before the landing does, so that every frame reaches the station.
            runs[name] = fly_fuzzed(Path(tmp), frames=frames, duration_s=12.0 + args.hold,
                                    seed=args.seed, hold_s=args.hold, timeout_s=600,
                                    autopilot=args.autopilot)
    fz = runs["fuzzed"]
    print(f"fuzz frames sent: {fz['injected']} (asked {args.frames}), by kind:")
    for k in KINDS:
        print(f"  {k:<14} {fz['sent'].get(k, 0):>7}")
    print()
    print(f"{'':<30} {'clean':>12} {'fuzzed':>12}")
    for key, label in (("returncode", "exit status"), ("hung", "hung"),
                       ("wall_s", "wall time (s)"), ("station_cpu_s", "station CPU (s)")):
        a, b = runs["clean"][key], fz[key]
        fmt = (lambda v: f"{v:.1f}") if isinstance(a, float) else str
        print(f"{label:<30} {fmt(a):>12} {fmt(b):>12}")
    for key in ("corrupt_frames", "invalid_frames", "unknown_frames", "packets_received"):
        vals = [sum(s.get(key, 0) for s in r["report"].get("link", {}).get("links", {})
                    .values()) for r in (runs["clean"], fz)]
        print(f"{'station ' + key:<30} {vals[0]:>12} {vals[1]:>12}")
    for key in ("overruns", "telemetry_age_p99_s", "tick_time_p99_s"):
        vals = [r["report"].get("link", {}).get(key) for r in (runs["clean"], fz)]
        print(f"{key:<30} {_fmt(vals[0]):>12} {_fmt(vals[1]):>12}")
    for key in METRICS:
        vals = [r["report"].get(key) for r in (runs["clean"], fz)]
        print(f"{key:<30} {_fmt(vals[0]):>12} {_fmt(vals[1]):>12}")
    landed = [sum(v["landed"] == "on_ground" and not v["armed"]
                  for v in r["report"].get("run", {}).get("vehicles", []))
              for r in (runs["clean"], fz)]
    print(f"{'landed and disarmed':<30} {landed[0]:>10}/3 {landed[1]:>10}/3")
    done = [bool(r["report"].get("run", {}).get("completed")) for r in (runs["clean"], fz)]
    print(f"{'mission completed':<30} {done[0]!s:>12} {done[1]!s:>12}")
    for key in ("stale_events", "safety_events"):
        vals = [len(r["report"].get("link", {}).get(key, [])) for r in (runs["clean"], fz)]
        print(f"{key:<30} {vals[0]:>12} {vals[1]:>12}")
    print(f"{'meets the bars':<30} {ok(runs['clean'])!s:>12} {ok(fz)!s:>12}")
    for e in fz["report"].get("run", {}).get("events", []):
        if "safety" in e or "out of the formation" in e or "failed" in e:
            print(f"  fuzzed: {e}")
    if "Traceback" in fz["stderr"]:
        print(fz["stderr"][-3000:], file=sys.stderr)
        return 1
    return 0 if ok(fz) else 1


def _fmt(v: object) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


if __name__ == "__main__":
    sys.exit(main())

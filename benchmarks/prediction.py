"""Does the emulator predict real SITL? A generated family of flight files, flown on both.

    python3 benchmarks/prediction.py generate --count 20 --seed 0 --out DIR
    python3 benchmarks/prediction.py fly DIR/*.yaml --autopilot px4|ardupilot
        [--columns sitl,emulator] [--results DIR] [--emulator-noise sitl]
    python3 benchmarks/prediction.py report DIR/results

``generate`` writes the family (issue 28): five vehicles on the kit's homes (4.54 m apart on
one east-west line, so every start is off its slot), a chevron of ``spacing`` 1-2 m, a leg
north of 25-45 m, a climb (or descent) of -2..+4 m to the target, two spherical obstacles of
0.8-1.6 m radius near the path (at 30-45 % and 65-80 % of the leg, within 1.5 spacings of the
leader's line, at the height of the climb there +-0.5 m), the offsets permuted (a vehicle's
home need not be next to its slot). The numbers come from ``--seed``: the same seed, the same
files.

``fly`` flies each file with ``benchmarks/sitl_flight.py``: the SITL column under the machine's
SITL lock (``flock /tmp/gcs-formation-sitl.lock``, held for that flight only), the emulator
column without it; one JSON per file and column in ``--results``. ``report`` prints per file
the emulator / SITL ratio of the post-avoidance error, the minimum separation and the minimum
obstacle clearance, whether the outcome (arrived / safety stop) is the same, and the worst case;
"ok" is issue 28's bar: within 30 % or 0.03 m (error) / 0.3 m (separation, clearance).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml

HERE = Path(__file__).resolve().parent
HOME_STEP_M = 4.54
LOCK = "/tmp/gcs-formation-sitl.lock"
METRICS = (("post_avoidance_error_mean_m", 0.03), ("min_separation_m", 0.3),
           ("min_obstacle_clearance_m", 0.3))
NAMES = ("left2", "left1", "leader", "right1", "right2")


def flight_file(rng: np.random.Generator, name: str) -> dict:
    """One member of the family (see the module docstring)."""
    spacing = float(rng.uniform(1.0, 2.0))
    leg = float(rng.uniform(25.0, 45.0))
    climb = float(rng.uniform(-2.0, 4.0))
    lead_x = 2 * HOME_STEP_M
    slots = [(-2 * spacing, -1.6 * spacing), (-spacing, -0.8 * spacing), (0.0, 0.0),
             (spacing, -0.8 * spacing), (2 * spacing, -1.6 * spacing)]
    order = [int(i) for i in rng.permutation(5)]
    if order[2] != 2:   # the leader keeps its slot (the formation's origin)
        j = order.index(2)
        order[j], order[2] = order[2], 2
    vehicles = []
    for k, name_k in enumerate(NAMES):
        ox, oy = slots[order[k]]
        vehicles.append({"name": name_k, "offset_m": [round(ox, 2), round(oy, 2), 0.0],
                         "start_m": [round(k * HOME_STEP_M, 2), 0.0, 0.0],
                         "url": f"udpin://0.0.0.0:{14540 + k}", "sysid": k + 1,
                         "autopilot": "ardupilot"})
    obstacles = []
    for lo, hi in ((0.30, 0.45), (0.65, 0.80)):
        f = float(rng.uniform(lo, hi))
        obstacles.append({
            "center_m": [round(lead_x + float(rng.uniform(-1.5, 1.5)) * spacing, 2),
                         round(f * leg, 2), round(f * climb + float(rng.uniform(-0.5, 0.5)), 2)],
            "radius_m": round(float(rng.uniform(0.8, 1.6)), 2)})
    return {
        "name": name,
        "leader": {"start_m": [lead_x, 0.0, 0.0], "target_m": [lead_x, round(leg, 2),
                                                                round(climb, 2)]},
        "vehicles": vehicles,
        "topology": {"kind": "ring", "leader_links": "all"},
        "gains": {"d_o": 1.0, "d_safe": round(0.75 * spacing, 2)},
        "obstacles": obstacles,
        "limits": {"accel_mps2": 3.0, "speed_mps": 5.0, "collision_distance_m": 0.5},
        "control": {"variant": "improved", "gain_profile": "flight", "loop_period_s": 0.02,
                    "latency_s": 0.02, "plant_lag_s": 0.05},
        "station": {"rate_hz": 50, "stale_after_s": 0.5, "connect_timeout_s": 90},
    }


def generate(count: int, seed: int, out: Path) -> list[Path]:
    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(count):
        name = f"pred-s{seed}-{i:02d}"
        path = out / f"{name}.yaml"
        path.write_text(f"# benchmarks/prediction.py generate --seed {seed} (file {i})\n"
                        + yaml.safe_dump(flight_file(rng, name), sort_keys=False))
        paths.append(path)
    return paths


def fly(files: list[Path], autopilot: str, columns: list[str], results: Path,
        noise: str) -> None:
    results.mkdir(parents=True, exist_ok=True)
    for f in files:
        for col in columns:
            js = results / f"{f.stem}-{autopilot}-{col}.json"
            if js.is_file():
                continue   # resumable
            cmd = [sys.executable, str(HERE / "sitl_flight.py"), str(f), "--autopilot",
                   autopilot, "--columns", col, "--emulator-noise", noise,
                   "--output", str(results / "runs"), "--json", str(js)]
            if col == "sitl":
                cmd = ["flock", LOCK, *cmd]
            print(f"$ {' '.join(cmd)}", file=sys.stderr, flush=True)
            subprocess.run(cmd, check=False, stdout=subprocess.DEVNULL)


def outcome(rep: dict) -> str:
    if rep.get("error") or rep.get("exit_status") not in (0, None):
        return "stopped"
    return "arrived" if rep.get("arrival_time_s") is not None else "stopped"


def report(results: Path) -> int:
    rows = []
    for js in sorted(results.glob("*-sitl.json")):
        emu = js.with_name(js.name.replace("-sitl.json", "-emulator.json"))
        if not emu.is_file():
            continue
        s = json.loads(js.read_text())["sitl1"]
        e = json.loads(emu.read_text())["emulator"]
        rows.append((js.name[: -len("-sitl.json")], s, e))
    if not rows:
        print(f"prediction: no file flown on both in {results}", file=sys.stderr)
        return 2
    head = f"{'file':<28}{'outcome sitl/emu':>22}" + "".join(
        f"{m.split('_m')[0][:22]:>30}" for m, _ in METRICS)
    print(head)
    worst: dict[str, float] = {m: 1.0 for m, _ in METRICS}
    bad = 0
    for name, s, e in rows:
        os_, oe = outcome(s), outcome(e)
        line = f"{name:<28}{os_ + '/' + oe:>22}"
        ok = os_ == oe
        for m, floor in METRICS:
            a, b = s.get(m), e.get(m)
            if a is None or b is None:
                line += f"{'-':>30}"
                continue
            ratio = b / a if a else float("inf")
            within = abs(b - a) <= max(0.3 * abs(a), floor)
            ok &= within
            dev = max(ratio, 1 / ratio) if ratio > 0 else float("inf")
            worst[m] = max(worst[m], dev)
            line += f"{f'{a:.3f} / {b:.3f} = {ratio:.2f}' + ('' if within else ' !'):>30}"
        bad += not ok
        print(line + ("" if ok else "   <- outside the bar"))
    print("worst ratio (max of r, 1/r): " + ", ".join(f"{m} {v:.2f}" for m, v in worst.items()))
    print(f"{len(rows) - bad}/{len(rows)} files within the bar (30 % or 0.03 m / 0.3 m, "
          "same outcome)")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate")
    g.add_argument("--count", type=int, default=20)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", type=Path, default=Path("prediction-files"))
    f = sub.add_parser("fly")
    f.add_argument("files", nargs="+", type=Path)
    f.add_argument("--autopilot", choices=("px4", "ardupilot"), required=True)
    f.add_argument("--columns", default="sitl,emulator")
    f.add_argument("--emulator-noise", choices=("none", "sitl"), default="sitl")
    f.add_argument("--results", type=Path, default=Path("prediction-results"))
    r = sub.add_parser("report")
    r.add_argument("results", type=Path)
    a = ap.parse_args(argv)
    if a.cmd == "generate":
        for p in generate(a.count, a.seed, a.out):
            print(p)
        return 0
    if a.cmd == "fly":
        fly(a.files, a.autopilot, [c.strip() for c in a.columns.split(",") if c.strip()],
            a.results, a.emulator_noise)
        return report(a.results)
    return report(a.results)


if __name__ == "__main__":
    sys.exit(main())

"""Fly a flight file on real PX4 SIH / ArduCopter SITL, on the emulator and offline; compare.

    python3 benchmarks/sitl_flight.py vehicles/chevron.yaml --autopilot px4 [--vehicles N]
        [--runs 2] [--columns sitl,emulator,offline] [--output DIR] [--json OUT]

``--autopilot mixed`` flies the first ``--px4 K`` vehicles (default 3) on PX4 SIH and the rest
on ArduCopter. Each SITL run starts the instances with the kit in ``../shared/sitl/`` (its
``start.sh``, fresh parameters, homes laid out where the file's vehicles start), flies the file
with ``gcs-formation fly`` (the real CLI, as an operator would), then stops the instances with
the kit's ``stop.sh`` (also on Ctrl-C or failure). The emulator column flies the same file
through ``sim-bridge`` (same homes, same personalities per vehicle); the offline column is
``gcs-formation``'s simulator flying the station's exact loop (the first vehicle's autopilot).

Printed: the report's metrics per column, the horizontal position std of every vehicle while
the formation holds at the target, peak speed, landed; ``--json`` writes them.

Needs the SITL builds (``../shared/sitl/README.md``); exits 2 with the reason when they are
absent. CI flies the ``sitl`` test tier instead (``tests/sitl/``, docs/sitl.md): the same
mixed fleet and file, each instance on ports of its own, from the kit's prebuilt binaries.
Environment: ``SITL_KIT`` (default ``<repo>/../shared/sitl``), ``SITL_DIR`` (``~/sitl``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

REPO = Path(__file__).resolve().parent.parent
KIT = Path(os.environ.get("SITL_KIT", REPO.parent / "shared" / "sitl"))
SITL_DIR = Path(os.environ.get("SITL_DIR", Path.home() / "sitl"))
PX4_BIN = SITL_DIR / "px4" / "PX4-Autopilot" / "build" / "px4_sitl_sih" / "bin" / "px4"
AP_BIN = SITL_DIR / "ardupilot" / "build" / "sitl" / "bin" / "arducopter"

#: The kit's default homes (README §5): ArduPilot instances are 0.00005° of longitude apart.
CMAC = (-35.363261, 149.165230, 584.0)
PX4_HOME = (47.397742, 8.545594, 489.4)
AP_LON_STEP_DEG = 0.00005
#: The parameters every PX4 SIH instance boots with (docs/sitl.md, "PX4 SIH's estimator").
PX4_PARAMS = REPO / "vehicles" / "px4-sih.params"
#: Seconds from start to armable (kit README §6: PX4 ~4.5 s, ArduCopter ~42 s), with margin.
BOOT_WAIT_S = {"px4": 8.0, "ardupilot": 46.0}


def sitl_missing(kinds: set[str]) -> str | None:
    """Why SITL cannot run here, or None."""
    if not KIT.is_dir():
        return f"SITL kit not found at {KIT} (set SITL_KIT)"
    for kind, path in (("px4", PX4_BIN), ("ardupilot", AP_BIN)):
        if kind in kinds and not path.is_file():
            return f"{kind} SITL not built: {path} missing (see {KIT / 'README.md'})"
    return None


def read_px4_params(path: Path) -> dict[str, str]:
    """``NAME VALUE`` per line (``#`` starts a comment) -> {NAME: VALUE}.

    Raises ValueError naming the file and line when a line is not a parameter and a number.
    """
    params: dict[str, str] = {}
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        if len(words) != 2 or not words[0].replace("_", "").isalnum():
            raise ValueError(f"{path}:{n}: expected 'NAME VALUE' (got {line.strip()!r})")
        try:
            float(words[1])
        except ValueError:
            raise ValueError(f"{path}:{n}: {words[0]}: value is not a number "
                             f"(got {words[1]!r})") from None
        params[words[0].upper()] = words[1]
    return params


def px4_params_arg(value: str) -> dict[str, str]:
    """``--px4-params FILE|none`` for argparse: the file's parameters, or none."""
    if value == "none":
        return {}
    try:
        return read_px4_params(Path(value))
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"{value}: {exc.strerror}") from None
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


@dataclass
class Slot:
    """One vehicle of the flight as laid out on SITL."""

    name: str
    autopilot: str
    instance: int          # the kit's instance number for that autopilot
    url: str
    sysid: int
    home: tuple[float, float, float]


def east_of(home: tuple[float, float, float], east_m: float) -> tuple[float, float, float]:
    lat, lon, alt = home
    dlon = math.degrees(east_m / (6378137.0 * math.cos(math.radians(lat))))
    return (lat, lon + dlon, alt)


def layout(names: list[str], kind: str, n_px4: int) -> tuple[list[Slot], float]:
    """Vehicle k on the kit: homes on one east-west line, k·spacing east of vehicle 0.

    The spacing is ArduPilot's fixed home step (0.00005° of longitude) so that both kits put
    their instances where the other would; returns the slots and the spacing (m).
    """
    base = PX4_HOME if kind == "px4" else CMAC
    spacing = math.radians(AP_LON_STEP_DEG) * 6378137.0 * math.cos(math.radians(base[0]))
    slots, counts = [], {"px4": 0, "ardupilot": 0}
    for k, name in enumerate(names):
        ap = kind if kind != "mixed" else ("px4" if k < n_px4 else "ardupilot")
        i = counts[ap]
        counts[ap] += 1
        url = (f"udpin://0.0.0.0:{14540 + i}" if ap == "px4"
               else f"tcp://127.0.0.1:{5760 + 10 * i}")
        slots.append(Slot(name, ap, i, url, i + 1, east_of(base, k * spacing)))
    return slots, spacing


def flight_yaml(src: Path, slots: list[Slot], spacing: float, *, urls: list[str] | None = None,
                sysids: list[int] | None = None) -> dict[str, Any]:
    """The file as flown: urls/sysids/autopilots per slot, origin at vehicle 0's home, starts
    on the homes (the file's own start_m are replaced: SITL homes lie on one line)."""
    raw = yaml.safe_load(src.read_text(encoding="utf-8"))
    lat, lon, alt = slots[0].home
    raw["origin"] = {"lat_deg": lat, "lon_deg": lon, "alt_m": alt}
    for k, (v, s) in enumerate(zip(raw["vehicles"], slots, strict=True)):
        v["url"] = urls[k] if urls is not None else s.url
        v["sysid"] = sysids[k] if sysids is not None else s.sysid
        v["autopilot"] = s.autopilot
        v["start_m"] = [round(k * spacing, 3), 0.0, 0.0]
    station = dict(raw.get("station") or {})
    station["connect_timeout_s"] = max(float(station.get("connect_timeout_s", 30)), 90.0)
    raw["station"] = station
    return raw


def run(cmd: list[str], *, env: dict[str, str] | None = None, log: Path | None = None,
        check: bool = True, timeout: float | None = None, echo: bool = False) -> tuple[int, str]:
    """Run ``cmd``; its output goes to ``log`` as it comes (and to stderr with ``echo``)."""
    print(f"$ {' '.join(cmd)}", file=sys.stderr, flush=True)
    lines: list[str] = []
    with subprocess.Popen(cmd, env={**os.environ, **(env or {})}, text=True, bufsize=1,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT) as p:
        deadline = None if timeout is None else time.monotonic() + timeout
        sink = log.open("w") if log is not None else None
        try:
            assert p.stdout is not None
            for line in p.stdout:
                lines.append(line)
                if sink is not None:
                    sink.write(line)
                    sink.flush()
                if echo:
                    sys.stderr.write("  | " + line)
                if deadline is not None and time.monotonic() > deadline:
                    p.kill()
                    break
        finally:
            if sink is not None:
                sink.close()
        rc = p.wait()
    text = "".join(lines)
    if check and rc != 0:
        raise RuntimeError(f"{cmd[0]} exited {rc}: {text[-2000:]}")
    return rc, text


class SitlFleet:
    """Start the kit's instances for ``slots``; stop them on exit (always)."""

    def __init__(self, slots: list[Slot], workdir: Path, nice: int = -10,
                 px4_params: dict[str, str] | None = None):
        self.nice = nice
        # Set at every boot through PX4's own PX4_PARAM_<NAME> mechanism (rcS), before ekf2
        # and the simulator start.
        self.px4_params = dict(px4_params or {})
        self.slots = slots
        self.workdir = workdir
        self.kinds = sorted({s.autopilot for s in slots})

    def __enter__(self) -> SitlFleet:
        try:
            for kind in self.kinds:
                mine = [s for s in self.slots if s.autopilot == kind]
                lat, lon, alt = mine[0].home
                if kind == "px4":
                    spacing = (0.0 if len(mine) < 2 else
                               (mine[1].home[1] - mine[0].home[1]) * math.pi / 180 * 6378137.0
                               * math.cos(math.radians(lat)))
                    env = {"PX4_FRESH": "1", "PX4_HOME_LAT": f"{lat:.7f}",
                           "PX4_HOME_LON": f"{lon:.7f}", "PX4_HOME_ALT": f"{alt:.2f}",
                           "PX4_HOME_SPACING_M": f"{spacing:.3f}", "PX4_GCS_PORT": "off",
                           "PX4_NICE": str(self.nice),
                           **{f"PX4_PARAM_{k}": v for k, v in self.px4_params.items()}}
                    run(["bash", str(KIT / "px4" / "start.sh"), str(len(mine))], env=env,
                        log=self.workdir / "px4-start.log", timeout=180)
                else:
                    env = {"SITL_HOME_LAT": f"{lat:.7f}", "SITL_HOME_LON": f"{lon:.7f}",
                           "SITL_HOME_ALT": f"{alt:.1f}", "SITL_HOME_HDG": "0",
                           "SITL_NICE": str(self.nice)}
                    run(["bash", str(KIT / "ardupilot" / "start.sh"), str(len(mine))], env=env,
                        log=self.workdir / "ardupilot-start.log", timeout=120)
            self.started = time.monotonic()
        except BaseException:
            self.stop()
            raise
        return self

    def wait_armable(self) -> None:
        wait = max(BOOT_WAIT_S[k] for k in self.kinds)
        left = wait - (time.monotonic() - self.started)
        if left > 0:
            print(f"sitl_flight: waiting {left:.0f} s for the autopilots to be armable "
                  "(EKF/GPS warm-up)", file=sys.stderr, flush=True)
            time.sleep(left)

    def stop(self) -> None:
        # Only the kinds this fleet started: the other kit's instances may be someone else's.
        for kind in self.kinds:
            with contextlib.suppress(Exception):
                run(["bash", str(KIT / kind / "stop.sh")], check=False, timeout=60)

    def __exit__(self, *exc: object) -> None:
        self.stop()


def fly(flight_path: Path, out: Path, label: str, hold_s: float,
        tlog: bool = True) -> dict[str, Any]:
    """``gcs-formation fly`` on the file; its report (plus the hold statistics)."""
    report, log = out / f"{label}-report.json", out / f"{label}-log.npz"
    cmd = [sys.executable, "-m", "gcs_formation", "fly", str(flight_path), "--no-table",
           "--report", str(report), "--log", str(log), "--plot", str(out / f"{label}.png"),
           "--hold", f"{hold_s:g}", *([] if tlog else ["--no-tlog"])]
    t0 = time.monotonic()
    rc, _ = run(cmd, log=out / f"{label}-fly.log", check=False, timeout=1200, echo=True)
    print(f"sitl_flight: {label}: fly exited {rc} after "
          f"{time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)
    if not report.is_file():
        return {"error": f"no report (exit {rc}); see {out / (label + '-fly.log')}"}
    rep = json.loads(report.read_text())
    rep.update(hold_stats(log, rep))
    rep["exit_status"] = rc
    return rep


def hold_stats(log: Path, report: dict[str, Any]) -> dict[str, Any]:
    """Horizontal position std per vehicle while the reference holds at the target: from
    the first tick the leader reference is within 1 cm of its final point to the end."""
    if not log.is_file():
        return {}
    d = np.load(log)
    t, pos, lead = d["times_s"], d["positions_m"], d["leader_pos_m"]
    if len(t) == 0:    # the formation never flew (fly writes the log all the same)
        return {"hold_s": 0.0}
    still = np.linalg.norm(lead - lead[-1], axis=1) < 0.01
    # The hold starts where the reference stops for good.
    idx = len(still) - int(np.argmin(still[::-1])) if not still.all() else 0
    if idx >= len(t) - 10:
        return {"hold_s": 0.0}
    p = pos[idx:, :, :2]
    std = np.sqrt(p.var(axis=0).sum(axis=1))
    names = [str(x) for x in d["names"]]
    out = {"hold_s": float(t[-1] - t[idx]),
           "hold_std_m": {n: float(s) for n, s in zip(names, std, strict=True)},
           "hold_std_max_m": float(std.max())}
    vel = d["velocities_mps"][idx:, :, :2]
    out["hold_speed_std_max_mps"] = float(np.sqrt(vel.var(axis=0).sum(axis=1)).max())
    out["landed"] = sum(1 for r in report.get("run", {}).get("vehicles", [])
                        if r.get("landed") == "on_ground" and not r.get("armed"))
    return out


def emulator_flight(src: Path, slots: list[Slot], spacing: float, out: Path,
                    hold_s: float, noise: str = "none",
                    px4_params: dict[str, str] | None = None) -> dict[str, Any]:
    """The same file through sim-bridge: one emulated vehicle per slot, same home, same
    personality, on free ports. PX4 vehicles boot with those of ``px4_params`` the emulator
    has (its gains, MPC_XY_*); the EKF2 ones are what ``noise: sitl`` stands for."""
    from gcs_formation.emulator import EmulatorProcess, free_tcp_base, free_udp_ports
    from sim_bridge.params import PX4_DEFAULTS

    known = {name for name, _, _ in PX4_DEFAULTS}
    emu_params = {k: float(v) for k, v in (px4_params or {}).items() if k in known}

    n = len(slots)
    udp, tcp = free_udp_ports(n), free_tcp_base(n)
    vehicles, urls = [], []
    for k, s in enumerate(slots):
        port = udp[k] if s.autopilot == "px4" else tcp + 10 * k
        # One emulator process serves the whole fleet: sysids must be distinct there, while
        # the kit numbers each autopilot's instances from 1.
        vehicles.append({"name": s.name, "sysid": k + 1, "autopilot": s.autopilot,
                         "link": "udp" if s.autopilot == "px4" else "tcp", "port": port,
                         "home": list(s.home)})
        if s.autopilot == "px4" and emu_params:
            vehicles[-1]["params"] = emu_params
        urls.append(f"udpin://127.0.0.1:{port}" if s.autopilot == "px4"
                    else f"tcp://127.0.0.1:{port}")
    fleet = {"autopilot": slots[0].autopilot, "model": "calibrated", "ready_after_s": 2.0,
             "noise": noise, "vehicles": vehicles}
    path = out / "emulator-flight.yaml"
    path.write_text(yaml.safe_dump(flight_yaml(src, slots, spacing, urls=urls,
                                               sysids=list(range(1, n + 1))),
                                   sort_keys=False))
    with EmulatorProcess(fleet, workdir=out):
        return fly(path, out, "emulator", hold_s)


def offline(flight_path: Path, autopilot: str, formation_time_s: float | None) -> dict[str, Any]:
    from gcs_formation.cli.demo import offline_report
    from gcs_formation.config import load_config

    return offline_report(load_config(flight_path), autopilot, formation_time_s)


ROWS = ("post_avoidance_error_mean_m", "hold_std_max_m", "hold_speed_std_max_mps",
        "min_separation_m", "collisions", "min_obstacle_clearance_m", "peak_speed_mps",
        "peak_accel_after_1s_mps2", "arrival_time_s", "landed")


def fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool | int):
        return str(int(v))
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def print_table(columns: list[tuple[str, dict[str, Any]]], n: int) -> None:
    width = max(len(r) for r in ROWS)
    print(f"| {'metric':<{width}} | " + " | ".join(f"{c:>12}" for c, _ in columns) + " |")
    print(f"|{'-' * (width + 2)}|" + "|".join("-" * 14 for _ in columns) + "|")
    for r in ROWS:
        vals = []
        for _, rep in columns:
            v = rep.get(r)
            if r == "landed" and v is not None:
                v = f"{v}/{n}"
            vals.append(f"{fmt(v):>12}")
        print(f"| {r:<{width}} | " + " | ".join(vals) + " |")
    names = sorted({k for _, rep in columns for k in (rep.get("hold_std_m") or {})})
    if names:
        print("\nhold-position std per vehicle (m):")
        print("| vehicle | " + " | ".join(c for c, _ in columns) + " |")
        for nm in names:
            print(f"| {nm} | " + " | ".join(fmt((rep.get("hold_std_m") or {}).get(nm))
                                            for _, rep in columns) + " |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("file", type=Path)
    p.add_argument("--autopilot", choices=("px4", "ardupilot", "mixed"), required=True)
    p.add_argument("--vehicles", type=int, default=None,
                   help="fly the first N vehicles of the file (default all)")
    p.add_argument("--px4", type=int, default=3, help="PX4 vehicles in a mixed fleet (3)")
    p.add_argument("--runs", type=int, default=1, help="SITL flights (default 1)")
    p.add_argument("--columns", default="sitl,emulator,offline")
    p.add_argument("--emulator-noise", choices=("none", "sitl"), default="none",
                   help="the emulator's estimate noise (sitl: each personality's SITL-like "
                        "estimator error; PX4 SIH's is large, docs/sitl.md)")
    p.add_argument("--hold", type=float, default=20.0,
                   help="hold at the target this long (s) before landing (default 20)")
    p.add_argument("--no-tlog", action="store_true",
                   help="fly without a .tlog (as the scale runs do; with one, the walk in C "
                        "also hands every kept frame to the log)")
    p.add_argument("--sitl-nice", type=int, default=-10,
                   help="nice level of the SITL processes (default -10: a real vehicle has its "
                        "own CPU; measured, PX4 SIH keeps real time on a saturated machine "
                        "anyway, docs/sitl.md)")
    p.add_argument("--px4-params", type=px4_params_arg, default=None, metavar="FILE|none",
                   help="PX4 parameters the SIH instances boot with (default "
                        "vehicles/px4-sih.params: EKF2 tuned to SIH's sensors; none: stock)")
    p.add_argument("--output", type=Path, default=Path("sitl-output"))
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    if a.px4_params is None:
        a.px4_params = px4_params_arg(str(PX4_PARAMS))

    src = a.file
    raw = yaml.safe_load(src.read_text(encoding="utf-8"))
    if a.vehicles is not None:
        raw["vehicles"] = raw["vehicles"][: a.vehicles]
        src = a.output / f"{src.stem}-{a.vehicles}.yaml"
        a.output.mkdir(parents=True, exist_ok=True)
        src.write_text(yaml.safe_dump(raw, sort_keys=False))
    names = [str(v["name"]) for v in raw["vehicles"]]
    slots, spacing = layout(names, a.autopilot, a.px4)
    kinds = {s.autopilot for s in slots}
    cols = [c.strip() for c in a.columns.split(",") if c.strip()]
    if "sitl" in cols and (why := sitl_missing(kinds)) is not None:
        print(f"sitl_flight: {why}", file=sys.stderr)
        return 2
    out = a.output / f"{Path(a.file).stem}-{a.autopilot}"
    out.mkdir(parents=True, exist_ok=True)
    flight_path = out / "sitl-flight.yaml"
    flight_path.write_text(yaml.safe_dump(flight_yaml(src, slots, spacing), sort_keys=False))
    who = ", ".join(f"{s.name}={s.autopilot}#{s.instance}" for s in slots)
    print(f"sitl_flight: {len(slots)} vehicles ({who}), homes {spacing:.2f} m apart; "
          f"outputs in {out}/", file=sys.stderr, flush=True)

    columns: list[tuple[str, dict[str, Any]]] = []
    if "sitl" in cols:
        for r in range(a.runs):
            label = f"sitl{r + 1}"
            with SitlFleet(slots, out, nice=a.sitl_nice, px4_params=a.px4_params) as fleet:
                fleet.wait_armable()
                columns.append((label, fly(flight_path, out, label, a.hold,
                                           tlog=not a.no_tlog)))
    if "emulator" in cols:
        columns.append(("emulator", emulator_flight(src, slots, spacing, out, a.hold,
                                                    a.emulator_noise, a.px4_params)))
    if "offline" in cols:
        t_f = next((c.get("run", {}).get("formation_time_s") for _, c in columns
                    if c.get("run", {}).get("formation_time_s")), None)
        columns.append(("offline", offline(flight_path, slots[0].autopilot, t_f)))
    print(f"\n{Path(a.file).name}, {a.autopilot}, {len(slots)} vehicles, "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {os.cpu_count()} cores")
    print_table(columns, len(slots))
    for label, rep in columns:
        if "error" in rep:
            print(f"{label}: {rep['error']}")
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        keys = (*ROWS, "hold_std_m", "exit_status", "error")
        a.json.write_text(json.dumps({c: {k: rep.get(k) for k in keys} for c, rep in columns},
                                     indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

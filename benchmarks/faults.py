"""The fault matrix: the paper demo (five vehicles, ``gcs-formation demo``'s flight, emulator)
flown under one fault per cell, for each autopilot personality; prints a table.

    python3 benchmarks/faults.py [--autopilot px4,ardupilot] [--cells clean,loss20,...]
                                 [--speedup 2] [--json OUT] [--output DIR]

Cells (``--cells``; default all): ``clean``; ``loss5`` / ``loss20`` (that share of frames
dropped each way, every vehicle); ``lat50`` / ``lat100`` (50 / 100 ms one way, ±10 / ±20 ms
jitter); ``loss20+lat100``; ``cut10`` / ``cut`` (one vehicle's link cut in the middle of the
avoidance, restored after 10 s / never); ``freeze3`` (its estimate frozen 3 s); ``jump2`` (its
reported position 2 m off from then on); ``gust`` (every vehicle in a steady 3 m/s wind from the
south gusting to 5 m/s: ``--gust-std`` 0.75 m/s rms per axis, the horizontal wind speed then
peaks at 5.2 m/s over 200 s, one gust field for the fleet); ``leave-mode`` (its autopilot
leaves OFFBOARD/GUIDED for its hold mode).

"The middle of the avoidance" and "one vehicle": the clean cell of each autopilot is flown
first; its closest approach of any vehicle to an obstacle gives the time (on the emulator's
clock, from the flight log's sample times) and the vehicle. Every figure of the table is from
the emulator's *true* states (its truth file) over the whole flight, take-off to landing, not
only the formation phase: a vehicle that left the formation still has a body. Columns:
collisions (pairs closer than ``limits.collision_distance_m`` at any time in the air or at
touchdown, i.e. while one of them is off the ground), min separation in the air (pairs with
one of them more than 0.3 m up; and the report's, formation phase, from telemetry), the
closest touchdown (pairs both below 0.3 m: a formation loses its vertical offsets on the
ground, which is why the station spreads its footprint before a planned landing),
min clearance (to the obstacle surfaces), post-avoidance error (the report's definition, over
the formation phase, from the true positions at each tick's own instant: a late sample is not
a formation error), which safety action fired and when (station time since the fault), the
faulty vehicle's own failsafe (from its true mode / speed: PX4 leaving OFFBOARD, ArduPilot
braking to a hover after GUID_TIMEOUT), and how many landed (disarmed on the ground at the end).

Flight-file additions over the demo's: ``safety.lost_link_failsafe: land`` (the station sets
each autopilot's GCS-loss failsafe to LAND before take-off, so a vehicle whose link never comes
back lands by itself) and ``station.stale_after_s: 0.4`` (docs/safety.md: out within 0.5 s).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import json
import math
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gcs_formation.cli.demo import demo_flight_yaml, truth_report  # noqa: E402
from gcs_formation.cli.fly import fly  # noqa: E402
from gcs_formation.config import load_config  # noqa: E402
from gcs_formation.emulator import (  # noqa: E402
    EmulatorProcess,
    fleet_for,
    free_tcp_base,
    free_udp_ports,
    station_urls,
)
from gcs_formation.station.mission import FlyOptions  # noqa: E402

CELLS = ("clean", "loss5", "loss20", "lat50", "lat100", "loss20+lat100", "cut10", "cut",
         "freeze3", "jump2", "gust", "leave-mode")
#: Cells whose fault hits one vehicle at the avoidance time.
TIMED = {"cut10", "cut", "freeze3", "jump2", "leave-mode"}
PX4_OFFBOARD = 6
#: After the mission ends, keep the emulator running this long (sim s) when a vehicle was
#: lost, so its own failsafe can land it.
LINGER_SIM_S = 30.0
#: Height (m above its home) above which a vehicle counts as in the air.
AIR_M = 0.3


def fleet_faults(cell: str, t_fault: float | None, gust_std: float) -> tuple[dict[str, Any],
                                                                           dict[str, Any]]:
    """(faults for every vehicle, faults for the chosen vehicle) of ``cell``."""
    every: dict[str, Any] = {}
    one: dict[str, Any] = {}
    if cell.startswith("loss"):
        p = 0.05 if cell.startswith("loss5") else 0.2
        every.update(loss_in=p, loss_out=p)
    if "lat" in cell:
        lat = 0.05 if cell.endswith("lat50") else 0.1
        every.update(latency_s=lat, jitter_s=lat / 5)
    if cell == "gust":
        every.update(wind_north_mps=3.0, gust_std_mps=gust_std)
    if cell in TIMED:
        assert t_fault is not None
        if cell == "cut10":
            one.update(cut_at_s=t_fault, restore_at_s=t_fault + 10.0)
        elif cell == "cut":
            one.update(cut_at_s=t_fault)
        elif cell == "freeze3":
            one.update(freeze_at_s=t_fault, freeze_for_s=3.0)
        elif cell == "jump2":
            one.update(jump_at_s=t_fault, jump_north_m=2.0)
        elif cell == "leave-mode":
            one.update(leave_mode_at_s=t_fault)
    return every, one


def flight_file(out: Path, autopilot: str, urls: list[str]) -> Path:
    src = ROOT / "vehicles" / "paper-five.yaml"
    raw = demo_flight_yaml(src, autopilot=autopilot, urls=urls)
    raw.setdefault("station", {})["stale_after_s"] = 0.4
    raw.setdefault("safety", {})["lost_link_failsafe"] = "land"
    path = out / "flight.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def fly_cell(autopilot: str, cell: str, *, speedup: float, out: Path, plan: dict[str, Any],
             gust_std: float) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    n = 5
    udp, tcp = free_udp_ports(n), free_tcp_base(n)
    urls = station_urls(n, autopilot=autopilot, udp_ports=udp, tcp_base=tcp)
    config = load_config(flight_file(out, autopilot, urls))
    every, one = fleet_faults(cell, plan.get("t_fault_sim_s"), gust_std)
    k = plan.get("vehicle_index", 0)
    fleet = fleet_for(list(config.names), config.starts_m, autopilot=autopilot,
                      home=(config.origin.lat_deg, config.origin.lon_deg, config.origin.alt_m),
                      udp_ports=udp, tcp_base=tcp, speedup=speedup, model="calibrated",
                      extra={"ready_after_s": 2.0, **({"faults": every} if every else {})},
                      vehicle_extra={k: {"faults": one}} if one else None)
    truth_path = out / "truth.npz"
    log = io.StringIO()
    t0 = time.monotonic()
    with EmulatorProcess(fleet, workdir=out, truth=truth_path) as emu:
        outcome = asyncio.run(fly(config, FlyOptions(hold_s=5.0, hold_on_loss_s=5.0),
                                  start_alt_m=5.0, speedup=speedup, live_table=False, out=log))
        st = outcome["station"]
        if any(m.state == "lost" for m in st.members):
            time.sleep(LINGER_SIM_S / speedup)
    wall = time.monotonic() - t0
    (out / "station.log").write_text(log.getvalue())
    (out / "emulator.log").write_text("\n".join(emu.lines))
    report = outcome.get("report", {})
    (out / "report.json").write_text(json.dumps(report, default=str, indent=1))
    return summarise(autopilot, cell, st, report, truth_path, plan, wall)


def station_minus_sim_s(st: Any) -> float:
    """Station time minus the emulator's sim time (median over the flight log's ticks)."""
    t = np.asarray(st.log.t, dtype=float)
    vt = st.log.vehicle_times_s()
    d = t[:, None] - vt
    return float(np.nanmedian(d))


def truth_arrays(path: Path, st: Any) -> dict[str, Any]:
    """Every vehicle's true track in the common ENU frame (scenario frame), on one time grid."""
    data = np.load(path)
    homes = {int(s): (float(a), float(b), float(c)) for s, a, b, c in zip(
        data["home_sysid"], data["home_lat_deg"], data["home_lon_deg"], data["home_alt_m"],
        strict=True)}
    tracks = []
    for v in st.config.vehicles:
        rows = data["sysid"] == v.sysid
        ned = np.stack([data["n_m"][rows], data["e_m"][rows], data["d_m"][rows]], axis=1)
        vel = np.stack([data["vn_mps"][rows], data["ve_mps"][rows], data["vd_mps"][rows]], 1)
        place = st.frame.place(homes[v.sysid])
        tracks.append((data["t_s"][rows], place.to_common(ned) - st.shift_m, -ned[:, 2],
                       np.linalg.norm(vel, axis=1), data["armed"][rows].astype(np.int64),
                       data["custom_mode"][rows].astype(np.int64)))
    m = min(len(tr[0]) for tr in tracks)
    return {"t": tracks[0][0][:m], "pos": np.stack([tr[1][:m] for tr in tracks], axis=1),
            "height": np.stack([tr[2][:m] for tr in tracks], axis=1),
            "speed": np.stack([tr[3][:m] for tr in tracks], axis=1),
            "armed": np.stack([tr[4][:m] for tr in tracks], axis=1),
            "mode": np.stack([tr[5][:m] for tr in tracks], axis=1)}


def whole_flight(tr: dict[str, Any], cfg: Any) -> dict[str, Any]:
    """Separation, collisions and clearance over the whole true record, take-off to landing.

    In the air: every pair with at least one vehicle above ``AIR_M``. At touchdown: pairs with
    both lower (and one not yet standing): the formation's vertical offsets vanish on the
    ground, so a formation landed where it is touches down closer than it flew (the paper's
    start slots are 0.25 m apart)."""
    pos = tr["pos"]
    n = pos.shape[1]
    i, j = np.triu_indices(n, 1)
    d = np.linalg.norm(pos[:, i] - pos[:, j], axis=2)      # (T, pairs)
    h = tr["height"]
    air = (h[:, i] > AIR_M) | (h[:, j] > AIR_M)
    # Touchdown: both low after both have flown (the start slots on the ground are not one).
    flown = np.maximum.accumulate(h > AIR_M, axis=0)
    low = ~air & ((h[:, i] > 0.05) | (h[:, j] > 0.05)) & flown[:, i] & flown[:, j]
    d_air = np.where(air, d, np.inf)
    d_low = np.where(low, d, np.inf)
    limit = cfg.limits.collision_distance_m
    # A touchdown closer than the limit is a collision like one in the air: rotors touch.
    coll = int(np.sum(((d_air < limit) | (d_low < limit)).any(axis=0)))
    centers = np.asarray(cfg.obstacles.centers_m, dtype=float).reshape(-1, 3)
    radii = np.asarray(cfg.obstacles.radii_m, dtype=float).reshape(-1)
    clear = np.inf
    if len(centers):
        dc = np.linalg.norm(pos[:, :, None, :] - centers[None, None], axis=3) - radii
        clear = float(np.where((h > AIR_M)[:, :, None], dc, np.inf).min())
    landed = int(np.sum((tr["armed"][-1] == 0) & (h[-1] < 0.2)))
    return {"collisions": coll, "min_separation_m": float(d_air.min()),
            "touchdown_collisions": int(np.sum((d_low < limit).any(axis=0))),
            "min_touchdown_separation_m": float(d_low.min()) if np.isfinite(d_low.min())
            else None,
            "min_obstacle_clearance_m": clear, "landed": landed}


def instant_error(st: Any, tr: dict[str, Any]) -> dict[str, Any]:
    """The report's metrics from the true states at each tick's own instant: station time
    mapped onto the emulator's clock through every sample (tick time − the loop's age of the
    sample, which includes the link latency it measured − the sample's time), so a slow link
    does not count as a formation error (``truth_report`` reads the truth at the samples'
    times: that includes the telemetry's delay)."""
    from gcs_formation.report import Trajectory, compute_metrics

    if not len(st.log):
        return {}
    t = np.asarray(st.log.t, dtype=float)
    c = float(np.nanmedian(t[:, None] - st.log.ages_s() - st.log.vehicle_times_s()))
    traj = st.log.trajectory()
    at = t - c
    pos = np.stack([np.stack([np.interp(at, tr["t"], tr["pos"][:, i, k]) for k in range(3)], 1)
                    for i in range(tr["pos"].shape[1])], axis=1)
    true = Trajectory(times_s=traj.times_s, positions_m=pos, leader_pos_m=traj.leader_pos_m,
                      velocities_mps=traj.velocities_mps, accels_mps2=traj.accels_mps2,
                      loop_closure=traj.loop_closure)
    cfg = st.config
    out = compute_metrics(
        true, offsets_m=cfg.offsets_m, target_m=cfg.leader_target_m,
        obstacle_centers_m=cfg.obstacles.centers_m, obstacle_radii_m=cfg.obstacles.radii_m,
        influence_m=cfg.gains.d_o, collision_distance_m=cfg.limits.collision_distance_m)
    out["clock_offset_s"] = c
    return out


def own_failsafe(tr: dict[str, Any], k: int, t_fault: float, autopilot: str) -> str:
    """What the faulty vehicle's autopilot did by itself after the fault (true mode, speed)."""
    t = tr["t"]
    after = t >= t_fault
    mode = tr["mode"][:, k]
    if autopilot == "px4":
        left = after & (((mode >> 16) & 0xFF) != PX4_OFFBOARD)
        if not left.any():
            return "stayed OFFBOARD"
        idx = int(np.argmax(left))
        main, sub = (int(mode[idx]) >> 16) & 0xFF, (int(mode[idx]) >> 24) & 0xFF
        name = {(4, 3): "AUTO.LOITER", (4, 6): "AUTO.LAND", (4, 5): "AUTO.RTL"}.get(
            (main, sub), f"main {main} sub {sub}")
        return f"{name} +{t[idx] - t_fault:.2f} s"
    guided = mode == 4
    left = after & ~guided
    out = []
    slow = after & (tr["speed"][:, k] < 0.05) & guided
    if slow.any():
        out.append(f"hover in GUIDED +{t[int(np.argmax(slow))] - t_fault:.2f} s")
    if left.any():
        idx = int(np.argmax(left))
        name = {5: "LOITER", 9: "LAND", 6: "RTL"}.get(int(mode[idx]), str(int(mode[idx])))
        out.append(f"{name} +{t[idx] - t_fault:.2f} s")
    return ", ".join(out) or "stayed GUIDED"


def summarise(autopilot: str, cell: str, st: Any, report: dict[str, Any], truth_path: Path,
              plan: dict[str, Any], wall_s: float) -> dict[str, Any]:
    cfg = st.config
    tr = truth_arrays(truth_path, st)
    whole = whole_flight(tr, cfg)
    formation = instant_error(st, tr)
    at_samples = truth_report(truth_path, st) or {}
    offset = station_minus_sim_s(st) if len(st.log) else math.nan
    t_fault = plan.get("t_fault_sim_s") if cell in TIMED else None
    k = plan.get("vehicle_index", 0)
    actions = []
    for e in report.get("link", {}).get("stale_events", []):
        actions.append({"kind": "stale", "vehicles": [e["vehicle"]], "t_s": e["t_s"]})
    for e in report.get("safety", {}).get("events", []):
        actions.append({"kind": e["kind"], "vehicles": e["vehicles"], "t_s": e["t_s"]})
    actions.sort(key=lambda a: a["t_s"])
    for a in actions:
        a["after_fault_s"] = (a["t_s"] - (t_fault + offset)) if t_fault is not None else None
    row = {
        "autopilot": autopilot, "fault": cell,
        "collisions": whole["collisions"], "min_separation_m": whole["min_separation_m"],
        "touchdown_collisions": whole["touchdown_collisions"],
        "min_touchdown_separation_m": whole["min_touchdown_separation_m"],
        "landed_apart_m": landed_apart_m(truth_path),
        "min_obstacle_clearance_m": whole["min_obstacle_clearance_m"],
        "post_avoidance_error_mean_m": formation.get("post_avoidance_error_mean_m"),
        "formation_min_separation_m": report.get("min_separation_m"),
        "telemetry_post_avoidance_error_mean_m": report.get("post_avoidance_error_mean_m"),
        "truth_at_samples_post_avoidance_error_mean_m": at_samples.get(
            "post_avoidance_error_mean_m"),
        "landed": whole["landed"], "vehicles": len(cfg.vehicles),
        "safety_actions": actions,
        "fault_vehicle": cfg.names[k] if t_fault is not None else None,
        "fault_sim_s": t_fault,
        "own_failsafe": (own_failsafe(tr, k, t_fault, autopilot)
                         if cell in ("cut10", "cut", "leave-mode") and t_fault is not None
                         else None),
        "completed": bool(report.get("run", {}).get("completed")),
        "overruns": report.get("link", {}).get("overruns"),
        "wall_s": wall_s,
    }
    if cell == "clean":
        row["plan"] = clean_plan(st, tr, offset)
    return row


def clean_plan(st: Any, tr: dict[str, Any], offset: float) -> dict[str, Any]:
    """The avoidance of the clean flight: the tick (as the vehicle's own sim time) and the
    vehicle of the largest deformation (distance from its slot) of the formation phase."""
    cfg = st.config
    traj = st.log.trajectory()
    slots = traj.leader_pos_m[:, None, :] + np.asarray(cfg.offsets_m)[None]
    err = np.linalg.norm(traj.positions_m - slots, axis=2)
    err[traj.times_s < 5.0] = 0.0    # the assembly's last centimetres are not an avoidance
    idx, k = np.unravel_index(int(np.argmax(err)), err.shape)
    vt = st.log.vehicle_times_s()
    return {"t_fault_sim_s": round(float(vt[idx, k]), 2), "vehicle_index": int(k),
            "deformation_m": float(err[idx, k]), "formation_time_s": float(traj.times_s[idx]),
            "formation_start_sim_s": float(vt[0, k])}


def fmt(v: Any, spec: str = ".3f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return format(v, spec)


def action_text(row: dict[str, Any]) -> str:
    acts = row["safety_actions"]
    if not acts:
        return "none"
    parts = []
    for a in acts[:3]:
        when = (f"+{a['after_fault_s']:.2f} s" if a.get("after_fault_s") is not None
                else f"t={a['t_s']:.1f} s")
        parts.append(f"{a['kind']} {','.join(a['vehicles'])} {when}")
    more = f" (+{len(acts) - 3})" if len(acts) > 3 else ""
    return "; ".join(parts) + more


def print_table(rows: list[dict[str, Any]], out: Any = sys.stdout) -> None:
    print("| autopilot | fault | collisions | min separation in the air / in formation (m) | "
          "closest touchdown / landed apart (m) | min clearance (m) | post-avoidance error (m) "
          "| safety action (since the fault) | vehicle's own failsafe | landed |", file=out)
    print("|---|---|---|---|---|---|---|---|---|---|", file=out)
    for r in rows:
        fv = f" ({r['fault_vehicle']})" if r.get("fault_vehicle") else ""
        print(f"| {r['autopilot']} | {r['fault']}{fv} | {r['collisions']} | "
              f"{fmt(r['min_separation_m'])} / {fmt(r.get('formation_min_separation_m'))} | "
              f"{fmt(r.get('min_touchdown_separation_m'))} / "
              f"{fmt(r.get('landed_apart_m'))} | {fmt(r['min_obstacle_clearance_m'])} | "
              f"{fmt(r['post_avoidance_error_mean_m'], '.4f')} | {action_text(r)} | "
              f"{r.get('own_failsafe') or '–'} | {r['landed']}/{r['vehicles']} |", file=out)


def landed_apart_m(truth_path: Path) -> float | None:
    """The closest two vehicles stand in plan view at the end of the truth record (east/north
    from each home, flat earth: the homes are metres apart); None without a record."""
    if not truth_path.is_file():
        return None
    data = np.load(truth_path)
    lat0, lon0 = float(data["home_lat_deg"][0]), float(data["home_lon_deg"][0])
    ends = []
    for sysid, lat, lon in zip(data["home_sysid"], data["home_lat_deg"], data["home_lon_deg"],
                               strict=True):
        rows = data["sysid"] == sysid
        home = np.array([np.radians(lon - lon0) * np.cos(np.radians(lat0)),
                         np.radians(lat - lat0)]) * 6_378_137.0
        ends.append(home + np.array([data["e_m"][rows][-1], data["n_m"][rows][-1]]))
    p = np.array(ends)
    i, j = np.triu_indices(len(p), 1)
    return float(np.linalg.norm(p[i] - p[j], axis=1).min()) if len(i) else None


def merge(files: list[str], out_json: str | None) -> int:
    """One table from several runs' JSON (``FILE`` or ``FILE:DIR``, DIR the run's --output,
    whose reports fill in the formation-phase separation an older run did not record); a cell
    flown again in a later file replaces the earlier one (the table says which were)."""
    rows: list[dict[str, Any]] = []
    order: dict[tuple[str, str], int] = {}
    for item in files:
        path, _, outdir = item.partition(":")
        for r in json.loads(Path(path).read_text()):
            if r.get("formation_min_separation_m") is None and outdir:
                rep = Path(outdir) / r["autopilot"] / r["fault"] / "report.json"
                if rep.is_file():
                    r["formation_min_separation_m"] = json.loads(rep.read_text()).get(
                        "min_separation_m")
            if outdir:
                # Older runs counted the start slots on the ground as a "touchdown": the
                # record's end says where the vehicles actually landed.
                apart = landed_apart_m(Path(outdir) / r["autopilot"] / r["fault"] / "truth.npz")
                if apart is not None:
                    r["landed_apart_m"] = apart
            key = (r["autopilot"], r["fault"])
            if key in order:          # a later file's cell replaces an earlier one's
                rows[order[key]] = r
            else:
                order[key] = len(rows)
                rows.append(r)
    print_table(rows)
    if out_json:
        Path(out_json).write_text(json.dumps(rows, indent=1, default=float))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--autopilot", default="px4,ardupilot",
                   help="comma-separated personalities (default px4,ardupilot)")
    p.add_argument("--cells", default=",".join(CELLS),
                   help=f"comma-separated cells (default all: {','.join(CELLS)})")
    p.add_argument("--speedup", type=float, default=2.0,
                   help="emulator and station speedup (default 2)")
    p.add_argument("--gust-std", type=float, default=0.75,
                   help="the gust cell's gust rms per horizontal axis, m/s (default 0.75: with "
                        "the 3 m/s wind, gusts to 5.2 m/s over 200 s)")
    p.add_argument("--at", metavar="T,K", default=None,
                   help="fault time (sim s) and vehicle index instead of the clean flight's "
                        "avoidance (then the clean cell is flown only if listed)")
    p.add_argument("--json", metavar="OUT", help="write the cells as a JSON list")
    p.add_argument("--output", metavar="DIR", default="fault-matrix",
                   help="per-cell outputs (reports, truth, logs; default ./fault-matrix)")
    p.add_argument("--merge", metavar="JSON", nargs="+", default=None,
                   help="print one table from earlier --json files (with --output: the "
                        "directory each was written under, to read the cells' reports)")
    args = p.parse_args(argv)
    if args.merge:
        return merge(args.merge, args.json)
    autopilots = [a.strip() for a in args.autopilot.split(",") if a.strip()]
    cells = [c.strip() for c in args.cells.split(",") if c.strip()]
    for a in autopilots:
        if a not in ("px4", "ardupilot"):
            p.error(f"--autopilot: unknown personality {a!r} (px4, ardupilot)")
    for c in cells:
        if c not in CELLS:
            p.error(f"--cells: unknown cell {c!r} (one of {', '.join(CELLS)})")
    if not (math.isfinite(args.speedup) and args.speedup > 0):
        p.error(f"--speedup: expected a positive number (got {args.speedup})")
    out = Path(args.output)
    rows: list[dict[str, Any]] = []
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    for ap in autopilots:
        plan: dict[str, Any] = {}
        todo = list(cells)
        if args.at:
            t_at, k_at = args.at.split(",")
            plan = {"t_fault_sim_s": float(t_at), "vehicle_index": int(k_at)}
        elif any(c in TIMED for c in todo) and "clean" not in todo:
            todo.insert(0, "clean")
        elif "clean" in todo:
            todo.remove("clean")
            todo.insert(0, "clean")
        for cell in todo:
            print(f"faults: {ap} {cell}: flying...", file=sys.stderr, flush=True)
            try:
                row = fly_cell(ap, cell, speedup=args.speedup, out=out / ap / cell, plan=plan,
                               gust_std=args.gust_std)
            except Exception as exc:  # one failed cell must not lose the others
                print(f"faults: {ap} {cell}: FAILED: {type(exc).__name__}: {exc}",
                      file=sys.stderr, flush=True)
                continue
            if cell == "clean" and not args.at:
                plan = row["plan"]
                print(f"faults: {ap}: avoidance at sim {plan['t_fault_sim_s']:.1f} s (formation "
                      f"t+{plan['formation_time_s']:.1f} s), vehicle {plan['vehicle_index']} "
                      f"{plan['deformation_m']:.2f} m off its slot", file=sys.stderr)
            if cell in cells:
                rows.append(row)
            print(f"faults: {ap} {cell}: {row['collisions']} collisions, separation "
                  f"{fmt(row['min_separation_m'])} m, error "
                  f"{fmt(row['post_avoidance_error_mean_m'], '.4f')} m, "
                  f"{action_text(row)}, landed {row['landed']}/{row['vehicles']} "
                  f"({row['wall_s']:.0f} s wall)", file=sys.stderr, flush=True)
    print(f"fault matrix, {started}, {platform.node()}, {platform.processor() or 'cpu'}, "
          f"Python {platform.python_version()}, speedup {args.speedup:g}")
    print_table(rows)
    if args.json:
        with contextlib.suppress(FileExistsError):
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Record real SITL vehicles' response to a setpoint profile (pymavlink, no station).

    python3 benchmarks/sitl_probe.py --autopilot px4|ardupilot
        [--profile hold|hold_pva|step|lissajous] [--form pos|pos_vel_accel|vel_accel|accel]
        [--vehicles N] [--seconds S] [--rate 50] [--drag-ff D] [--correct KP,KI]
        [--out CSV] [--json OUT]
        [--px4-params FILE|none] [--px4-param NAME=VALUE ...]

Starts ``--vehicles`` instances (default 1) with the kit (``../shared/sitl``), arms, takes off
(PX4 2.5 m, ArduPilot 5 m), switches to OFFBOARD / GUIDED, streams the profile to each as
SET_POSITION_TARGET_LOCAL_NED at ``--rate`` Hz in the chosen form, records every
LOCAL_POSITION_NED with the setpoint sent at that time, lands and stops the instances. Prints
per vehicle the tracking statistics (mean / p95 horizontal error, position std while holding,
best constant delay) and how fast its clock ran against the host's; then the CPU each SITL
process, the probe and the machine used over the measured window. This is how the autopilots'
own tracking, the floor under any formation error, is measured (docs/loop-design.md), and
(``--vehicles 5``) what the five-vehicle flight's load does to it (docs/sitl.md).

PX4 boots with ``vehicles/px4-sih.params`` (``--px4-params none``: stock SIH), each
``--px4-param`` on top. For PX4 it also reads the flight's ULog (pyulog, ``PYULOG_PATH``) and
prints SIH's ground truth over the same window: the true position std and how far the EKF's
position and velocity are from the truth (what the vehicle really does, not what it reports).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
from pymavlink import mavutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sitl_flight import PX4_PARAMS, SITL_DIR, SitlFleet, Slot, layout, px4_params_arg, sitl_missing

MASKS = {"pos": 0x0DF8, "pos_vel_accel": 0x0C00, "vel_accel": 0x0C07, "accel": 0x0C3F}


def profile(name: str, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pos, vel, acc) NED relative to the start point at time t."""
    z = np.zeros(3)
    if name in ("loiter", "hold", "hold_pva"):
        return z.copy(), z.copy(), z.copy()
    if name == "step":   # a smooth 3 m move north over 3 s (min-jerk), then hold
        T, D = 3.0, 3.0
        s = min(max(t / T, 0.0), 1.0)
        p = D * (10 * s**3 - 15 * s**4 + 6 * s**5)
        v = D / T * (30 * s**2 - 60 * s**3 + 30 * s**4) if t < T else 0.0
        a = D / T**2 * (60 * s - 180 * s**2 + 120 * s**3) if t < T else 0.0
        return np.array([p, 0, 0]), np.array([v, 0, 0]), np.array([a, 0, 0])
    # Lissajous: <= 2 m/s, <= 1 m/s^2 (amplitudes A, frequencies w: A w <= 2, A w^2 <= 1)
    ax, wx, ay, wy = 4.0, 0.45, 3.0, 0.3
    ramp = min(t / 5.0, 1.0)
    p = np.array([ax * math.sin(wx * t), ay * math.sin(wy * t), 0.0]) * ramp
    v = np.array([ax * wx * math.cos(wx * t), ay * wy * math.cos(wy * t), 0.0]) * ramp
    a = np.array([-ax * wx * wx * math.sin(wx * t), -ay * wy * wy * math.sin(wy * t), 0.0]) * ramp
    return p, v, a


class Vehicle:
    """One probed vehicle: its link, what was sent, what came back."""

    def __init__(self, slot: Slot, px4: bool):
        self.slot, self.px4 = slot, px4
        # The station spells links udpin://host:port; pymavlink udpin:host:port.
        self.m = mavutil.mavlink_connection(slot.url.replace("://", ":"), source_system=255,
                                            source_component=190)
        self.rows: list[list[float]] = []
        self.in_mode = False
        self.start = np.zeros(3)
        self.lp: Any = None

    def command(self, cmd: int, *p: float) -> None:
        args = (list(p) + [0.0] * 7)[:7]
        self.m.mav.command_long_send(self.slot.sysid, 1, cmd, 0, *args)

    def mode(self, name: str) -> None:
        if self.px4:
            main_mode = {"offboard": 6, "land": 4}[name]
            sub = {"offboard": 0, "land": 6}[name]
            self.command(176, 1, main_mode, sub)
        else:
            self.command(176, 1, {"offboard": 4, "land": 9}[name])

    def arm(self) -> bool:
        for _ in range(30):
            self.command(400, 1)
            ack = self.m.recv_match(type="COMMAND_ACK", blocking=True, timeout=1)
            if ack is not None and ack.command == 400 and ack.result == 0:
                return True
            time.sleep(1)
        return False

    def newest(self, kind: str = "LOCAL_POSITION_NED") -> Any:
        """Everything queued read; the newest ``kind`` (None if none came)."""
        last = None
        while (msg := self.m.recv_match(blocking=False)) is not None:
            if msg.get_type() == kind:
                last = msg
        return last


class CpuMeter:
    """CPU used by the SITL processes and by the whole machine between two snapshots."""

    def __init__(self, pids: dict[str, int]):
        self.pids = pids
        self.hz = os.sysconf("SC_CLK_TCK")

    @staticmethod
    def _proc_ticks(pid: int) -> int:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return 0
        return int(fields[11]) + int(fields[12])   # utime + stime

    def snapshot(self) -> tuple[float, dict[str, int], tuple[int, int], float]:
        cpu = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
        ticks = [int(x) for x in cpu]
        idle = ticks[3] + ticks[4]
        return (time.monotonic(), {n: self._proc_ticks(p) for n, p in self.pids.items()},
                (sum(ticks) - idle, sum(ticks)), sum(os.times()[:2]))

    def between(self, a: tuple, b: tuple) -> dict[str, Any]:
        wall = b[0] - a[0]
        per = {n: 100.0 * (b[1][n] - a[1][n]) / self.hz / wall for n in self.pids}
        busy, total = b[2][0] - a[2][0], b[2][1] - a[2][1]
        return {"wall_s": wall, "per_process_pct": per,
                "machine_busy_pct": 100.0 * busy / total * (os.cpu_count() or 1) if total else 0.0,
                "probe_pct": 100.0 * (b[3] - a[3]) / wall}


def sitl_pids(slots: list[Slot]) -> dict[str, int]:
    """The kit's pid files of the instances the fleet started (README: $SITL_RUN/<kind>/I<i>)."""
    run_dir = Path(os.environ.get("SITL_RUN", SITL_DIR / "run"))
    out = {}
    for s in slots:
        f = run_dir / s.autopilot / f"I{s.instance}" / ("px4.pid" if s.autopilot == "px4"
                                                         else "pid")
        with contextlib.suppress(OSError, ValueError):
            out[s.name] = int(f.read_text().strip())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), required=True)
    ap.add_argument("--profile", choices=("loiter", "hold", "hold_pva", "step", "lissajous"),
                    default="hold")
    ap.add_argument("--form", choices=tuple(MASKS), default=None)
    ap.add_argument("--vehicles", type=int, default=1,
                    help="fly N instances at once, each the same profile (default 1); each "
                         "is measured, so N=5 is the five-vehicle flight's load without the "
                         "station")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--drag-ff", type=float, default=0.0, metavar="D",
                    help="add D * velocity to the acceleration sent (1/s; PX4 SIH: 1)")
    ap.add_argument("--correct", default=None, metavar="KP,KI",
                    help="station-side horizontal correction on the measured position: the "
                         "position sent is the profile's + KP*(ref - meas) + KI*integral(ref - "
                         "meas) dt (1, 1/s; capped at 0.5 m); the statistics stay against "
                         "the profile")
    ap.add_argument("--nice", type=int, default=-10)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None, help="write the figures as JSON")
    ap.add_argument("--px4-params", type=px4_params_arg, default=None, metavar="FILE|none",
                    help="PX4 parameters to boot with (default vehicles/px4-sih.params)")
    ap.add_argument("--px4-param", action="append", default=[], metavar="NAME=VALUE",
                    help="one more PX4 parameter on top of --px4-params (repeatable)")
    a = ap.parse_args(argv)
    if a.vehicles < 1:
        ap.error(f"--vehicles: expected at least 1 (got {a.vehicles})")
    params = a.px4_params if a.px4_params is not None else px4_params_arg(str(PX4_PARAMS))
    for item in a.px4_param:
        name, eq, value = item.partition("=")
        if not eq or not name:
            ap.error(f"--px4-param: expected NAME=VALUE (got {item!r})")
        params[name.upper()] = value
    form = a.form or ("pos" if a.profile == "hold" else "pos_vel_accel")
    corr_p, corr_i = 0.0, 0.0
    if a.correct is not None:
        try:
            corr_p, corr_i = (float(x) for x in a.correct.split(","))
        except ValueError:
            ap.error(f"--correct: expected KP,KI (got {a.correct!r})")
        if not all(math.isfinite(k) and k >= 0 for k in (corr_p, corr_i)):
            ap.error(f"--correct: KP and KI must be finite and >= 0 (got {a.correct!r})")
    if (why := sitl_missing({a.autopilot})) is not None:
        print(f"sitl_probe: {why}", file=sys.stderr)
        return 2
    px4 = a.autopilot == "px4"
    slots, _ = layout([f"v{k}" for k in range(a.vehicles)], a.autopilot, 0)
    work = Path("/tmp/sitl-probe")
    work.mkdir(exist_ok=True)
    load_before = Path("/proc/loadavg").read_text().split()[:3]
    started = time.time()
    lead = 2.0 if px4 else 0.0   # PX4: 1.5 s of setpoints before OFFBOARD is accepted
    with SitlFleet(slots, work, nice=a.nice, px4_params=params if px4 else None) as fleet:
        meter = CpuMeter(sitl_pids(slots))
        vs = [Vehicle(s, px4) for s in slots]
        for v in vs:
            v.m.wait_heartbeat(timeout=60)
            if not px4:
                for msg_id in (32, 33, 30, 1):   # LOCAL_POSITION_NED, GLOBAL_POSITION_INT, ...
                    v.command(511, msg_id, 20000)
        fleet.wait_armable()
        goals = []
        for v in vs:
            if not px4:
                v.mode("offboard")   # ArduPilot takes off in GUIDED (and holds there by itself)
            if not v.arm():
                print(f"sitl_probe: {v.slot.name}: arming refused for 30 s", file=sys.stderr)
                return 1
            # The local height on the ground is not 0 when the EKF's height started off (GPS
            # height noise at boot): the climb is judged from there.
            ground = v.m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=5)
            v.command(22, 0, 0, 0, 0, float("nan"), float("nan"),
                      5.0 if not px4 else float("nan"))
            # Wait for the climb to end (PX4: MIS_TAKEOFF_ALT 2.5 m; ArduPilot: the 5 m asked).
            goals.append((-2.2 if px4 else -4.7) + (ground.z if ground is not None else 0.0))
        deadline = time.monotonic() + 40
        climbing = set(range(len(vs)))
        while climbing and time.monotonic() < deadline:
            for k in list(climbing):
                lp = vs[k].newest()
                if lp is not None:
                    vs[k].lp = lp
                    if lp.z < goals[k] and abs(lp.vz) < 0.1:
                        climbing.discard(k)
            time.sleep(0.05)
        if climbing:
            print("sitl_probe: the takeoff did not reach its altitude: "
                  + ", ".join(vs[k].slot.name for k in sorted(climbing)), file=sys.stderr)
            return 1
        time.sleep(3)
        for v in vs:
            lp = v.newest()
            v.lp = lp if lp is not None else v.lp
            v.start = np.array([v.lp.x, v.lp.y, v.lp.z])
        period = 1.0 / a.rate
        t0 = time.monotonic()
        next_t = t0
        loiter = a.profile == "loiter"   # the autopilot's own hold: no setpoints at all
        switched = not px4 or loiter
        for v in vs:
            v.in_mode = loiter
        sp = [(v.start, np.zeros(3), np.zeros(3)) for v in vs]
        integ = [np.zeros(2) for _ in vs]
        last_meas = [None for _ in vs]
        cpu_from = None
        checked = t0
        while time.monotonic() - t0 < a.seconds + lead:
            now = time.monotonic()
            if cpu_from is None and now - t0 >= lead + 5.0:   # the window the std is taken on
                cpu_from = meter.snapshot()
            if now >= next_t:
                t = max(0.0, now - t0 - lead)
                p, vel, acc = profile(a.profile, t)
                for k, v in enumerate(vs):
                    sp[k] = (v.start + p, vel, acc + a.drag_ff * vel)
                    send = sp[k][0].copy()
                    if (corr_p or corr_i) and last_meas[k] is not None and v.in_mode:
                        e = sp[k][0][:2] - last_meas[k]
                        integ[k] += e * period
                        c = corr_p * e + corr_i * integ[k]
                        c *= min(1.0, 0.5 / max(float(np.hypot(*c)), 1e-9))
                        send[:2] += c
                    if not loiter:
                        v.m.mav.set_position_target_local_ned_send(
                            0, v.slot.sysid, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED,
                            MASKS[form], *send, *sp[k][1], *sp[k][2], 0, 0)
                next_t += period
                if not switched and now - t0 > 1.5:
                    for v in vs:
                        v.mode("offboard")
                    switched = True
                if switched and now - checked >= 0.5:
                    checked = now
                    # Confirm from HEARTBEAT (the ack may not come); ask again twice a second.
                    want = (6 << 16) if px4 else 4
                    mask = 0xFF0000 if px4 else 0xFFFFFFFF
                    for v in vs:
                        if v.in_mode:
                            continue
                        hb = v.m.messages.get("HEARTBEAT")
                        v.in_mode = hb is not None and (hb.custom_mode & mask) == want
                        if not v.in_mode:
                            v.mode("offboard")
            for k, v in enumerate(vs):
                while (msg := v.m.recv_match(type="LOCAL_POSITION_NED",
                                             blocking=False)) is not None:
                    last_meas[k] = np.array([msg.x, msg.y])
                    if now - t0 > lead:
                        v.rows.append([time.monotonic() - t0, msg.x, msg.y, msg.z, msg.vx,
                                       msg.vy, msg.vz, *sp[k][0], *sp[k][1],
                                       msg.time_boot_ms * 1e-3])
            time.sleep(max(0.0, min(0.004, next_t - time.monotonic())))
        cpu = meter.between(cpu_from, meter.snapshot()) if cpu_from is not None else None
        for v in vs:
            v.mode("land")
        deadline = time.monotonic() + (40 if px4 else 3)
        landing = set(range(len(vs))) if px4 else set()
        while landing and time.monotonic() < deadline:   # PX4 closes its ULog at the disarm
            for k in list(landing):
                hb = vs[k].newest("HEARTBEAT")
                if hb is not None and not hb.base_mode & 128:
                    landing.discard(k)
            time.sleep(0.1)
    if not all(v.in_mode for v in vs):
        print("sitl_probe: never showed OFFBOARD/GUIDED in its HEARTBEAT: " + ", ".join(
            f"{v.slot.name} (last: {v.m.messages.get('HEARTBEAT')})"
            for v in vs if not v.in_mode), file=sys.stderr)
        return 1
    print(f"{a.autopilot} {a.profile} form={form} rate={a.rate:g} Hz drag_ff={a.drag_ff:g}, "
          f"{a.vehicles} vehicle(s), nice {a.nice}, load average before "
          f"{' '.join(load_before)}"
          + (f"; params {' '.join(f'{k}={v}' for k, v in params.items())}"
             if px4 and params else ""))
    result: dict[str, Any] = {"load_before": [float(x) for x in load_before], "vehicles": {}}
    for v in vs:
        r = np.array(v.rows)
        result["vehicles"][v.slot.name] = st = vehicle_stats(a.profile, r)
        if px4:
            st.update(truth_stats(started, r[st["settled"], 13].min(),
                                  r[st["settled"], 13].max(), v.slot.instance))
        del st["settled"]
        if a.out is not None:
            out = a.out if len(vs) == 1 else a.out.with_name(
                f"{a.out.stem}-{v.slot.name}{a.out.suffix}")
            with out.open("w", newline="") as f:
                w = csv.writer(f)
                w.writerow(["t_s", "x", "y", "z", "vx", "vy", "vz", "sp_x", "sp_y", "sp_z",
                            "sp_vx", "sp_vy", "sp_vz", "time_boot_s"])
                w.writerows(r.tolist())
    if cpu is not None:
        result["cpu"] = cpu
        per = cpu["per_process_pct"]
        print(f"CPU over the {cpu['wall_s']:.0f} s window: "
              + ", ".join(f"{n} {pct:.0f} %" for n, pct in per.items())
              + f" (of one core); probe {cpu['probe_pct']:.0f} %; machine "
              f"{cpu['machine_busy_pct']:.0f} % of {os.cpu_count()} x 100 %")
    if len(vs) > 1:
        worst = max(result["vehicles"].items(), key=lambda kv: kv[1]["hold_std_m"])
        print(f"worst hold std {worst[1]['hold_std_m']:.3f} m ({worst[0]}), mean "
              f"{np.mean([s['hold_std_m'] for s in result['vehicles'].values()]):.3f} m")
    if a.json is not None:
        a.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


def vehicle_stats(profile_name: str, r: np.ndarray) -> dict[str, Any]:
    """Tracking statistics of one vehicle's rows (the first 5 s left out: settling)."""
    err = np.linalg.norm(r[:, 1:3] - r[:, 7:9], axis=1)
    settled = r[:, 0] > r[0, 0] + 5.0
    rs = r[settled]
    # The vehicle's clock against the host's: < 1 when the simulation falls behind real time
    # (lockstep SIH slows its own clock when starved, README of the kit).
    # A fitted slope, not end points: telemetry delays vary most when the machine is loaded.
    rtf = np.polyfit(rs[:, 0], rs[:, 13], 1)[0]
    # The longest the vehicle's stream paused (wall clock): what starvation shows first.
    gap = float(np.diff(rs[:, 0]).max())
    st: dict[str, Any] = {
        "samples": len(r), "error_mean_m": float(err[settled].mean()),
        "error_p95_m": float(np.percentile(err[settled], 95)),
        "hold_std_m": float(np.sqrt(rs[:, 1:3].var(axis=0).sum())),
        "height_std_m": float(rs[:, 3].std()),
        "height_error_mean_m": float(np.abs(rs[:, 3] - rs[:, 9]).mean()),
        "speed_rms_mps": float(np.sqrt((rs[:, 4:6] ** 2).sum(axis=1).mean())),
        "sim_over_wall": float(rtf), "max_gap_s": gap, "settled": settled}
    print(f"[{len(r)} samples] horizontal error mean {st['error_mean_m']:.3f} m, p95 "
          f"{st['error_p95_m']:.3f} m; position std {st['hold_std_m']:.3f} m (height "
          f"{st['height_std_m']:.3f} m, mean |error| {st['height_error_mean_m']:.3f} m); "
          "speed rms "
          f"{st['speed_rms_mps']:.3f} m/s; vehicle clock / wall clock {rtf:.3f}, longest "
          f"telemetry gap {gap * 1e3:.0f} ms")
    if profile_name == "lissajous":
        best = (0.0, err[settled].mean())
        for lag in np.arange(0.02, 1.5, 0.02):
            ts = rs[:, 0]
            spx = np.interp(ts - lag, r[:, 0], r[:, 7])
            spy = np.interp(ts - lag, r[:, 0], r[:, 8])
            e = np.hypot(rs[:, 1] - spx, rs[:, 2] - spy).mean()
            if e < best[1]:
                best = (float(lag), float(e))
        print(f"best constant delay {best[0]:.2f} s leaves {best[1]:.3f} m")
        st["best_delay_s"], st["best_delay_error_m"] = best
    return st


def truth_stats(started: float, t_from: float, t_to: float, instance: int = 0
                ) -> dict[str, Any]:
    """SIH's ground truth against the EKF over [t_from, t_to] (s since boot), from the ULog."""
    from sitl_record import newest_ulog, quat_to_euler, read_ulog

    ulog = newest_ulog(started, instance)
    if ulog is None:
        print("sitl_probe: no ULog from this flight: no ground truth", file=sys.stderr)
        return {}
    u = read_ulog(ulog)
    est, tru = u["vehicle_local_position"], u["vehicle_local_position_groundtruth"]
    w = (tru[:, 0] >= t_from) & (tru[:, 0] <= t_to)
    tt = tru[w]
    e = np.column_stack([np.interp(tt[:, 0], est[:, 0], est[:, k]) for k in range(1, 7)])
    # The EKF's origin is not SIH's: compare positions after removing the mean offset.
    dp = e[:, 0:2] - tt[:, 1:3]
    dp -= dp.mean(axis=0)
    dv = e[:, 3:5] - tt[:, 4:6]
    out = {"truth_std_m": float(np.sqrt(tt[:, 1:3].var(axis=0).sum())),
           "truth_speed_rms_mps": float(np.sqrt((tt[:, 4:6] ** 2).sum(axis=1).mean())),
           "ekf_truth_pos_m": float(np.sqrt((dp ** 2).sum(axis=1).mean())),
           "ekf_truth_vel_mps": float(np.sqrt((dv ** 2).sum(axis=1).mean()))}
    print(f"ground truth ({ulog.name}, {w.sum()} samples): position std "
          f"{out['truth_std_m']:.3f} m, speed rms {out['truth_speed_rms_mps']:.3f} m/s; "
          f"EKF - truth: position {out['ekf_truth_pos_m']:.3f} m rms (offset removed), "
          f"velocity {out['ekf_truth_vel_mps']:.3f} m/s rms")
    att, att_t = u["vehicle_attitude"], u["vehicle_attitude_groundtruth"]
    wa = (att[:, 0] >= t_from) & (att[:, 0] <= t_to)
    est_e = quat_to_euler(att[wa, 1:5])
    tru_e = quat_to_euler(att_t[:, 1:5])
    tru_e = np.column_stack([np.interp(att[wa, 0], att_t[:, 0], np.unwrap(tru_e[:, k]))
                             for k in range(3)])
    de = np.degrees((est_e - tru_e + np.pi) % (2 * np.pi) - np.pi)
    print("EKF - truth attitude (deg, mean +- std): " + ", ".join(
        f"{n} {m:+.2f} +- {sd:.2f}" for n, m, sd in zip(("roll", "pitch", "yaw"),
                                                       de.mean(axis=0), de.std(axis=0),
                                                       strict=True)))
    return out


if __name__ == "__main__":
    sys.exit(main())

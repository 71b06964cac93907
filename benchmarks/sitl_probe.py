"""Record one real SITL vehicle's response to a setpoint profile (pymavlink, no station).

    python3 benchmarks/sitl_probe.py --autopilot px4|ardupilot
        [--profile hold|hold_pva|step|lissajous] [--form pos|pos_vel_accel|vel_accel|accel]
        [--seconds S] [--rate 50] [--drag-ff D] [--out CSV]
        [--px4-params FILE|none] [--px4-param NAME=VALUE ...]

Starts one instance with the kit (``../shared/sitl``), arms, takes off to 5 m, switches to
OFFBOARD / GUIDED, streams the profile as SET_POSITION_TARGET_LOCAL_NED at ``--rate`` Hz in the
chosen form, records every LOCAL_POSITION_NED with the setpoint sent at that time, lands and
stops the instance. Prints the tracking statistics (mean / p95 horizontal error, position std
while holding, best constant delay). This is how the autopilots' own tracking, the floor under
any formation error, is measured (docs/loop-design.md).

PX4 boots with ``vehicles/px4-sih.params`` (``--px4-params none``: stock SIH), each
``--px4-param`` on top. For PX4 it also reads the flight's ULog (pyulog, ``PYULOG_PATH``) and
prints SIH's ground truth over the same window: the true position std and how far the EKF's
position and velocity are from the truth (what the vehicle really does, not what it reports).
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
from pymavlink import mavutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sitl_flight import CMAC, PX4_HOME, PX4_PARAMS, SitlFleet, Slot, px4_params_arg, sitl_missing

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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), required=True)
    ap.add_argument("--profile", choices=("loiter", "hold", "hold_pva", "step", "lissajous"),
                    default="hold")
    ap.add_argument("--form", choices=tuple(MASKS), default=None)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--drag-ff", type=float, default=0.0, metavar="D",
                    help="add D * velocity to the acceleration sent (1/s; PX4 SIH: 1)")
    ap.add_argument("--nice", type=int, default=-10)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--px4-params", type=px4_params_arg, default=None, metavar="FILE|none",
                    help="PX4 parameters to boot with (default vehicles/px4-sih.params)")
    ap.add_argument("--px4-param", action="append", default=[], metavar="NAME=VALUE",
                    help="one more PX4 parameter on top of --px4-params (repeatable)")
    a = ap.parse_args(argv)
    params = a.px4_params if a.px4_params is not None else px4_params_arg(str(PX4_PARAMS))
    for item in a.px4_param:
        name, eq, value = item.partition("=")
        if not eq or not name:
            ap.error(f"--px4-param: expected NAME=VALUE (got {item!r})")
        params[name.upper()] = value
    form = a.form or ("pos" if a.profile == "hold" else "pos_vel_accel")
    if (why := sitl_missing({a.autopilot})) is not None:
        print(f"sitl_probe: {why}", file=sys.stderr)
        return 2
    px4 = a.autopilot == "px4"
    home = PX4_HOME if px4 else CMAC
    url = "udpin:0.0.0.0:14540" if px4 else "tcp:127.0.0.1:5760"
    slot = Slot("probe", a.autopilot, 0, url, 1, home)
    work = Path("/tmp/sitl-probe")
    work.mkdir(exist_ok=True)
    rows: list[list[float]] = []
    started = time.time()
    with SitlFleet([slot], work, nice=a.nice, px4_params=params if px4 else None) as fleet:
        m = mavutil.mavlink_connection(url, source_system=255, source_component=190)
        m.wait_heartbeat(timeout=60)
        if not px4:
            for msg_id in (32, 33, 30, 1):   # LOCAL_POSITION_NED, GLOBAL_POSITION_INT, ...
                m.mav.command_long_send(1, 1, 511, 0, msg_id, 20000, 0, 0, 0, 0, 0)
        fleet.wait_armable()

        def mode(name: str) -> None:
            if px4:
                main_mode = {"offboard": 6, "land": 4}[name]
                sub = {"offboard": 0, "land": 6}[name]
                m.mav.command_long_send(1, 1, 176, 0, 1, main_mode, sub, 0, 0, 0, 0)
            else:
                m.mav.command_long_send(1, 1, 176, 0, 1, {"offboard": 4, "land": 9}[name],
                                        0, 0, 0, 0, 0)
        if not px4:
            mode("offboard")   # ArduPilot takes off in GUIDED (and holds there by itself)
        for _ in range(30):
            m.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=1)
            if ack is not None and ack.command == 400 and ack.result == 0:
                break
            time.sleep(1)
        # The local height on the ground is not 0 when the EKF's height started off (GPS
        # height noise at boot): the climb is judged from there.
        ground = m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=5)
        m.mav.command_long_send(1, 1, 22, 0, 0, 0, 0, 0, float("nan"), float("nan"),
                                5.0 if not px4 else float("nan"))
        # Wait for the climb to end (PX4: MIS_TAKEOFF_ALT 2.5 m; ArduPilot: the 5 m asked).
        goal = (-2.2 if px4 else -4.7) + (ground.z if ground is not None else 0.0)
        deadline = time.monotonic() + 40
        lp = None
        while time.monotonic() < deadline:
            lp = m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1)
            if lp is not None and lp.z < goal and abs(lp.vz) < 0.1:
                break
        else:
            print("sitl_probe: the takeoff did not reach its altitude", file=sys.stderr)
            return 1
        time.sleep(3)
        # pymavlink queues what came meanwhile: read up to now, keep the newest position.
        while (msg := m.recv_match(type="LOCAL_POSITION_NED", blocking=False)) is not None:
            lp = msg
        start = np.array([lp.x, lp.y, lp.z])
        period = 1.0 / a.rate
        t0 = time.monotonic()
        next_t = t0
        loiter = a.profile == "loiter"   # the autopilot's own hold: no setpoints at all
        switched = not px4 or loiter
        in_mode = loiter
        sp = (start, np.zeros(3), np.zeros(3))
        while time.monotonic() - t0 < a.seconds + (2.0 if px4 else 0.0):
            now = time.monotonic()
            if now >= next_t:
                t = max(0.0, now - t0 - (2.0 if px4 else 0.0))
                p, v, acc = profile(a.profile, t)
                sp = (start + p, v, acc + a.drag_ff * v)
                if not loiter:
                    m.mav.set_position_target_local_ned_send(
                        0, 1, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, MASKS[form],
                        *sp[0], *sp[1], *sp[2], 0, 0)
                next_t += period
                if not switched and now - t0 > 1.5:
                    mode("offboard")
                    switched = True
                if switched and not in_mode and int(now * 2) != int((now - period) * 2):
                    # Confirm from HEARTBEAT (the ack may not come); ask again twice a second.
                    hb = m.messages.get("HEARTBEAT")
                    want = (6 << 16) if px4 else 4
                    mask = 0xFF0000 if px4 else 0xFFFFFFFF
                    in_mode = hb is not None and (hb.custom_mode & mask) == want
                    if not in_mode:
                        mode("offboard")
            msg = m.recv_match(type="LOCAL_POSITION_NED", blocking=True,
                               timeout=max(0.0, next_t - time.monotonic()))
            if msg is not None and now - t0 > (2.0 if px4 else 0.0):
                rows.append([now - t0, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz,
                             *sp[0], *sp[1], msg.time_boot_ms * 1e-3])
        mode("land")
        deadline = time.monotonic() + (40 if px4 else 3)
        while time.monotonic() < deadline:   # PX4 closes its ULog at the disarm
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
            if px4 and hb is not None and not hb.base_mode & 128:
                break
    if not in_mode:
        hb = m.messages.get("HEARTBEAT")
        print("sitl_probe: the vehicle never showed OFFBOARD/GUIDED in its HEARTBEAT (last: "
              f"{hb})", file=sys.stderr)
        return 1
    r = np.array(rows)
    if a.out is not None:
        with a.out.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t_s", "x", "y", "z", "vx", "vy", "vz", "sp_x", "sp_y", "sp_z",
                        "sp_vx", "sp_vy", "sp_vz", "time_boot_s"])
            w.writerows(r.tolist())
    err = np.linalg.norm(r[:, 1:3] - r[:, 7:9], axis=1)
    settled = r[:, 0] > r[0, 0] + 5.0
    print(f"{a.autopilot} {a.profile} form={form} rate={a.rate:g} Hz drag_ff={a.drag_ff:g}, "
          f"{len(r)} samples" + (f"; params {' '.join(f'{k}={v}' for k, v in params.items())}"
                                 if px4 and params else ""))
    print(f"horizontal error mean {err[settled].mean():.3f} m, p95 "
          f"{np.percentile(err[settled], 95):.3f} m; position std "
          f"{np.sqrt(r[settled, 1:3].var(axis=0).sum()):.3f} m; speed rms "
          f"{np.sqrt((r[settled, 4:6] ** 2).sum(axis=1).mean()):.3f} m/s")
    if a.profile == "lissajous":
        best = (0.0, err[settled].mean())
        for lag in np.arange(0.02, 1.5, 0.02):
            ts = r[settled, 0]
            spx = np.interp(ts - lag, r[:, 0], r[:, 7])
            spy = np.interp(ts - lag, r[:, 0], r[:, 8])
            e = np.hypot(r[settled, 1] - spx, r[settled, 2] - spy).mean()
            if e < best[1]:
                best = (float(lag), float(e))
        print(f"best constant delay {best[0]:.2f} s leaves {best[1]:.3f} m")
    if px4:
        truth_stats(started, r[settled, 13].min(), r[settled, 13].max())
    return 0


def truth_stats(started: float, t_from: float, t_to: float) -> None:
    """SIH's ground truth against the EKF over [t_from, t_to] (s since boot), from the ULog."""
    from sitl_record import newest_ulog, quat_to_euler, read_ulog

    ulog = newest_ulog(started)
    if ulog is None:
        print("sitl_probe: no ULog from this flight: no ground truth", file=sys.stderr)
        return
    u = read_ulog(ulog)
    est, tru = u["vehicle_local_position"], u["vehicle_local_position_groundtruth"]
    w = (tru[:, 0] >= t_from) & (tru[:, 0] <= t_to)
    tt = tru[w]
    e = np.column_stack([np.interp(tt[:, 0], est[:, 0], est[:, k]) for k in range(1, 7)])
    # The EKF's origin is not SIH's: compare positions after removing the mean offset.
    dp = e[:, 0:2] - tt[:, 1:3]
    dp -= dp.mean(axis=0)
    dv = e[:, 3:5] - tt[:, 4:6]
    print(f"ground truth ({ulog.name}, {w.sum()} samples): position std "
          f"{np.sqrt(tt[:, 1:3].var(axis=0).sum()):.3f} m, speed rms "
          f"{np.sqrt((tt[:, 4:6] ** 2).sum(axis=1).mean()):.3f} m/s; EKF - truth: position "
          f"{np.sqrt((dp ** 2).sum(axis=1).mean()):.3f} m rms (offset removed), velocity "
          f"{np.sqrt((dv ** 2).sum(axis=1).mean()):.3f} m/s rms")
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


if __name__ == "__main__":
    sys.exit(main())

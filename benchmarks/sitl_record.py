"""Record one real SITL vehicle's step responses to every setpoint form the station sends.

    python3 benchmarks/sitl_record.py --autopilot px4|ardupilot
        [--programme steps|vertical|fast-vertical] [--forms pos_vel_accel,vel_accel,accel]
        [--out NPZ] [--raw NPZ] [--rate 50]

Starts one instance with the kit (``../shared/sitl``), takes off, switches to OFFBOARD /
GUIDED and streams, with pymavlink at ``--rate`` Hz, the step programme of each form in turn
(``sitl_programmes.py``: by default position + velocity + acceleration steps, ramps and jumps
of a few metres (mask 3072); velocity steps of 1-3 m/s and velocity ramps with their
acceleration (3079); acceleration pulses of 1-2 m/s^2 with the vehicle stopped after (3135,
then a velocity-zero hold); ``--programme vertical``: climbs and descents alone and during
horizontal legs in the same three forms; ``fast-vertical``: past ArduCopter's speed limits),
then lands and stops the instance (also on failure). It records every setpoint sent
(host time, mask, position, velocity, acceleration, segment) and every LOCAL_POSITION_NED
received (host time, the vehicle's ``time_boot_ms``, position, velocity). For PX4 SIH it also
reads the flight's ULog (pyulog, ``PYULOG_PATH`` if it is not importable) for SIH's ground
truth (``vehicle_local_position_groundtruth``, ``vehicle_attitude_groundtruth``) and the EKF's
own estimate and attitude, because PX4 flies on an estimate that wanders ~0.4 m.

Clocks: the vehicle's samples are put on the host clock by ``host ≈ a + b * boot`` fitted to
the receive times and shifted onto their lower envelope (the fastest delivery), so a setpoint
and the response it caused share one time axis.

``--out`` (default ``tests/data/sitl-<autopilot>-<programme>.npz``) keeps what the replay needs,
float32, the vehicle's samples resampled at 25 Hz; ``--raw`` keeps everything as received.
Exits 2 with the reason when the SITL builds are absent.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
from pymavlink import mavutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sitl_flight import (
    CMAC,
    PX4_HOME,
    PX4_PARAMS,
    REPO,
    SITL_DIR,
    SitlFleet,
    Slot,
    px4_params_arg,
    sitl_missing,
)
from sitl_programmes import (  # noqa: F401  (re-exported: the programmes were defined here)
    FAST_VERTICAL,
    FORMS,
    MASK,
    PROGRAMME_SETS,
    PROGRAMMES,
    TAKEOFF_M,
    VERTICAL,
    Z3,
    Segment,
    hold_pva,
    programme,
)


class Link:
    """One pymavlink connection with the few commands the recorder needs."""

    def __init__(self, url: str, px4: bool) -> None:
        self.px4 = px4
        self.m = mavutil.mavlink_connection(url, source_system=255, source_component=190)

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(1, 1, cmd, 0, *p)

    def mode(self, name: str) -> None:
        if self.px4:
            main_mode, sub = {"offboard": (6, 0), "land": (4, 6)}[name]
            self.command(176, 1, main_mode, sub)
        else:
            self.command(176, 1, {"offboard": 4, "land": 9}[name])

    def in_mode(self) -> bool:
        hb = self.m.messages.get("HEARTBEAT")
        if hb is None:
            return False
        if self.px4:
            return (hb.custom_mode >> 16) & 0xFF == 6
        return hb.custom_mode == 4

    def send(self, mask: int, p: np.ndarray, v: np.ndarray, a: np.ndarray) -> None:
        self.m.mav.set_position_target_local_ned_send(
            0, 1, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, mask, *p, *v, *a, 0, 0)


def take_off(link: Link, fleet: SitlFleet) -> object:
    """Arm, take off to TAKEOFF_M, wait until the climb has stopped; the last position."""
    m = link.m
    m.wait_heartbeat(timeout=60)
    for msg_id in (32, 30):   # LOCAL_POSITION_NED, ATTITUDE at 50 Hz (both autopilots)
        link.command(511, msg_id, 20000)
    fleet.wait_armable()
    if not link.px4:
        link.mode("offboard")   # ArduPilot takes off in GUIDED
    for _ in range(40):
        link.command(400, 1)
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=1)
        if ack is not None and ack.command == 400 and ack.result == 0:
            break
        time.sleep(1)
    else:
        raise RuntimeError("arming was refused for 40 s")
    nan = float("nan")
    link.command(22, 0, 0, 0, nan, nan, nan, nan if link.px4 else TAKEOFF_M)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        lp = m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1)
        if lp is not None and lp.z < -(TAKEOFF_M - 0.5) and abs(lp.vz) < 0.1:
            break
    else:
        raise RuntimeError("the takeoff did not reach its altitude in 60 s")
    time.sleep(3)
    while (msg := m.recv_match(type="LOCAL_POSITION_NED", blocking=False)) is not None:
        lp = msg
    return lp


def fly(link: Link, forms: list[str], rate_hz: float,
        programmes: dict[str, list[Segment]] = PROGRAMMES) -> dict[str, np.ndarray]:
    """Stream the programmes; returns the raw arrays (host time from the programme start)."""
    m = link.m
    plan = programme(forms, programmes)
    lp = m.messages["LOCAL_POSITION_NED"]
    anchor = np.array([lp.x, lp.y, lp.z])
    sp_rows: list[list[float]] = []
    tel_rows: list[list[float]] = []
    period = 1.0 / rate_hz
    t0 = time.monotonic()
    # Pre-roll: a hold streamed before and while switching (PX4 refuses OFFBOARD otherwise).
    preroll_end = None
    seg_i, seg_t0, form_prev = -1, 0.0, None
    next_t = t0
    last_ask = last_hb = 0.0
    while True:
        now = time.monotonic()
        if now - last_hb >= 1.0:   # a ground station's HEARTBEAT (type GCS), 1 Hz
            m.mav.heartbeat_send(6, 8, 0, 0, 4)
            last_hb = now
        if now >= next_t:
            t = now - t0
            if preroll_end is None:
                spf, p, v, a = hold_pva(Z3)(0.0)
                if link.in_mode() and t > 2.0:
                    preroll_end = t
                    seg_i, seg_t0 = 0, t
                elif now - last_ask > 0.5 and t > 1.0:
                    link.mode("offboard")
                    last_ask = now
                if t > 15.0:
                    raise RuntimeError("the vehicle never showed OFFBOARD/GUIDED in its "
                                       f"HEARTBEAT (last: {m.messages.get('HEARTBEAT')})")
            if preroll_end is not None:
                while seg_i < len(plan) and t - seg_t0 >= plan[seg_i][1].duration_s:
                    seg_t0 += plan[seg_i][1].duration_s
                    seg_i += 1
                if seg_i >= len(plan):
                    break
                form, seg = plan[seg_i]
                if form != form_prev:   # each form starts where the vehicle is
                    lp = m.messages["LOCAL_POSITION_NED"]
                    anchor = np.array([lp.x, lp.y, lp.z])
                    form_prev = form
                spf, p, v, a = seg.at(t - seg_t0)
                if not link.in_mode():
                    raise RuntimeError(f"the vehicle left OFFBOARD/GUIDED in {seg.name}")
            pos = anchor + np.asarray(p, dtype=float)
            link.send(MASK[spf], pos, np.asarray(v, float), np.asarray(a, float))
            sp_rows.append([t, MASK[spf], *pos, *v, *a, seg_i])
            next_t += period
            if next_t < time.monotonic():   # never burst to catch up: skip missed ticks
                next_t = time.monotonic() + period
        msg = m.recv_match(type=["LOCAL_POSITION_NED", "HEARTBEAT"], blocking=True,
                           timeout=max(0.0, next_t - time.monotonic()))
        if msg is not None and msg.get_type() == "LOCAL_POSITION_NED":
            tel_rows.append([time.monotonic() - t0, msg.time_boot_ms * 1e-3, msg.x, msg.y,
                             msg.z, msg.vx, msg.vy, msg.vz])
    sp = np.array(sp_rows)
    tel = np.array(tel_rows)
    names = [f"{f}:{s.name}" for f, s in plan]
    return {"sp": sp, "tel": tel, "segments": np.array(names), "preroll_end_s": preroll_end}


def clock_knots(tel: np.ndarray, window_s: float = 1.0) -> np.ndarray:
    """(k, 2) knots (vehicle time, host - vehicle) of the lower envelope of the receive times:
    the fastest delivery in each ``window_s`` of vehicle time, about a line fitted to them all.
    SITL's clock does not run at exactly the host's rate (PX4 SIH ran 1.4 % slow, unevenly),
    so one line is not enough."""
    host, boot = tel[:, 0], tel[:, 1]
    b, a = np.polyfit(boot, host, 1)
    resid = host - (a + b * boot)
    edges = np.arange(boot[0], boot[-1] + window_s, window_s)
    knots = []
    for lo, hi in itertools.pairwise(edges):
        sel = (boot >= lo) & (boot < hi)
        if sel.any():
            mid = 0.5 * (lo + hi)
            knots.append((mid, a + (b - 1.0) * mid + float(np.min(resid[sel]))))
    return np.array(knots)


def host_to_vehicle(host: np.ndarray, knots: np.ndarray) -> np.ndarray:
    """The vehicle's clock at host time ``host`` (fixed point of boot = host - offset(boot))."""
    boot = host - np.median(knots[:, 1])
    for _ in range(4):
        boot = host - np.interp(boot, knots[:, 0], knots[:, 1])
    return boot


def read_ulog(path: Path) -> dict[str, np.ndarray]:
    """PX4's estimate and SIH's ground truth from a ULog, times in s since boot."""
    extra = os.environ.get("PYULOG_PATH")
    if extra:
        sys.path.insert(0, extra)
    from pyulog import ULog  # PX4 tooling, not a dependency of the project

    topics = ["vehicle_local_position", "vehicle_local_position_groundtruth",
              "vehicle_attitude", "vehicle_attitude_groundtruth"]
    u = ULog(str(path), topics)
    out = {}
    for d in u.data_list:
        if d.multi_id != 0:
            continue
        t = d.data["timestamp"] * 1e-6
        if d.name.startswith("vehicle_local_position"):
            cols = [d.data[k] for k in ("x", "y", "z", "vx", "vy", "vz")]
        else:
            cols = [d.data[f"q[{i}]"] for i in range(4)]
        out[d.name] = np.column_stack([t, *cols])
    missing = [t for t in topics if t not in out]
    if missing:
        raise RuntimeError(f"{path}: no {', '.join(missing)} in the ULog")
    return out


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """(n, 4) w, x, y, z -> (n, 3) roll, pitch, yaw (ZYX), rad."""
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.column_stack([roll, pitch, yaw])


def resample(t_new: np.ndarray, t: np.ndarray, x: np.ndarray, angles: bool = False
             ) -> np.ndarray:
    if angles:
        x = np.unwrap(x, axis=0)
    out = np.column_stack([np.interp(t_new, t, x[:, k]) for k in range(x.shape[1])])
    return np.angle(np.exp(1j * out)) if angles else out


def export(raw: dict, rate_hz: float = 25.0) -> dict[str, np.ndarray]:
    """What the replay needs, float32, on the vehicle's clock (s from the programme's first
    setpoint): the setpoints as sent (at their arrival time on the vehicle's clock), the
    LOCAL_POSITION_NED samples resampled at ``rate_hz``, and for PX4 SIH's ground truth and
    the horizontal acceleration error of the EKF's attitude (true minus estimated tilt)."""
    from sim_bridge.fit import tilt_accel

    sp = raw["sp"][raw["sp"][:, -1] >= 0]
    tel = raw["tel"]
    knots = clock_knots(tel)
    t_sp = host_to_vehicle(sp[:, 0], knots)
    t0 = t_sp[0]
    grid = np.arange(t0, t_sp[-1], 1.0 / rate_hz)
    boot = tel[:, 1]
    out = {
        "sp_t_s": (t_sp - t0).astype(np.float32),
        "sp_mask": sp[:, 1].astype(np.int16),
        "sp_pos_ned_m": sp[:, 2:5].astype(np.float32),
        "sp_vel_ned_mps": sp[:, 5:8].astype(np.float32),
        "sp_acc_ned_mps2": sp[:, 8:11].astype(np.float32),
        "sp_segment": sp[:, 11].astype(np.int16),
        "segments": np.asarray(raw["segments"]),
        "t_s": (grid - t0).astype(np.float32),
        "pos_ned_m": resample(grid, boot, tel[:, 2:5]).astype(np.float32),
        "vel_ned_mps": resample(grid, boot, tel[:, 5:8]).astype(np.float32),
        "autopilot": np.asarray(raw["autopilot"]),
        "made_by": np.asarray(raw["made_by"]),
    }
    if "params" in raw:   # what the vehicle booted with ("NAME VALUE"), for the replay
        out["params"] = np.asarray(raw["params"], dtype=str)
    if "ulog" in raw:
        ul = raw["ulog"]
        truth = ul["vehicle_local_position_groundtruth"]
        out["truth_pos_ned_m"] = resample(grid, truth[:, 0], truth[:, 1:4]).astype(np.float32)
        out["truth_vel_ned_mps"] = resample(grid, truth[:, 0], truth[:, 4:7]).astype(np.float32)
        att = {k: resample(grid, ul[k][:, 0], quat_to_euler(ul[k][:, 1:5]), angles=True)
               for k in ("vehicle_attitude", "vehicle_attitude_groundtruth")}
        out["thrust_err_ned_mps2"] = (tilt_accel(att["vehicle_attitude_groundtruth"])
                                      - tilt_accel(att["vehicle_attitude"])).astype(np.float32)
    return out


def raw_from_file(path: Path) -> dict:
    """A ``--raw`` file back into the dict :func:`export` takes."""
    with np.load(path, allow_pickle=False) as d:
        raw = {k: d[k] for k in d.files if not k.startswith("ulog_")}
        ulog = {k[5:]: d[k] for k in d.files if k.startswith("ulog_")}
    raw["autopilot"] = str(raw["autopilot"])
    raw["made_by"] = str(raw["made_by"])
    if "params" in raw:
        raw["params"] = [str(x) for x in raw["params"]]
    if ulog:
        raw["ulog"] = ulog
    return raw


def summary(raw: dict) -> str:
    sp, tel = raw["sp"], raw["tel"]
    knots = clock_knots(tel)
    late = tel[:, 0] - tel[:, 1] - np.interp(tel[:, 1], knots[:, 0], knots[:, 1])
    gaps = np.diff(sp[:, 0])
    rate = (tel[-1, 1] - tel[0, 1]) / (tel[-1, 0] - tel[0, 0])
    return (f"{raw['autopilot']}: {len(sp)} setpoints (interval p50 {np.median(gaps) * 1e3:.1f} "
            f"ms, max {gaps.max() * 1e3:.1f} ms), {len(tel)} LOCAL_POSITION_NED (interval p50 "
            f"{np.median(np.diff(tel[:, 1])) * 1e3:.1f} ms), delivery above the 1 s envelope "
            f"p50 {np.median(late) * 1e3:.1f} ms, p95 {np.percentile(late, 95) * 1e3:.1f} ms; "
            f"vehicle clock / host clock {rate:.4f}")


def newest_ulog(after: float, instance: int = 0) -> Path | None:
    logs = sorted((SITL_DIR / "run" / "px4" / f"I{instance}" / "log").glob("*/*.ulg"),
                  key=lambda p: p.stat().st_mtime)
    logs = [p for p in logs if p.stat().st_mtime >= after]
    return logs[-1] if logs else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), required=True)
    ap.add_argument("--forms", default=",".join(FORMS),
                    help="comma-separated, flown in this order (default: all three)")
    ap.add_argument("--programme", choices=tuple(PROGRAMME_SETS), default="steps",
                    help="steps: horizontal steps (PROGRAMMES); vertical: climbs and descents, "
                         "alone and during horizontal legs (VERTICAL); fast-vertical: past "
                         "ArduCopter's speed limits (FAST_VERTICAL, two forms)")
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--nice", type=int, default=-10)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--raw", type=Path, default=None)
    ap.add_argument("--px4-params", type=px4_params_arg, default=None, metavar="FILE|none",
                    help="PX4 parameters to boot with (default vehicles/px4-sih.params)")
    ap.add_argument("--from-raw", type=Path, default=None, metavar="RAW",
                    help="no flight: export a --raw file of an earlier run to --out")
    a = ap.parse_args(argv)
    forms = [f.strip() for f in a.forms.split(",") if f.strip()]
    if a.programme == "fast-vertical" and a.forms == ",".join(FORMS):
        forms = list(FAST_VERTICAL)
    bad = [f for f in forms if f not in PROGRAMME_SETS[a.programme]]
    if bad:
        ap.error(f"--forms: unknown form {bad[0]!r} (expected {', '.join(FORMS)})")
    out = a.out or REPO / "tests" / "data" / f"sitl-{a.autopilot}-{a.programme}.npz"
    params = a.px4_params if a.px4_params is not None else px4_params_arg(str(PX4_PARAMS))
    if a.from_raw is not None:
        raw = raw_from_file(a.from_raw)
        if "params" not in raw and raw["autopilot"] == "px4" and a.px4_params is not None:
            # A raw file from before the params were kept: the caller names them.
            raw["params"] = [f"{k} {v}" for k, v in a.px4_params.items()]
        return write(raw, out)
    if (why := sitl_missing({a.autopilot})) is not None:
        print(f"sitl_record: {why}", file=sys.stderr)
        return 2
    px4 = a.autopilot == "px4"
    url = "udpin:0.0.0.0:14540" if px4 else "tcp:127.0.0.1:5760"
    slot = Slot("rec", a.autopilot, 0, url, 1, PX4_HOME if px4 else CMAC)
    work = Path("/tmp/sitl-record")
    work.mkdir(exist_ok=True)
    if px4:
        os.environ["PX4_PARAM_MIS_TAKEOFF_ALT"] = f"{TAKEOFF_M:g}"
    started = time.time()
    with SitlFleet([slot], work, nice=a.nice, px4_params=params if px4 else None) as fleet:
        link = Link(url, px4)
        take_off(link, fleet)
        raw = fly(link, forms, a.rate, PROGRAMME_SETS[a.programme])
        link.mode("land")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:   # land and disarm: PX4 closes its ULog then
            hb = link.m.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
            if hb is not None and not hb.base_mode & 128:
                break
    raw["autopilot"] = a.autopilot
    if px4:
        raw["params"] = [f"{k} {v}" for k, v in params.items()]
    raw["made_by"] = (f"benchmarks/sitl_record.py --autopilot {a.autopilot} --forms "
                      f"{','.join(forms)} --programme {a.programme} "
                      f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
                      f"{os.uname().nodename})")
    if px4:
        ulog = newest_ulog(started)
        if ulog is None:
            print("sitl_record: no ULog written by this flight", file=sys.stderr)
            return 1
        raw["ulog"] = read_ulog(ulog)
        raw["made_by"] += f"; ground truth from {ulog.name}"
    if a.raw is not None:
        flat = {k: v for k, v in raw.items() if k != "ulog"}
        flat.update({f"ulog_{k}": v for k, v in raw.get("ulog", {}).items()})
        np.savez_compressed(a.raw, **{k: np.asarray(v) for k, v in flat.items()})
    return write(raw, out)


def write(raw: dict, out: Path) -> int:
    data = export(raw)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **data)
    print(summary(raw))
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The emulator in ``benchmarks/scale.py``'s configuration: one ``sim-bridge`` process serving
hundreds of vehicles on shared ports while a client streams setpoints to every one of them.

Per fleet size (default 200 and 500): ``sim-bridge`` with N PX4-personality ``model: ideal``
vehicles, ``udp_mode: serve``, ``udp_share: 250`` (up to 250 vehicles answer on one port,
demultiplexed by sysid), pinned to one core; a client process pinned to the other core that
does to the emulator what the station does in scale.py, without the station's cost: one
HEARTBEAT per port per second; per vehicle SET_MESSAGE_INTERVAL LOCAL_POSITION_NED 50 Hz,
HEARTBEAT 10 Hz, ATTITUDE and GLOBAL_POSITION_INT 2 Hz, GPS_RAW_INT and
POSITION_TARGET_LOCAL_NED off; SET_POSITION_TARGET_LOCAL_NED (acceleration) to every vehicle
at 50 Hz, ``--per-datagram`` frames per datagram (1: one datagram per frame, as the station
sends today). The vehicles stay on the ground, unarmed, as in scale.py. The client counts the
frames it receives from their headers.

Printed per tree and size: the emulator's CPU share (CPU s / wall s over the window), sim/wall
(simulated seconds per wall second from LOCAL_POSITION_NED's time_boot_ms: 1.00 = real time),
CPU needed (CPU s per simulated s: the share of a core real time needs), LOCAL_POSITION_NED per
vehicle per wall second (mean / worst vehicle), the share of the client's setpoints the
emulator handled (its exit stats; what it did not read in time the kernel dropped from its
socket buffer) and whether it ran in real time (sim/wall >= 0.99 and every vehicle >= 95 % of
50 Hz). ``--tree DIR`` runs the emulator from another
checkout (e.g. ``git archive main sim_bridge | tar -x -C DIR`` for "before"), several
``--tree`` give one row each. ``--profile OUT`` runs the emulator under cProfile (one size),
writing OUT.

``--inproc`` adds the emulator's own work measured in-process (no sockets, no event loop), per
tree: the physics loop's CPU per simulated second and the setpoints' (one per vehicle at 50 Hz)
— steadier than the process figures on a shared machine.

Run:  python3 benchmarks/bench_emulator_scale.py [--counts 200,500] [--duration 10]
          [--tree DIR ...] [--per-datagram 1] [--profile OUT] [--inproc] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import select
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_emulator import machine, proc_cpu_s, wait_ready

ROOT = Path(__file__).resolve().parent.parent
SHARE = 250
RATE_HZ = 50.0
LPN = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
STREAMS_HZ = {  # what the station's PX4 adapter asks for in scale.py (-1: off)
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: RATE_HZ,
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 10.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 2.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 2.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: -1.0,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: -1.0,
}
TYPE_MASK_ACCEL = 0x0C3F


def fleet_yaml(n: int) -> dict:
    side = max(1, int(n ** 0.5 + 0.999))
    return {"autopilot": "px4", "model": "ideal", "ready_after_s": 0.5, "udp_mode": "serve",
            "udp_share": SHARE,
            "vehicles": [{"name": f"v{i + 1}", "sysid": i % SHARE + 1,
                          "offset_m": [3.0 * (i // side), 3.0 * (i % side)]}
                         for i in range(n)]}


def _pack(frames: list[bytes], limit: int = 1400, per: int = 10**9) -> list[bytes]:
    out, cur, k = [], b"", 0
    for f in frames:
        if cur and (len(cur) + len(f) > limit or k >= per):
            out.append(cur)
            cur, k = b"", 0
        cur += f
        k += 1
    if cur:
        out.append(cur)
    return out


def client(ports: list[dict], per_datagram: int, warmup_s: float, window_s: float,
           core: int | None, out: mp.Queue) -> None:
    """Child process: the station's side of the link (see the module docstring)."""
    if core is not None:
        os.sched_setaffinity(0, {core})
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    by_port: dict[int, list[int]] = {}
    for v in ports:
        by_port.setdefault(v["port"], []).append(v["sysid"])
    socks, hello, setup, setpoints = [], [], [], []
    for port, sysids in by_port.items():
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        s.connect(("127.0.0.1", port))
        s.setblocking(False)
        socks.append(s)
        hello.append(mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                          0, 0, 0).pack(mav))
        cmds = [mav.command_long_encode(sid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msgid,
                                        1e6 / hz if hz > 0 else -1, 0, 0, 0, 0, 0).pack(mav)
                for sid in sysids for msgid, hz in STREAMS_HZ.items()]
        setup.append(_pack(cmds, 600))
        sps = [mav.set_position_target_local_ned_encode(
            0, sid, 1, mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_ACCEL, 0, 0, 0, 0, 0, 0,
            0.1, -0.2, 0.05, 0, 0).pack(mav) for sid in sysids]
        setpoints.append(_pack(sps, 1400, per_datagram))
    per_port = [len(v) for v in by_port.values()]
    sp_sent = sp_failed = 0
    poller = select.epoll()
    index = {s.fileno(): i for i, s in enumerate(socks)}
    for s in socks:
        poller.register(s.fileno(), select.EPOLLIN)
    # per port: sysid -> [lpn count, first t_ms, last t_ms]
    counts: list[dict[int, list[int]]] = [{} for _ in socks]
    frames = 0
    start = time.monotonic()
    t_on, t_off = start + warmup_s, start + warmup_s + window_s
    counting, window_start = False, 0.0
    next_hb, next_setup, setups, next_sp = start, start, 0, start + 0.5
    period = 1.0 / RATE_HZ
    while True:
        now = time.monotonic()
        if not counting and now >= t_on:
            counts = [{} for _ in socks]
            frames, counting, window_start = 0, True, now
        if now >= t_off:
            break
        if now >= next_hb:
            next_hb += 1.0
            for s, hb in zip(socks, hello, strict=True):
                s.send(hb)
        if setups < 3 and now >= next_setup:
            # Asked three times, a second apart: a request lost in a full buffer would skew
            # every figure of that vehicle.
            setups += 1
            next_setup += 1.0
            for s, dgrams in zip(socks, setup, strict=True):
                for d in dgrams:
                    s.send(d)
                    time.sleep(0.0005)
        if now >= next_sp:
            next_sp += period
            if next_sp < now:
                next_sp = now + period
            for s, dgrams, nsp in zip(socks, setpoints, per_port, strict=True):
                for d in dgrams:
                    try:
                        s.send(d)
                    except (BlockingIOError, ConnectionRefusedError):
                        sp_failed += 1
                sp_sent += nsp
        timeout = max(0.0, min(next_sp, next_hb) - time.monotonic())
        for fd, _ev in poller.poll(timeout):
            s = socks[index[fd]]
            c = counts[index[fd]]
            while True:
                try:
                    buf = s.recv(65536)
                except (BlockingIOError, ConnectionRefusedError):
                    break
                i, n = 0, len(buf)
                while i + 10 <= n and buf[i] == 0xFD:
                    length = buf[i + 1]
                    msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
                    frames += 1
                    if msgid == LPN:
                        raw = buf[i + 10:i + 10 + min(length, 4)].ljust(4, b"\0")
                        t_ms = int.from_bytes(raw, "little")
                        row = c.get(buf[i + 5])
                        if row is None:
                            c[buf[i + 5]] = [1, t_ms, t_ms]
                        else:
                            row[0] += 1
                            row[2] = t_ms
                    i += 12 + length + (13 if buf[i + 2] & 1 else 0)
    wall = time.monotonic() - window_start
    rows = [row for c in counts for row in c.values()]
    out.put({"window_s": wall, "frames": frames, "rows": rows, "sp_sent": sp_sent,
             "sp_send_failed": sp_failed})


def run_one(n: int, tree: Path, args: argparse.Namespace) -> dict:
    with tempfile.TemporaryDirectory(prefix="emuscale-") as tmp:
        fleet, ports_file = Path(tmp) / "fleet.yaml", Path(tmp) / "ports.json"
        fleet.write_text(yaml.safe_dump(fleet_yaml(n)))
        pre = [sys.executable]
        if args.profile:
            pre += ["-m", "cProfile", "-o", args.profile]
        cmd = [*pre, "-m", "sim_bridge", "--fleet", str(fleet), "--ports-file",
               str(ports_file), "--exit-with-parent"]
        env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(tree))
        core = args.core

        def pin() -> None:
            if core is not None:
                os.sched_setaffinity(0, {core})

        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env=env, cwd=str(tree), preexec_fn=pin)
        ctx = mp.get_context("fork")
        q: mp.Queue = ctx.Queue()
        rx = None
        lines: list[str] = []
        try:
            lines = wait_ready(proc, 300.0)
            ports = json.loads(ports_file.read_text())["vehicles"]
            rx = ctx.Process(target=client, args=(ports, args.per_datagram, args.warmup,
                                                  args.duration, args.client_core, q),
                             daemon=True)
            rx.start()
            time.sleep(args.warmup)
            cpu0, t0, sys0 = proc_cpu_s(proc.pid), time.monotonic(), _sys_s(proc.pid)
            time.sleep(args.duration)
            cpu1, t1, sys1 = proc_cpu_s(proc.pid), time.monotonic(), _sys_s(proc.pid)
            res = q.get(timeout=args.warmup + args.duration + 60)
            rx.join(5)
        finally:
            if rx is not None and rx.is_alive():
                rx.terminate()
            proc.terminate()
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        handled = _setpoints_handled(lines, n)
    window = res["window_s"]
    rows = res["rows"]
    lpn = [r[0] / window for r in rows] + [0.0] * (n - len(rows))
    spans = sorted((r[2] - r[1]) / 1000.0 for r in rows if r[0] > 1)
    sim_s = spans[len(spans) // 2] if spans else float("nan")
    cpu = cpu1 - cpu0
    sim_per_wall = sim_s / window
    return {"vehicles": n, "cpu_share": cpu / (t1 - t0), "sys_share": (sys1 - sys0) / (t1 - t0),
            "sim_per_wall": sim_per_wall,
            "cpu_needed": cpu / (t1 - t0) / sim_per_wall if sim_per_wall > 0 else float("nan"),
            "lpn_mean": sum(lpn) / n, "lpn_min": min(lpn), "frames_per_s": res["frames"] / window,
            "real_time": sim_per_wall >= 0.99 and min(lpn) >= 0.95 * RATE_HZ,
            "setpoints_sent": res["sp_sent"], "setpoints_handled": handled,
            "handled_share": handled / res["sp_sent"] if res["sp_sent"] else float("nan")}


def _sys_s(pid: int) -> float:
    """System (kernel) CPU seconds of a process: the sockets' share of its CPU."""
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[12]) / os.sysconf("SC_CLK_TCK")


def _setpoints_handled(lines: list[str], n: int) -> int:
    """sp_applied + sp_ignored summed over the emulator's stats table (printed on exit; the
    output thread may still be reading it)."""
    deadline = time.monotonic() + 10.0
    while True:
        try:
            start = next(i for i, ln in enumerate(lines) if ln.strip() == "sim-bridge: stats")
        except StopIteration:
            start = None
        rows = lines[start + 2:start + 2 + n] if start is not None else []
        if len(rows) == n or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    return sum(int(r.split()[5]) + int(r.split()[6]) for r in rows)


def inproc(n: int, seconds: float = 2.0) -> dict:
    """The emulator's own work without sockets or the event loop, in this process (whatever
    ``sim_bridge`` is on sys.path, so it runs for an older tree too): n vehicles built from
    the scale fleet with the station's stream rates, stepped at 100 Hz; then one setpoint to
    every vehicle handed to its shared port as a datagram. CPU seconds per simulated second
    (time.process_time)."""
    import importlib.util

    from sim_bridge.clock import SimClock
    from sim_bridge.codec import make_sender
    from sim_bridge.fleet import build_fleet
    from sim_bridge.server import build_vehicles

    fleet = build_fleet(fleet_yaml(n))
    clock = SimClock()
    shared: dict = {}
    vs = build_vehicles(fleet, clock, shared)
    for v in vs:
        for msgid, hz in STREAMS_HZ.items():
            v.set_stream(msgid, 1.0 / hz if hz > 0 else None)

    class Sink:   # the station's address: frames are built and packed, the syscall is skipped
        def sendto(self, data: bytes, addr: object) -> None:
            pass

        def is_closing(self) -> bool:
            return False

    for g in shared.values():
        g._transport = Sink()
        g._reply[("127.0.0.1", 9)] = None
    batch = None
    if importlib.util.find_spec("sim_bridge.fleetplant") is not None:
        from sim_bridge import fleetplant
        batch = fleetplant.bind([v.plant for v in vs])
    dt = 0.01

    def ticks(k: int) -> None:
        for _ in range(k):
            clock.sim_s += dt
            if batch is None:
                for v in vs:
                    v.tick(dt)
            else:
                for v in vs:
                    v.control(dt)
                batch.step(dt)
                for v in vs:
                    v.after_step(dt)
            for g in shared.values():
                g.flush()

    ticks(100)
    k = int(seconds / dt)
    t0 = time.process_time()
    ticks(k)
    tick_cpu = (time.process_time() - t0) / (k * dt)
    mav = make_sender(255, 190)
    dgrams = [(v.endpoint.shared, mav.set_position_target_local_ned_encode(
        0, v.sysid, 1, 1, TYPE_MASK_ACCEL, 0, 0, 0, 0, 0, 0, 0.1, -0.2, 0.05, 0, 0).pack(mav))
        for v in vs]
    addr = ("127.0.0.1", 9)
    t0 = time.process_time()
    rounds = 50
    for _ in range(rounds):
        for g, d in dgrams:
            (g._received if hasattr(g, "_received") else g.datagram_received)(d, addr)
    rx_cpu = (time.process_time() - t0) / rounds * RATE_HZ
    return {"vehicles": n, "tick_cpu": tick_cpu, "rx_cpu": rx_cpu, "vectorised": batch is not None}


def run_inproc(n: int, tree: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, __file__, "--inproc-worker", str(n)], env=env,
                         cwd=str(tree), capture_output=True, text=True, timeout=600, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--counts", default="200,500")
    p.add_argument("--duration", type=float, default=10.0, help="measured window, s")
    p.add_argument("--warmup", type=float, default=4.0, help="s after ready before measuring")
    p.add_argument("--tree", action="append", default=[],
                   help="checkout whose sim_bridge to run (default: this one); repeatable")
    p.add_argument("--per-datagram", type=int, default=1,
                   help="setpoint frames per datagram (default 1, as the station sends)")
    p.add_argument("--core", type=int, default=0, help="CPU the emulator is pinned to (-1: none)")
    p.add_argument("--client-core", type=int, default=1, help="CPU of the client (-1: none)")
    p.add_argument("--profile", help="run the emulator under cProfile, stats to this file")
    p.add_argument("--json", help="write the rows to this file")
    p.add_argument("--inproc", action="store_true",
                   help="also measure the emulator's own work in-process (no sockets, no event "
                        "loop), per tree and size")
    p.add_argument("--inproc-worker", type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.inproc_worker:
        if args.core is not None and args.core >= 0:
            os.sched_setaffinity(0, {args.core})
        print(json.dumps(inproc(args.inproc_worker)))
        return 0
    args.core = None if args.core < 0 else args.core
    args.client_core = None if args.client_core < 0 else args.client_core
    trees = [Path(t).resolve() for t in args.tree] or [ROOT]
    counts = [int(c) for c in args.counts.split(",") if c.strip()]
    print(f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {machine()}")
    print(f"# emulator on core {args.core}, client on core {args.client_core}; window "
          f"{args.duration:g} s after {args.warmup:g} s; {args.per_datagram} setpoint(s) per "
          f"datagram; udp_share {SHARE}, model ideal, PX4, station stream rates")
    results = []
    for tree in trees:
        for n in counts:
            r = run_one(n, tree, args)
            r["tree"] = str(tree)
            r["load"] = os.getloadavg()[0]
            results.append(r)
            print(f"  measured {tree} {n}", flush=True)
    print(f"{'tree':<28} {'vehicles':>8} {'CPU share':>9} {'of it sys':>9} {'sim/wall':>8} "
          f"{'CPU needed':>10} "
          f"{'LPN Hz mean/min':>16} {'frames/s':>9} {'setpoints in':>12} {'real time':>9} "
          f"{'load':>5}")
    for r in results:
        print(f"{r['tree'][-28:]:<28} {r['vehicles']:>8} {r['cpu_share']:>9.2f} "
              f"{r['sys_share']:>9.2f} {r['sim_per_wall']:>8.2f} {r['cpu_needed']:>10.2f} "
              f"{r['lpn_mean']:>8.1f} /{r['lpn_min']:>6.1f} {r['frames_per_s']:>9.0f} "
              f"{100 * r['handled_share']:>11.1f}% {'yes' if r['real_time'] else 'NO':>9} "
              f"{r['load']:>5.2f}")
    print("CPU share = emulator CPU s / wall s (1.00 = its core is full); CPU needed = CPU s per "
          "simulated s (> 1.00: one core cannot keep real time); setpoints in = setpoints the "
          "emulator handled (its stats: applied + ignored) / setpoints the client sent, whole "
          "run (the rest were lost in the emulator's socket buffer); load = 1-min load average "
          "after the row")
    if args.inproc:
        print(f"{'tree (in-process)':<28} {'vehicles':>8} {'vectorised':>10} {'tick CPU':>9} "
              f"{'setpoint rx CPU':>15} {'sum':>6}")
        for tree in trees:
            for n in counts:
                r = run_inproc(n, tree)
                r["tree"] = str(tree)
                results.append(r)
                print(f"{str(tree)[-28:]:<28} {n:>8} {'yes' if r['vectorised'] else 'no':>10} "
                      f"{r['tick_cpu']:>9.3f} {r['rx_cpu']:>15.3f} "
                      f"{r['tick_cpu'] + r['rx_cpu']:>6.3f}", flush=True)
        print("in-process: CPU s per simulated s of the physics loop (control, step, streams, "
              "packing; sendto skipped) and of one setpoint per vehicle at 50 Hz (split, "
              "validate, dispatch)")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

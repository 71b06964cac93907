"""How many vehicles one ``sim-bridge`` process serves in real time.

For each fleet size (default 10, 50, 200 PX4-personality vehicles) this starts a real
``sim-bridge`` process pinned to one core, and a receiver process pinned to another core that
listens on every vehicle's PX4 API port (udp_base + i), asks each vehicle for LOCAL_POSITION_NED
at the requested rate (MAV_CMD_SET_MESSAGE_INTERVAL, default 50 Hz) and counts the frames per
vehicle. Over a measurement window after a warm-up it reports:

* CPU share: the emulator's user + system CPU time over the window divided by the window's
  wall time (from ``/proc/PID/stat``; 100 % = one core fully busy, which is the ceiling since
  it is pinned to one core);
* achieved LOCAL_POSITION_NED rate per vehicle (mean and worst vehicle) and the total number of
  MAVLink frames per second the process sent (all message types);
* "real time" = every vehicle delivered >= 95 % of the requested rate.

The receiver counts frames from their headers (no CRC check, no pymavlink decoding) so that it
is never the bottleneck. Nothing is asserted: this is a measurement, printed as a table.

Run:  python3 benchmarks/bench_emulator.py [--counts 10,50,200] [--rate 50] [--duration 10]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import random
import select
import socket
import statistics
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink

ROOT = Path(__file__).resolve().parent.parent
MSG_LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass
class Result:
    """One fleet size's measurement."""

    vehicles: int
    rate_hz: float
    window_s: float             # wall seconds measured
    sim_per_wall: float         # simulated seconds per wall second (1.0 = kept real time)
    cpu_share: float            # CPU seconds per wall second (fraction of one core it got)
    cpu_per_sim: float          # CPU seconds per simulated second = core share real time needs
    lpn_mean_hz: float          # LOCAL_POSITION_NED per vehicle per wall second, mean
    lpn_min_hz: float           # the worst vehicle, per wall second
    lpn_sim_hz: float           # mean per simulated second (the emulator's own rate)
    frames_per_s: float         # all frames the emulator sent, all vehicles, per wall second
    silent: int                 # vehicles that sent nothing in the window
    real_time: bool             # every vehicle >= 95 % of the requested rate in wall time


def count_frames(buf: bytes, counts: list[int]) -> None:
    """Add the frames in one datagram to ``counts`` = [all frames, LOCAL_POSITION_NED frames,
    first and last LOCAL_POSITION_NED time_boot_ms (the vehicle's simulated clock, ms)].

    Walks MAVLink 1/2 headers by their length fields; a byte that is not a frame start ends
    the walk (the emulator sends whole frames, so that only happens on corruption).
    """
    i, n = 0, len(buf)
    while i + 8 <= n:
        stx = buf[i]
        if stx == 0xFD:
            length, incompat = buf[i + 1], buf[i + 2]
            msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
            payload = i + 10
            i += 12 + length + (13 if incompat & 1 else 0)
        elif stx == 0xFE:
            length, msgid = buf[i + 1], buf[i + 5]
            payload = i + 6
            i += 8 + length
        else:
            return
        counts[0] += 1
        if msgid == MSG_LOCAL_POSITION_NED:
            counts[1] += 1
            # MAVLink 2 drops trailing zero bytes of a payload (a vehicle standing at the
            # origin sends little more than time_boot_ms): pad back to 4 bytes before reading.
            plen = length if stx == 0xFD else 4
            raw = buf[payload:payload + min(plen, 4)]
            if raw:
                t_ms = struct.unpack("<I", raw.ljust(4, b"\0"))[0]
                if counts[2] < 0:
                    counts[2] = t_ms
                counts[3] = t_ms


def receiver(socks: list[socket.socket], rate_hz: float, warmup_s: float, window_s: float,
             core: int | None, out: mp.Queue) -> None:
    """Child process: ask every vehicle for LOCAL_POSITION_NED at ``rate_hz`` and count frames.

    Puts (window_s, per-vehicle [all, lpn] counts) on ``out``.
    """
    if core is not None:
        os.sched_setaffinity(0, {core})
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    interval_us = 1e6 / rate_hz
    poller = select.epoll()
    index = {}
    for i, s in enumerate(socks):
        s.setblocking(False)
        poller.register(s.fileno(), select.EPOLLIN)
        index[s.fileno()] = i
    peers: list[tuple[str, int] | None] = [None] * len(socks)
    asked_at = [0.0] * len(socks)
    counts = [[0, 0, -1, -1] for _ in socks]
    start = time.monotonic()
    t_on = start + warmup_s
    t_off = t_on + window_s
    counting = False
    window_start = window_end = 0.0
    last_hb = 0.0
    while True:
        now = time.monotonic()
        if not counting and now >= t_on:
            counts = [[0, 0, -1, -1] for _ in socks]
            counting, window_start = True, now
        if now >= t_off:
            window_end = now
            break
        if now - last_hb >= 1.0:
            last_hb = now
            hb = mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                      0, 0, 0).pack(mav)
            for i, p in enumerate(peers):
                if p is None:
                    continue
                socks[i].sendto(hb, p)
                # Re-ask until the rate is reached: a lost request would skew the measurement.
                if now - asked_at[i] > 2.0 and (not counting or counts[i][1] == 0):
                    asked_at[i] = now
                    socks[i].sendto(mav.command_long_encode(
                        i + 1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                        MSG_LOCAL_POSITION_NED, interval_us, 0, 0, 0, 0, 0).pack(mav), p)
        for fd, _ev in poller.poll(0.05):
            i = index[fd]
            s = socks[i]
            while True:
                try:
                    data, addr = s.recvfrom(65536)
                except BlockingIOError:
                    break
                if peers[i] is None:
                    peers[i] = addr
                    asked_at[i] = time.monotonic()
                    s.sendto(mav.command_long_encode(
                        i + 1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                        MSG_LOCAL_POSITION_NED, interval_us, 0, 0, 0, 0, 0).pack(mav), addr)
                count_frames(data, counts[i])
    out.put((window_end - window_start, counts))


def bind_consecutive(n: int, rng: random.Random) -> tuple[int, list[socket.socket]]:
    """Bind n consecutive free UDP ports on 127.0.0.1 (never the PX4 defaults)."""
    for _ in range(200):
        base = rng.randrange(20000, 60000 - n)
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base, socks
        except OSError:
            for s in socks:
                s.close()
    raise RuntimeError(f"no {n} consecutive free UDP ports found")


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (all its threads) from /proc/PID/stat."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    # fields[0] is field 3 (state); utime is field 14, stime field 15.
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def wait_ready(proc: subprocess.Popen, timeout_s: float) -> list[str]:
    """Block until the emulator prints ``sim-bridge: ready`` (or fail with its output).

    A thread keeps draining the emulator's output afterwards so its pipe never fills; the
    returned list keeps growing with its lines.
    """
    lines: list[str] = []
    ready = threading.Event()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if line.strip() == "sim-bridge: ready":
                ready.set()

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while not ready.wait(0.1):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError("sim-bridge did not become ready:\n" + "".join(lines[-20:]))
    return lines


def run_one(n: int, args: argparse.Namespace, rng: random.Random) -> Result:
    """Start one emulator with n vehicles and measure it."""
    base, socks = bind_consecutive(n, rng)
    ctx = mp.get_context("fork")
    out: mp.Queue = ctx.Queue()
    emu_core = args.core
    rx_core = args.receiver_core
    cmd = [sys.executable, "-m", "sim_bridge", "--vehicles", str(n), "--autopilot", "px4",
           "--udp-base", str(base), "--speedup", "1", "--model", args.model,
           *args.emu_args.split()]
    env = dict(os.environ, PYTHONUNBUFFERED="1",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))

    def pin() -> None:
        if emu_core is not None:
            os.sched_setaffinity(0, {emu_core})

    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env, cwd=str(ROOT), preexec_fn=pin)
    rx = None
    try:
        wait_ready(proc, 60.0)
        rx = ctx.Process(target=receiver, args=(socks, args.rate, args.warmup, args.duration,
                                                rx_core, out), daemon=True)
        rx.start()
        # CPU is sampled over the same window as the receiver's counting.
        time.sleep(args.warmup)
        cpu0, t0 = proc_cpu_s(proc.pid), time.monotonic()
        time.sleep(args.duration)
        cpu1, t1 = proc_cpu_s(proc.pid), time.monotonic()
        window_s, counts = out.get(timeout=args.warmup + args.duration + 30)
        rx.join(5)
    finally:
        if rx is not None and rx.is_alive():
            rx.terminate()
        proc.terminate()
        try:
            proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
        for s in socks:
            s.close()
    lpn = [c[1] / window_s for c in counts]
    frames = sum(c[0] for c in counts) / window_s
    silent = sum(1 for c in counts if c[0] == 0)
    sim_spans = [(c[3] - c[2]) / 1000.0 for c in counts if c[1] > 1]
    sim_s = statistics.median(sim_spans) if sim_spans else float("nan")
    cpu_s = cpu1 - cpu0
    lpn_min = min(lpn)
    return Result(vehicles=n, rate_hz=args.rate, window_s=window_s,
                  sim_per_wall=sim_s / window_s, cpu_share=cpu_s / (t1 - t0),
                  cpu_per_sim=cpu_s / sim_s * window_s / (t1 - t0),
                  lpn_mean_hz=sum(lpn) / n, lpn_min_hz=lpn_min,
                  lpn_sim_hz=sum(c[1] for c in counts) / n / sim_s,
                  frames_per_s=frames, silent=silent, real_time=lpn_min >= 0.95 * args.rate)


def machine() -> str:
    """nproc and CPU model, for the report."""
    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{os.cpu_count()} CPUs ({model}), Python {platform.python_version()}, "
            f"load average {os.getloadavg()[0]:.2f} at start")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--counts", default="10,50,200", help="fleet sizes, comma separated")
    p.add_argument("--rate", type=float, default=50.0,
                   help="requested LOCAL_POSITION_NED rate per vehicle, Hz")
    p.add_argument("--duration", type=float, default=10.0, help="measurement window, s")
    p.add_argument("--warmup", type=float, default=4.0, help="s after ready before measuring")
    p.add_argument("--core", type=int, default=0, help="CPU the emulator is pinned to (-1: none)")
    p.add_argument("--receiver-core", type=int, default=None,
                   help="CPU for the receiver (default: another core than --core if any)")
    p.add_argument("--model", default="calibrated", choices=["calibrated", "ideal"])
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--emu-args", default="",
                   help="extra sim-bridge flags, e.g. '--max-stream-hz 50 --physics-hz 50'")
    args = p.parse_args(argv)
    ncpu = len(os.sched_getaffinity(0))
    if args.core < 0:
        args.core = None
    if args.receiver_core is None and args.core is not None:
        others = sorted(os.sched_getaffinity(0) - {args.core})
        args.receiver_core = others[0] if others else None
    counts = [int(c) for c in args.counts.split(",") if c.strip()]
    rng = random.Random(args.seed)
    print(f"machine: {machine()}; usable CPUs {ncpu}")
    print(f"emulator pinned to core {args.core}, receiver to core {args.receiver_core}; "
          f"requested LOCAL_POSITION_NED {args.rate:g} Hz; window {args.duration:g} s after "
          f"{args.warmup:g} s warm-up; model {args.model}; extra flags: {args.emu_args or '-'}")
    rows = []
    for n in counts:
        r = run_one(n, args, rng)
        rows.append(r)
        print(f"  measured {n} vehicles", flush=True)
    head = (f"{'vehicles':>8} {'req Hz':>6} {'LPN Hz (wall) mean/min':>22} "
            f"{'LPN Hz (sim)':>12} {'frames/s':>8} {'sim/wall':>8} {'CPU got %':>9} "
            f"{'CPU needed %':>12} {'real time':>9}")
    print(head)
    for r in rows:
        print(f"{r.vehicles:>8} {r.rate_hz:>6g} {r.lpn_mean_hz:>12.1f} /{r.lpn_min_hz:>8.1f} "
              f"{r.lpn_sim_hz:>12.1f} {r.frames_per_s:>8.0f} {r.sim_per_wall:>8.2f} "
              f"{100 * r.cpu_share:>9.1f} {100 * r.cpu_per_sim:>12.1f} "
              f"{'yes' if r.real_time else 'NO':>9}")
    print("CPU got % = emulator CPU time / wall time (of the one core it is pinned to); "
          "CPU needed % = emulator CPU time / simulated time, i.e. the share of one core that "
          "real time needs (> 100 % means one core cannot keep real time). When the machine is "
          "busy, CPU got % < CPU needed % and sim/wall < 1: the emulator slows its clock "
          "rather than skip; the load average is printed above and below.")
    print(f"load average at end: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Start a real ``sim-bridge`` process on free ports and wait for ``sim-bridge: ready``.

Reusable by any test (station, conformance, emulator behaviour)::

    from tests.emulator_process import running_sim_bridge

    with running_sim_bridge(vehicles=2, autopilot="px4", speedup=4) as sb:
        url = sb.udp_url(0)          # "udpin://127.0.0.1:PORT" for vehicle 0 (sysid 1)
        ...
    print(sb.stats)                  # parsed stats table after exit: {sysid: {...}}

``running_sim_bridge(*extra_args, vehicles=1, autopilot="px4", speedup=1.0, ready_after_s=None,
link=None, ready_timeout_s=60, stop_timeout_s=20)``:
  * ``vehicles=None`` passes none of ``--vehicles/--autopilot/--link`` (use it with
    ``"--fleet", FILE``, whose keys then decide; ``count=`` = ports to reserve, ``link=`` and
    ``autopilot=`` only choose which base port is reserved and which URL ``url()`` gives);
  * picks free ports (PX4/UDP: ``udp_base`` with ``vehicles`` consecutive free UDP ports; the
    vehicle i sends to ``udp_base + i``; ArduPilot/TCP: ``tcp_base`` with ``tcp_base + 10*i``
    free) and passes ``--udp-base``/``--tcp-base``;
  * ``extra_args`` go to the command line as they are (e.g. ``"--loss-in", "0.2"``);
  * on exit sends SIGINT, waits (kills after ``stop_timeout_s``) and parses the stats table into
    ``sb.stats``; the process never outlives the block.

``SimBridge`` attributes: ``proc``, ``udp_base``, ``tcp_base``, ``vehicles``, ``autopilot``,
``lines`` (stdout lines so far), ``stats`` (after exit), methods ``udp_url(i)``,
``tcp_url(i)``, ``url(i)`` (the right one for the link), ``stop() -> int``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

MAX_TRIES = 200


def port_free(kind: int, port: int, host: str = "127.0.0.1") -> bool:
    """Whether ``port`` (``socket.SOCK_DGRAM`` or ``SOCK_STREAM``) can be bound on ``host``
    right now: 127.0.0.1 for what the emulator binds, 0.0.0.0 for SITL (PX4's ``udpin`` and
    ArduCopter's ``tcp:0`` bind every interface)."""
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _any_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_base(n: int) -> int:
    """A port p such that p .. p+n-1 are free UDP ports on 127.0.0.1 (right now)."""
    for _ in range(MAX_TRIES):
        base = _any_port(socket.SOCK_DGRAM)
        if base + n < 65535 and all(port_free(socket.SOCK_DGRAM, base + i) for i in range(n)):
            return base
    raise RuntimeError(f"no {n} consecutive free UDP ports found")


def free_tcp_base(n: int) -> int:
    """A port p such that p + 10*i (i < n) are free TCP ports on 127.0.0.1 (right now)."""
    for _ in range(MAX_TRIES):
        base = _any_port(socket.SOCK_STREAM)
        if base + 10 * n < 65535 and all(port_free(socket.SOCK_STREAM, base + 10 * i)
                                           for i in range(n)):
            return base
    raise RuntimeError(f"no free TCP port set for {n} vehicles found")


def parse_stats(lines: list[str]) -> dict[int, dict[str, Any]]:
    """The exit table (docs/sim-bridge.md, "Stats") as {sysid: {column: value, reasons: {}}}."""
    out: dict[int, dict[str, Any]] = {}
    header: list[str] | None = None
    for line in lines:
        parts = line.split()
        if parts[:2] == ["sysid", "name"]:
            header = parts
            continue
        if header is None or not parts or not parts[0].isdigit():
            continue
        row: dict[str, Any] = {"name": parts[1]}
        for key, val in zip(header[2:-1], parts[2:-1], strict=False):
            row[key] = int(val)
        reasons: dict[str, int] = {}
        if parts[-1] != "-":
            for kv in parts[-1].split(","):
                k, _, v = kv.partition("=")
                reasons[k] = int(v)
        row["reasons"] = reasons
        out[int(parts[0])] = row
    return out


@dataclass
class SimBridge:
    proc: subprocess.Popen
    vehicles: int
    autopilot: str
    link: str
    udp_base: int
    tcp_base: int
    lines: list[str] = field(default_factory=list)
    stderr_lines: list[str] = field(default_factory=list)
    stats: dict[int, dict[str, Any]] = field(default_factory=dict)
    returncode: int | None = None

    def udp_url(self, i: int = 0) -> str:
        return f"udpin://127.0.0.1:{self.udp_base + i}"

    def tcp_url(self, i: int = 0) -> str:
        return f"tcp://127.0.0.1:{self.tcp_base + 10 * i}"

    def url(self, i: int = 0) -> str:
        return self.udp_url(i) if self.link == "udp" else self.tcp_url(i)

    def udp_port(self, i: int = 0) -> int:
        return self.udp_base + i

    def tcp_port(self, i: int = 0) -> int:
        return self.tcp_base + 10 * i

    def stop(self, timeout_s: float = 20.0) -> int:
        """SIGINT, wait, kill if needed; parse the stats table. Idempotent."""
        if self.returncode is not None:
            return self.returncode
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._readers_join()
        self.returncode = self.proc.returncode
        self.stats = parse_stats(self.lines)
        return self.returncode

    def _readers_join(self) -> None:
        for t in getattr(self, "_threads", []):
            t.join(timeout=5)


def _pump(stream: Any, sink: list[str], ready: threading.Event | None) -> None:
    for raw in iter(stream.readline, ""):
        line = raw.rstrip("\n")
        sink.append(line)
        if ready is not None and line.strip() == "sim-bridge: ready":
            ready.set()
    stream.close()


@contextlib.contextmanager
def running_sim_bridge(*extra_args: str, vehicles: int | None = 1, autopilot: str = "px4",
                       speedup: float = 1.0, ready_after_s: float | None = None,
                       link: str | None = None, ready_timeout_s: float = 60.0,
                       stop_timeout_s: float = 20.0, count: int | None = None
                       ) -> Iterator[SimBridge]:
    """Run ``python -m sim_bridge`` on free ports for the duration of the block."""
    link = link or ("udp" if autopilot == "px4" else "tcp")
    n = vehicles if vehicles is not None else (count or 1)
    udp_base = free_udp_base(n) if link == "udp" else 0
    tcp_base = free_tcp_base(n) if link == "tcp" else 0
    args = [sys.executable, "-m", "sim_bridge", "--speedup", str(speedup)]
    if vehicles is not None:
        # With a fleet file (vehicles=None) its own autopilot/link keys stay in charge.
        args += ["--vehicles", str(vehicles), "--autopilot", autopilot, "--link", link]
    if link == "udp":
        args += ["--udp-base", str(udp_base)]
    else:
        args += ["--tcp-base", str(tcp_base)]
    if ready_after_s is not None:
        args += ["--ready-after", str(ready_after_s)]
    args += list(extra_args)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)
    sb = SimBridge(proc=proc, vehicles=n, autopilot=autopilot, link=link,
                   udp_base=udp_base, tcp_base=tcp_base)
    ready = threading.Event()
    threads = [threading.Thread(target=_pump, args=(proc.stdout, sb.lines, ready), daemon=True),
               threading.Thread(target=_pump, args=(proc.stderr, sb.stderr_lines, None),
                                daemon=True)]
    for t in threads:
        t.start()
    sb._threads = threads  # type: ignore[attr-defined]
    try:
        deadline = time.monotonic() + ready_timeout_s
        while not ready.wait(0.05):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("sim-bridge did not become ready: "
                                   + "\n".join(sb.lines[-5:] + sb.stderr_lines[-10:]))
        yield sb
    finally:
        sb.stop(stop_timeout_s)


# ---------------------------------------------------------------------------------------------
# A small blocking pymavlink client for tests (one connection to one vehicle).

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

mavlink = mavutil.mavlink


def _mav_url(url: str) -> str:
    for scheme, rep in (("udpin://", "udpin:"), ("tcp://", "tcp:"), ("udpout://", "udpout:")):
        if url.startswith(scheme):
            return rep + url[len(scheme):]
    return url


class Client:
    """pymavlink GCS (sysid 255, compid 190 by default) talking to one vehicle.

    ``recv(kind, timeout_s, pred)`` returns the next matching message or raises
    TimeoutError; ``command(cmd, *params)`` sends COMMAND_LONG and returns the ack's result.
    All other messages are kept (latest per type) in ``latest``.
    """

    def __init__(self, url: str, *, sysid: int = 255, compid: int = 190,
                 target: int = 1) -> None:
        self.conn = mavutil.mavlink_connection(_mav_url(url), source_system=sysid,
                                               source_component=compid, autoreconnect=True)
        self.mav = self.conn.mav
        self.target = target
        self.latest: dict[str, Any] = {}
        self.statustexts: list[str] = []

    def close(self) -> None:
        self.conn.close()

    def _poll(self, timeout_s: float) -> Any:
        m = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if m is not None:
            t = m.get_type()
            self.latest[t] = m
            if t == "STATUSTEXT":
                self.statustexts.append(m.text)
        return m

    def recv(self, kind: str | tuple[str, ...], timeout_s: float = 10.0,
             pred: Any = None) -> Any:
        kinds = (kind,) if isinstance(kind, str) else kind
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self._poll(min(0.2, max(0.01, deadline - time.monotonic())))
            if m is None or m.get_type() not in kinds:
                continue
            if m.get_srcSystem() != self.target:
                continue
            if pred is None or pred(m):
                return m
        raise TimeoutError(f"no {kinds} within {timeout_s} s")

    def wait_text(self, fragment: str, timeout_s: float = 5.0) -> str:
        """A STATUSTEXT containing ``fragment``, already received or arriving within timeout."""
        for t in self.statustexts:
            if fragment in t:
                return t
        return self.recv("STATUSTEXT", timeout_s, lambda m: fragment in m.text).text

    def pump(self, wall_s: float) -> None:
        """Read (and keep the latest of) everything for ``wall_s`` seconds."""
        deadline = time.monotonic() + wall_s
        while time.monotonic() < deadline:
            self._poll(min(0.05, max(0.001, deadline - time.monotonic())))

    def heartbeat(self) -> None:
        self.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def command(self, cmd: int, *params: float, target: int | None = None, compid: int = 1,
                timeout_s: float = 5.0) -> int:
        p = [*params, *([0.0] * (7 - len(params)))]
        self.mav.command_long_send(target if target is not None else self.target, compid,
                                   cmd, 0, *p)
        ack = self.recv("COMMAND_ACK", timeout_s, lambda m: m.command == cmd)
        return ack.result

    def set_mode_px4(self, main: int, sub: int = 0) -> int:
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, main, sub)

    def set_mode_apm(self, number: int) -> int:
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, number)

    def setpoint(self, *, type_mask: int, pos: tuple = (0, 0, 0), vel: tuple = (0, 0, 0),
                 acc: tuple = (0, 0, 0), target: int | None = None) -> None:
        self.mav.set_position_target_local_ned_send(
            0, target if target is not None else self.target, 1, mavlink.MAV_FRAME_LOCAL_NED,
            type_mask, *pos, *vel, *acc, 0, 0)

    def wait_armable(self, timeout_s: float = 30.0) -> None:
        self.recv("SYS_STATUS", timeout_s,
                  lambda m: m.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK)

    def request_interval(self, msgid: int, hz: float) -> int:
        return self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, 1e6 / hz)


ACCEL_ONLY = 0x0C3F     # 3135
VEL_ONLY = 0x0DC7       # 3527
VEL_ACCEL = 0x0C07      # 3079
POS_VEL_ACCEL = 0x0C00  # 3072
POS_ONLY = 0x0DF8

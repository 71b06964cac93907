"""Start the bundled emulator (``sim-bridge``) as a separate process, for ``demo`` and tests.

Why a process and not an import: the emulator is the independent check of the station, it must
share no code with ``gcs_formation`` (not even a Python interpreter), exactly like a SITL.

``EmulatorProcess`` writes a fleet YAML that places every vehicle's home on its scenario start
slot (so each takes off vertically into its slot), starts ``python -m sim_bridge --fleet FILE``,
waits for its ``sim-bridge: ready`` line and stops it with SIGINT on exit (its stats table goes



"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from gcs_formation.errors import GcsError


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port the OS says is free now (UDP by default)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_tcp_base(n: int, tries: int = 50) -> int:
    """A base port such that base + 10·i is free for every i < n (TCP)."""
    for _ in range(tries):
        base = free_port(socket.SOCK_STREAM)
        if base + 10 * n > 65000:
            continue
        ok = True
        for i in range(1, n):
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                try:
                    s.bind(("127.0.0.1", base + 10 * i))
                except OSError:
                    ok = False
                    break
        if ok:
            return base
    raise GcsError("no free TCP port range for the emulator")


def fleet_for(names: list[str], starts_m: np.ndarray, *, autopilot: str,
              home: tuple[float, float, float], udp_ports: list[int] | None = None,
              tcp_base: int | None = None, speedup: float = 1.0, model: str = "calibrated",
              extra: dict[str, Any] | None = None,
              vehicle_extra: dict[int, dict[str, Any]] | None = None) -> dict[str, Any]:
    """The emulator's fleet YAML (as a dict): homes at the start slots' (east, north)."""
    vehicles = []
    for i, (name, start) in enumerate(zip(names, np.asarray(starts_m, dtype=float),
                                          strict=True)):
        v: dict[str, Any] = {"name": name, "sysid": i + 1,
                             "offset_m": [float(start[1]), float(start[0])]}  # north, east
        if autopilot == "px4":
            v["port"] = int(udp_ports[i]) if udp_ports is not None else 14540 + i
        else:
            v["port"] = int(tcp_base if tcp_base is not None else 5760) + 10 * i
        v.update((vehicle_extra or {}).get(i, {}))
        vehicles.append(v)
    fleet: dict[str, Any] = {
        "autopilot": autopilot, "home": [float(h) for h in home], "model": model,
        "link": "udp" if autopilot == "px4" else "tcp", "speedup": float(speedup),
        "vehicles": vehicles,
    }
    fleet.update(extra or {})
    return fleet


def free_udp_ports(n: int) -> list[int]:
    """``n`` distinct free UDP ports."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


def station_urls(n: int, *, autopilot: str, udp_ports: list[int] | None = None,
                 tcp_base: int | None = None) -> list[str]:
    """The URL the station uses for each vehicle of :func:`fleet_for`'s fleet."""
    if autopilot == "px4":
        ports = udp_ports if udp_ports is not None else [14540 + i for i in range(n)]
        return [f"udpin://127.0.0.1:{p}" for p in ports]
    return [f"tcp://127.0.0.1:{int(tcp_base or 5760) + 10 * i}" for i in range(n)]


def served_urls(ports: list[int], host: str = "127.0.0.1") -> list[str]:
    """The station's URL for each vehicle of a ``udp_mode: serve`` fleet (``ports`` in fleet
    order): it writes first (its HEARTBEAT), the vehicle answers and streams to it."""
    return [f"udpout://{host}:{p}" for p in ports]


class EmulatorProcess:
    """``with EmulatorProcess(fleet_dict, args=[...]) as emu: ...`` — see the module docstring.

    ``ready_timeout_s`` bounds the wait for ``sim-bridge: ready`` (real seconds). After
    entering, :attr:`ports` lists the port each vehicle bound, in fleet order (the emulator's
    ``--ports-file``): with ``udp_mode: serve`` in the fleet the emulator picks free ports
    itself and the station connects with ``udpout://`` (:func:`served_urls`), so no port is
    chosen by one process and bound by another (no race with parallel runs).
    """

    def __init__(self, fleet: dict[str, Any], *, args: list[str] | None = None,
                 ready_timeout_s: float = 60.0, workdir: str | Path | None = None,
                 truth: str | Path | None = None):
        self.fleet = fleet
        self.args = list(args or [])
        self.ready_timeout_s = ready_timeout_s
        self._tmp = tempfile.TemporaryDirectory(prefix="gcs-emu-") if workdir is None else None
        self.workdir = Path(workdir or self._tmp.name)  # type: ignore[union-attr]
        self.truth = Path(truth) if truth is not None else None
        self.proc: subprocess.Popen[str] | None = None
        self.lines: list[str] = []
        self.stats_text = ""
        self._ready = threading.Event()
        self._threads: list[threading.Thread] = []
        self.ports: list[int] = []

    def __enter__(self) -> EmulatorProcess:
        fleet_path = self.workdir / "fleet.yaml"
        # Owner-only: the fleet may carry the signing key (never on a command line, where
        # every user's `ps` would show it).
        fd = os.open(fleet_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(yaml.safe_dump(self.fleet, sort_keys=False))
        ports_path = self.workdir / "ports.json"
        cmd = [sys.executable, "-m", "sim_bridge", "--fleet", str(fleet_path),
               "--exit-with-parent", "--ports-file", str(ports_path), *self.args]
        if self.truth is not None:
            cmd += ["--truth", str(self.truth)]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        try:
            self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                         text=True, env=env, start_new_session=True)
        except OSError as exc:
            raise GcsError(f"cannot start the emulator ({' '.join(cmd[:3])}): {exc}") from exc
        t = threading.Thread(target=self._read, daemon=True, name="sim-bridge output")
        t.start()
        self._threads.append(t)
        deadline = time.monotonic() + self.ready_timeout_s
        while not self._ready.wait(0.1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                tail = "; ".join(self.lines[-3:]) or "no output"
                self.stop()
                raise GcsError(f"the emulator did not become ready ({tail})")
        import json

        self.ports = [int(r["port"]) for r in json.loads(ports_path.read_text())["vehicles"]]
        return self

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self.lines.append(line)
            if line.strip() == "sim-bridge: ready":
                self._ready.set()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()
        if self._tmp is not None:
            self._tmp.cleanup()

    def stop(self, timeout_s: float = 20.0) -> int | None:
        """SIGINT (the emulator prints its stats), then SIGKILL if it lingers."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)
        for t in self._threads:
            t.join(timeout=5)
        text = "\n".join(self.lines)
        if "sim-bridge: stats" in text:
            self.stats_text = text[text.index("sim-bridge: stats"):]
        return p.returncode

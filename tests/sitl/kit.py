"""Real PX4 SIH and ArduCopter SITL for the ``sitl`` test tier, through the shared kit.

The kit (``../shared/sitl/``, or ``$SITL_KIT``) holds the prebuilt binaries and the start /
stop scripts; nothing here changes it. :class:`SitlFleet` starts one instance per vehicle into
its own run folder, on ports picked free for this fleet, and stops exactly the pids it started
(kit stop scripts first, then SIGKILL by pid for anything left), from the fixture's finalizer
and, should that never run, from ``atexit``.

What can and cannot be kept apart on one machine (kit README §5, ``px4/start.sh``):

- ArduCopter: every port. Each vehicle is its own ``start.sh 1`` call in its own ``SITL_RUN``
  with ``SITL_EXTRA_ARGS="--base-port P --rc-in-port R --sysid S"``: arducopter's
  ``--base-port`` after the kit's ``-I0`` replaces the instance's base (SERIAL0 ``tcp:0`` is
  P, SERIAL1/2 are P+2/P+3), ``--rc-in-port`` its RC UDP port. P and R are picked free.
- PX4: only the API link's remote port (``PX4_OFFBOARD_BASE``, picked free; the GCS link is
  off, ``PX4_GCS_PORT=off``). The instance number i is the kit's loop index, and with it
  ``/tmp/px4-sock-<i>``, ``/tmp/px4_lock-<i>`` and the ports PX4 binds itself (14580+i,
  14280+i, 13030+i, 19450+i): two PX4 fleets cannot run at once on one machine. So a fleet
  holds a machine-wide lock (``flock`` on :data:`LOCK_PATH`) from start to stop: a second
  tier waits for the first instead of colliding with it.
"""

from __future__ import annotations

import atexit
import contextlib
import fcntl
import json
import math
import os
import signal
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from tests.emulator_process import port_free

REPO = Path(__file__).resolve().parents[2]
KIT = Path(os.environ.get("SITL_KIT", REPO.parent / "shared" / "sitl"))
PX4_PARAMS = REPO / "vehicles" / "px4-sih.params"
#: Every vehicle's home sits on one east-west line at CMAC, 0.00005° of longitude apart: the
#: homes ``benchmarks/sitl_flight.py --autopilot mixed`` flies (and vehicles/chevron.yaml's
#: start_m), so the tier's figures compare with the ones measured there.
CMAC = (-35.363261, 149.165230, 584.0)
LON_STEP_DEG = 0.00005
#: Seconds from start to armable (kit README §6: PX4 ~4.5 s, ArduCopter ~42 s), with margin.
BOOT_WAIT_S = {"px4": 8.0, "ardupilot": 46.0}
LOCK_PATH = Path("/tmp/gcs-formation-sitl.lock")
#: Where SITL binds its ports (every interface), so where a port must be free.
ANY_HOST = "0.0.0.0"

PX4_REL = Path("px4/PX4-Autopilot/build/px4_sitl_sih/bin/px4")
AP_REL = Path("ardupilot/build/sitl/bin/arducopter")


def kit_missing(sitl_dir: Path | None) -> str | None:
    """Why the tier cannot fly here, or None. ``sitl_dir``: an unpacked SITL_DIR, or None to
    unpack the kit's prebuilt binaries."""
    if sitl_dir is not None:
        for rel in (PX4_REL, AP_REL):
            if not (sitl_dir / rel).is_file():
                return f"SITL_DIR={sitl_dir} has no {rel} (unpack with {KIT}/prebuilt/install.sh)"
        if not KIT.is_dir():
            return f"SITL kit not found at {KIT} (set SITL_KIT)"
        return None
    if not (KIT / "prebuilt" / "install.sh").is_file():
        return f"SITL kit not found: {KIT / 'prebuilt' / 'install.sh'} missing (set SITL_KIT)"
    return None


def install(sitl_dir: Path) -> None:
    """Unpack the kit's prebuilt PX4 SIH and ArduCopter into ``sitl_dir`` (about 1 s)."""
    subprocess.run(["bash", str(KIT / "prebuilt" / "install.sh")], check=True,
                   env={**os.environ, "SITL_DIR": str(sitl_dir)},
                   stdout=subprocess.DEVNULL, timeout=120)


def read_px4_params(path: Path = PX4_PARAMS) -> dict[str, str]:
    """``NAME VALUE`` per line, ``#`` comments (the format of vehicles/px4-sih.params)."""
    out: dict[str, str] = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        words = line.split("#", 1)[0].split()
        if words:
            name, value = words
            out[name.upper()] = value
    return out


def east_of(home: tuple[float, float, float], k: int) -> tuple[float, float, float]:
    lat, lon, alt = home
    return (lat, round(lon + k * LON_STEP_DEG, 7), alt)


def home_spacing_m(home: tuple[float, float, float] = CMAC) -> float:
    return math.radians(LON_STEP_DEG) * 6378137.0 * math.cos(math.radians(home[0]))


def pick_ports(n_px4: int, n_ap: int, start: int = 41000) -> tuple[int, list[int]]:
    """A PX4 API-link base (base .. base+9 free UDP: PX4's instances >= 10 all send to base+9)
    and per ArduCopter a base P (TCP P, P+2, P+3 and UDP P+5 free), from ``start`` up in steps
    of 10, none overlapping. Free *now*: the machine lock keeps other tiers out meanwhile."""
    port, px4_base, ap = start, 0, []
    while port < 64000 and (not px4_base or len(ap) < n_ap):
        if not px4_base and n_px4:
            if all(port_free(socket.SOCK_DGRAM, port + i, ANY_HOST) for i in range(10)):
                px4_base = port
        elif (all(port_free(socket.SOCK_STREAM, port + d, ANY_HOST) for d in (0, 2, 3))
              and port_free(socket.SOCK_DGRAM, port + 5, ANY_HOST)):
            ap.append(port)
        if not n_px4:
            px4_base = -1
        port += 10
    if len(ap) < n_ap or not px4_base:
        raise RuntimeError("no free ports for the SITL fleet")
    return max(px4_base, 0), ap


@dataclass
class Vehicle:
    """One vehicle of the fleet as started on SITL."""

    name: str
    autopilot: str            # "px4" | "ardupilot"
    home: tuple[float, float, float]
    sysid: int
    port: int                 # PX4: the station's udpin port; ArduCopter: its SERIAL0 TCP port
    run_dir: Path             # the SITL_RUN of its start.sh call
    instance: int = 0         # PX4's instance number (ArduCopter: always the kit's I0)
    pid: int | None = None
    started_s: float = 0.0    # time.monotonic() of its start

    @property
    def url(self) -> str:
        if self.autopilot == "px4":
            return f"udpin://0.0.0.0:{self.port}"
        return f"tcp://127.0.0.1:{self.port}"

    @property
    def second_port(self) -> int:
        """ArduCopter's SERIAL1 (a second MAVLink client, e.g. a watcher during a link cut)."""
        return self.port + 2


@dataclass
class SitlFleet:
    """Start ``vehicles`` [(name, autopilot), ...] with the kit; :meth:`stop` always."""

    spec: list[tuple[str, str]]
    sitl_dir: Path
    run_root: Path
    px4_params: dict[str, str] = field(default_factory=dict)
    base_home: tuple[float, float, float] = CMAC
    vehicles: list[Vehicle] = field(default_factory=list)
    _lock: Any = None
    _stopped: bool = False

    # -- start ----------------------------------------------------------------------------
    def _env(self, run: Path, **extra: str) -> dict[str, str]:
        return {**os.environ, "SITL_DIR": str(self.sitl_dir), "SITL_RUN": str(run), **extra}

    def _kit(self, script: str, args: list[str], env: dict[str, str], log: Path,
             timeout: float) -> None:
        with log.open("a") as sink:
            rc = subprocess.run(["bash", str(KIT / script), *args], env=env, stdout=sink,
                                stderr=subprocess.STDOUT, timeout=timeout).returncode
        if rc != 0:
            raise RuntimeError(f"{script} {' '.join(args)} exited {rc}: "
                               + log.read_text(errors="replace")[-1500:])

    def start(self) -> SitlFleet:
        self.run_root.mkdir(parents=True, exist_ok=True)
        # Held until stop(): PX4's instance numbers are machine-wide (module docstring).
        self._lock = LOCK_PATH.open("a")
        fcntl.flock(self._lock, fcntl.LOCK_EX)
        atexit.register(self.stop)
        try:
            self._start()
        except BaseException:
            self.stop()
            raise
        return self

    def _start(self) -> None:
        n_px4 = sum(1 for _, ap in self.spec if ap == "px4")
        n_ap = len(self.spec) - n_px4
        px4_base, ap_ports = pick_ports(n_px4, n_ap)
        nice = "-10" if os.geteuid() == 0 else "0"   # a real vehicle has its own CPU
        px4_run = self.run_root / "px4"
        log = self.run_root / "kit.log"
        i_px4 = i_ap = 0
        for k, (name, ap) in enumerate(self.spec):
            home = east_of(self.base_home, k)
            if ap == "px4":
                v = Vehicle(name, ap, home, sysid=i_px4 + 1, port=px4_base + i_px4,
                            run_dir=px4_run, instance=i_px4)
                # start.sh N skips the instances already running and starts instance N-1 at
                # PX4_HOME (spacing 0): one call per vehicle puts each home where we want it.
                env = self._env(px4_run, PX4_FRESH="1", PX4_HOME_LAT=f"{home[0]:.7f}",
                                PX4_HOME_LON=f"{home[1]:.7f}", PX4_HOME_ALT=f"{home[2]:.2f}",
                                PX4_HOME_SPACING_M="0", PX4_GCS_PORT="off",
                                PX4_OFFBOARD_BASE=str(px4_base), PX4_NICE=nice,
                                **{f"PX4_PARAM_{p}": val for p, val in self.px4_params.items()})
                self.vehicles.append(v)
                v.started_s = time.monotonic()
                self._kit("px4/start.sh", [str(i_px4 + 1)], env, log, timeout=120)
                v.pid = int((px4_run / "px4" / f"I{i_px4}" / "px4.pid").read_text())
                i_px4 += 1
            else:
                port = ap_ports[i_ap]
                run = self.run_root / f"ap{i_ap}"
                v = Vehicle(name, ap, home, sysid=n_px4 + i_ap + 1, port=port, run_dir=run)
                env = self._env(run, SITL_HOME_LAT=f"{home[0]:.7f}",
                                SITL_HOME_LON=f"{home[1]:.7f}", SITL_HOME_ALT=f"{home[2]:.1f}",
                                SITL_HOME_HDG="0", SITL_NICE=nice,
                                SITL_EXTRA_ARGS=f"--base-port {port} --rc-in-port {port + 5} "
                                                f"--sysid {v.sysid}")
                self.vehicles.append(v)
                v.started_s = time.monotonic()
                self._kit("ardupilot/start.sh", ["1"], env, log, timeout=60)
                v.pid = int((run / "ardupilot" / "I0" / "pid").read_text())
                i_ap += 1

    def wait_armable(self) -> None:
        left = max(v.started_s + BOOT_WAIT_S[v.autopilot] for v in self.vehicles) \
            - time.monotonic()
        if left > 0:
            time.sleep(left)

    # -- stop -----------------------------------------------------------------------------
    def alive(self) -> list[int]:
        """Pids of this fleet's SITL processes still running."""
        out = []
        for v in self.vehicles:
            if v.pid is not None and _is_binary(v.pid, self.sitl_dir / (
                    PX4_REL if v.autopilot == "px4" else AP_REL)):
                out.append(v.pid)
        return out

    def stop(self) -> None:
        """Stop every instance of this fleet: the kit's stop scripts on its own run folders,
        then SIGKILL by pid whatever is left. Idempotent; never touches another's process."""
        if self._stopped:
            return
        self._stopped = True
        log = self.run_root / "kit.log"
        runs = {(v.run_dir, v.autopilot) for v in self.vehicles}
        for run, ap in sorted(runs):
            script = "px4/stop.sh" if ap == "px4" else "ardupilot/stop.sh"
            with contextlib.suppress(Exception), log.open("a") as sink:
                subprocess.run(["bash", str(KIT / script)], env=self._env(run), stdout=sink,
                               stderr=subprocess.STDOUT, timeout=60)
        for pid in self.alive():
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
        if self._lock is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._lock, fcntl.LOCK_UN)
                self._lock.close()
        with contextlib.suppress(Exception):
            atexit.unregister(self.stop)


def _is_binary(pid: int, binary: Path) -> bool:
    try:
        return os.path.realpath(f"/proc/{pid}/exe") == os.path.realpath(binary)
    except OSError:
        return False


# -- flight files ---------------------------------------------------------------------------
def flight_yaml(src: Path | dict[str, Any], vehicles: list[Vehicle], *,
                urls: list[str] | None = None, sysids: list[int] | None = None,
                **overrides: Any) -> dict[str, Any]:
    """The flight file as flown on ``vehicles``: url, sysid, autopilot per vehicle, the
    origin at vehicle 0's home, starts on the homes (what benchmarks/sitl_flight.py flies);
    ``overrides`` replace top-level keys (``leader=...``, ``safety=...``)."""
    raw = (yaml.safe_load(src.read_text(encoding="utf-8")) if isinstance(src, Path)
           else yaml.safe_load(yaml.safe_dump(src)))
    lat, lon, alt = vehicles[0].home
    raw["origin"] = {"lat_deg": lat, "lon_deg": lon, "alt_m": alt}
    spacing = home_spacing_m(vehicles[0].home)
    for k, (entry, v) in enumerate(zip(raw["vehicles"], vehicles, strict=True)):
        entry["url"] = urls[k] if urls is not None else v.url
        entry["sysid"] = sysids[k] if sysids is not None else v.sysid
        entry["autopilot"] = v.autopilot
        entry["start_m"] = [round(k * spacing, 3), 0.0, 0.0]
    station = dict(raw.get("station") or {})
    station["connect_timeout_s"] = max(float(station.get("connect_timeout_s", 30)), 90.0)
    raw["station"] = station
    raw.update(overrides)
    return raw


def emulator_fleet(vehicles: list[Vehicle], udp_ports: list[int], tcp_ports: list[int],
                   px4_params: dict[str, str], noise: str = "sitl") -> tuple[dict[str, Any],
                                                                           list[str]]:
    """The same fleet for ``sim-bridge``: one emulated vehicle per SITL vehicle, same home,
    same personality; PX4 vehicles boot with the file's MPC_XY_* gains (the parameters the
    emulator has; the EKF2 ones are what ``noise: sitl`` stands for). Returns the fleet and
    the station's urls."""
    gains = {k: float(v) for k, v in px4_params.items() if k.startswith("MPC_XY_")}
    entries, urls = [], []
    ui = ti = 0
    for k, v in enumerate(vehicles):
        if v.autopilot == "px4":
            port, ui = udp_ports[ui], ui + 1
            url = f"udpin://127.0.0.1:{port}"
        else:
            port, ti = tcp_ports[ti], ti + 1
            url = f"tcp://127.0.0.1:{port}"
        e: dict[str, Any] = {"name": v.name, "sysid": k + 1, "autopilot": v.autopilot,
                             "link": "udp" if v.autopilot == "px4" else "tcp", "port": port,
                             "home": list(v.home)}
        if v.autopilot == "px4" and gains:
            e["params"] = gains
        entries.append(e)
        urls.append(url)
    fleet = {"autopilot": vehicles[0].autopilot, "model": "calibrated", "ready_after_s": 2.0,
             "noise": noise, "vehicles": entries}
    return fleet, urls


def free_ports(kind: int, n: int) -> list[int]:
    """``n`` distinct ports free right now (bound to 0 by the OS, then released)."""
    socks, out = [], []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, kind)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
            out.append(s.getsockname()[1])
    finally:
        for s in socks:
            s.close()
    return out


#: One line per flight, printed in the terminal summary (tests/sitl/conftest.py).
FIGURES: list[str] = []


def figures_line(label: str, f: Flight, **extra: Any) -> str:
    """The flight's figures on one line (for the CI log), also appended to :data:`FIGURES`."""
    r = f.report

    def num(key: str, fmt: str = ".3f") -> str:
        v = r.get(key)
        return "-" if v is None else format(float(v), fmt)

    line = (f"{label}: post-avoidance {num('post_avoidance_error_mean_m')} m, "
            f"min separation {num('min_separation_m', '.2f')} m, collisions "
            f"{r.get('collisions', '-')}, clearance {num('min_obstacle_clearance_m', '.2f')} m, "
            f"peak speed {num('peak_speed_mps', '.2f')} m/s, landed+disarmed "
            f"{len(f.landed_disarmed())}/{len(f.vehicles())}, exit {f.returncode}, "
            f"wall {f.wall_s:.0f} s")
    for k, v in extra.items():
        line += f", {k.replace('_', ' ')} {v}"
    FIGURES.append(line)
    return line


# -- the product's entry points -------------------------------------------------------------
PYTHON = os.environ.get("PYTHON", "python3")


@dataclass
class Flight:
    """What one ``gcs-formation fly`` left: exit status, report, its output lines."""

    label: str
    returncode: int
    report: dict[str, Any]
    lines: list[str]
    wall_s: float
    out: Path

    def vehicles(self) -> list[dict[str, Any]]:
        return list(self.report.get("run", {}).get("vehicles", []))

    def landed_disarmed(self) -> list[str]:
        return [str(r.get("vehicle")) for r in self.vehicles()
                if r.get("landed") == "on_ground" and not r.get("armed")]


def fly(flight: dict[str, Any], out: Path, label: str, *, hold_s: float = 5.0,
        timeout_s: float = 600.0, on_line: Any = None, extra: tuple[str, ...] = (),
        cancel: Any = None) -> Flight:
    """``python3 -m gcs_formation fly`` on ``flight`` (written to ``out/label.yaml``); every
    output line goes to ``out/label-fly.log`` and to ``on_line(line)`` as it comes. Past
    ``timeout_s``, or once ``cancel`` (a threading.Event) is set, it gets SIGINT (the station
    then lands what is airborne), SIGKILL 60 s later."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{label}.yaml"
    path.write_text(yaml.safe_dump(flight, sort_keys=False))
    report = out / f"{label}-report.json"
    cmd = [PYTHON, "-m", "gcs_formation", "fly", str(path), "--no-table", "--report",
           str(report), "--log", str(out / f"{label}-log.npz"), "--tlog",
           str(out / f"{label}.tlog"), "--hold", f"{hold_s:g}", *extra]
    t0 = time.monotonic()
    lines: list[str] = []
    with (out / f"{label}-fly.log").open("w") as sink, subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
            env={**os.environ, "PYTHONUNBUFFERED": "1"}) as p:
        assert p.stdout is not None
        deadline = t0 + timeout_s
        try:
            for line in p.stdout:
                lines.append(line.rstrip("\n"))
                sink.write(line)
                sink.flush()
                if on_line is not None:
                    on_line(line.rstrip("\n"))
                if time.monotonic() > deadline or (cancel is not None and cancel.is_set()):
                    break
        finally:
            if p.poll() is None:
                # SIGINT first: the station then lands what is airborne.
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    p.kill()
            rc = p.wait()
    rep = json.loads(report.read_text()) if report.is_file() else {}
    return Flight(label, rc, rep, lines, time.monotonic() - t0, out)


class SimBridge:
    """``python3 -m sim_bridge --fleet FILE`` until :meth:`stop` (SIGINT, then SIGKILL)."""

    def __init__(self, fleet: dict[str, Any], out: Path):
        out.mkdir(parents=True, exist_ok=True)
        path = out / "emulator-fleet.yaml"
        path.write_text(yaml.safe_dump(fleet, sort_keys=False))
        self.log = out / "sim-bridge.log"
        self._sink = self.log.open("w")
        self.proc = subprocess.Popen([PYTHON, "-m", "sim_bridge", "--fleet", str(path),
                                      "--exit-with-parent"], stdout=self._sink,
                                     stderr=subprocess.STDOUT, text=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        deadline = time.monotonic() + 60
        while "sim-bridge: ready" not in self.log.read_text(errors="replace"):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError("sim-bridge did not become ready: "
                                   + self.log.read_text(errors="replace")[-1500:])
            time.sleep(0.1)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._sink.close()

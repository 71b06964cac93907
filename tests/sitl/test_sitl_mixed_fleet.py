"""A mixed fleet on real autopilots: 3 PX4 SIH + 2 ArduCopter SITL, through the real CLI.

One fleet for the whole module (ArduCopter is armable only ~42 s after its start), flown in
file order:

1. ``vehicles/chevron.yaml`` take-off to landing (``gcs-formation fly``), while the emulator
   flies the same file beside it (``sim-bridge``, same homes and personalities, started with
   the fleet so that its flight overlaps SITL's boot wait);
2. the emulator's figures against SITL's;
3. the operator path: ``gcs-formation run`` driven by status, arm, takeoff, start, stop, land;
4. a link cut: the fleet flies back south through the obstacles, one ArduCopter's link goes
   through a TCP relay that is cut mid-flight; its own failsafe lands it (watched on its
   second MAVLink port), the others hold and land by the station's policy, nothing collides.

Bars: ``docs/sitl.md`` ("The SITL table", mixed fleet, 2026-12-17; and this tier's own
runs, "The SITL test tier"), with margin; each constant names its measured figures.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests.sitl import kit
from tests.tcp_relay import TcpRelay

pytestmark = pytest.mark.timeout(900)

SPEC = [("left2", "px4"), ("left1", "px4"), ("leader", "px4"),
        ("right1", "ardupilot"), ("right2", "ardupilot")]
CHEVRON = kit.REPO / "vehicles" / "chevron.yaml"
HOLD_S = 5.0
#: The chevron arrives after 128 s of formation flight (every run so far): a loop that never
#: gets there lands at 200 s instead of the station's default 400 s, and fails on arrival.
MAX_DURATION = ("--max-duration", "200")

#: Measured on the mixed chevron (docs/sitl.md, 2026-12-17, hold 20 s): post-avoidance
#: 0.115-0.136 m; the bar of the SITL table is 0.10 m for ArduCopter alone, PX4 SIH's
#: estimator keeps the mixed fleet above it, so the tier's bar is 0.20 m.
POST_AVOIDANCE_MAX_M = 0.20
#: Measured 1.34-1.42 m; the SITL table's bar.
CLEARANCE_MIN_M = 1.0
#: Measured 3.6-4.1 m/s; the SITL table's bar (the file's 5 m/s cap + 10 %).
PEAK_SPEED_MAX_MPS = 5.5
#: The emulator against SITL (the issue's bar): within 30 % or 0.03 m.
EMULATOR_REL, EMULATOR_ABS_M = 0.30, 0.03


def _collision_distance() -> float:
    return float(yaml.safe_load(CHEVRON.read_text())["limits"]["collision_distance_m"])


@pytest.fixture(scope="module")
def out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("sitl-mixed")


@pytest.fixture(scope="module")
def fleet(sitl_dir: Path, sitl_run_root: Path) -> Iterator[kit.SitlFleet]:
    f = kit.SitlFleet(SPEC, sitl_dir, sitl_run_root / "mixed", px4_params=kit.read_px4_params())
    f.start()
    try:
        yield f
    finally:
        f.stop()
    assert f.alive() == [], f"SITL processes left after stop: {f.alive()}"


@pytest.fixture(scope="module")
def emulator_flight(fleet: kit.SitlFleet, out: Path
                    ) -> Iterator[concurrent.futures.Future[kit.Flight]]:
    """The emulator's chevron, started at once (it flies while SITL boots and flies)."""
    pool = concurrent.futures.ThreadPoolExecutor(1)
    cancel = threading.Event()   # set at teardown: a module that failed early waits for nothing

    def run() -> kit.Flight:
        n_px4 = sum(1 for v in fleet.vehicles if v.autopilot == "px4")
        fleet_doc, urls = kit.emulator_fleet(
            fleet.vehicles, kit.free_ports(socket.SOCK_DGRAM, n_px4),
            kit.free_ports(socket.SOCK_STREAM, len(fleet.vehicles) - n_px4), fleet.px4_params)
        sb = kit.SimBridge(fleet_doc, out / "emulator")
        try:
            flight = kit.flight_yaml(CHEVRON, fleet.vehicles, urls=urls,
                                     sysids=list(range(1, len(urls) + 1)))
            return kit.fly(flight, out / "emulator", "emulator", hold_s=HOLD_S,
                           extra=MAX_DURATION, cancel=cancel)
        finally:
            sb.stop()

    fut = pool.submit(run)
    yield fut
    cancel.set()
    concurrent.futures.wait([fut], timeout=120)
    pool.shutdown(wait=False, cancel_futures=True)


@pytest.fixture(scope="module")
def flown() -> dict[str, kit.Flight]:
    """Flights of this module by label, for the tests that compare them."""
    return {}


def _leader_now(fleet: kit.SitlFleet, flown: dict[str, kit.Flight]) -> list[float]:
    """Where the leader stands (plan view, the flight files' frame): the last sample of the
    module's last flight, else its home (so each test also runs alone, ``-k``)."""
    for label in ("cut", "operator", "sitl"):
        f = flown.get(label)
        log = None if f is None else f.out / f"{f.label}-log.npz"
        if log is not None and log.is_file():
            d = np.load(log)
            k = [str(x) for x in d["names"]].index("leader")
            x, y = d["positions_m"][-1, k, :2]
            return [round(float(x), 2), round(float(y), 2), 0.0]
    k = [v.name for v in fleet.vehicles].index("leader")
    return [round(k * kit.home_spacing_m(), 2), 0.0, 0.0]


def _metrics_ok(f: kit.Flight, label: str) -> None:
    r = f.report
    assert r, f"{label}: no report (exit {f.returncode}); last lines:\n" + "\n".join(f.lines[-30:])
    assert f.returncode == 0, f"{label}: fly exited {f.returncode}:\n" + "\n".join(f.lines[-30:])
    cd = _collision_distance()
    assert r["collisions"] == 0, f"{label}: {r['collisions']} pairs closer than {cd} m"
    assert r["min_separation_m"] > cd, r["min_separation_m"]
    assert r["min_obstacle_clearance_m"] >= CLEARANCE_MIN_M, r["min_obstacle_clearance_m"]
    assert r["peak_speed_mps"] <= PEAK_SPEED_MAX_MPS, r["peak_speed_mps"]
    names = [n for n, _ in SPEC]
    assert sorted(f.landed_disarmed()) == sorted(names), f.vehicles()


def test_mixed_fleet_flies_the_chevron_take_off_to_landing(
        fleet: kit.SitlFleet, emulator_flight: concurrent.futures.Future[kit.Flight],
        out: Path, flown: dict[str, kit.Flight]) -> None:
    fleet.wait_armable()
    f = kit.fly(kit.flight_yaml(CHEVRON, fleet.vehicles), out / "sitl", "sitl", hold_s=HOLD_S,
                extra=MAX_DURATION)
    flown["sitl"] = f
    kit.figures_line("SITL mixed chevron (3 PX4 SIH + 2 ArduCopter)", f)
    _metrics_ok(f, "SITL")
    assert f.report["arrival_time_s"] is not None, "the formation never arrived"
    post = f.report["post_avoidance_error_mean_m"]
    assert post is not None and post <= POST_AVOIDANCE_MAX_M, post


def _compare(key: str, sitl: kit.Flight, emu: kit.Flight) -> None:
    s, e = sitl.report[key], emu.report[key]
    assert s is not None and e is not None, (key, s, e)
    assert abs(e - s) <= max(EMULATOR_REL * abs(s), EMULATOR_ABS_M), (
        f"{key}: emulator {e:.3f} against SITL {s:.3f} "
        f"(bar: 30 % = {EMULATOR_REL * abs(s):.3f} or {EMULATOR_ABS_M} m)")


def _both(emulator_flight: concurrent.futures.Future[kit.Flight],
          flown: dict[str, kit.Flight]) -> tuple[kit.Flight, kit.Flight]:
    emu = flown.get("emulator")
    if emu is None:
        emu = flown["emulator"] = emulator_flight.result(timeout=400)
        kit.figures_line("emulator mixed chevron (beside SITL)", emu)
        _metrics_ok(emu, "emulator")
    sitl = flown.get("sitl")
    assert sitl is not None and sitl.report, "no SITL flight to compare with"
    return sitl, emu


def test_emulator_beside_it_predicts_separation_and_clearance(
        emulator_flight: concurrent.futures.Future[kit.Flight],
        flown: dict[str, kit.Flight]) -> None:
    sitl, emu = _both(emulator_flight, flown)
    for key in ("min_separation_m", "min_obstacle_clearance_m"):
        _compare(key, sitl, emu)


@pytest.mark.xfail(strict=False, reason=(
    "issue 28: since the safety filter and the overshoot-derived command speed (2026-12-25) "
    "real SITL flies this file at 0.073-0.074 m (was 0.117-0.129 m) while the emulator's "
    "figure varies run to run, 0.068-0.118 m on the same code: it passes or fails by chance "
    "until the emulator's PX4 SIH noise model is refitted (docs/sitl.md)"))
def test_emulator_beside_it_predicts_the_post_avoidance_error(
        emulator_flight: concurrent.futures.Future[kit.Flight],
        flown: dict[str, kit.Flight]) -> None:
    sitl, emu = _both(emulator_flight, flown)
    _compare("post_avoidance_error_mean_m", sitl, emu)


# -- the operator path ---------------------------------------------------------------------
def _cli(*args: str, socket_path: Path, timeout: float = 150) -> subprocess.CompletedProcess:
    return subprocess.run([kit.PYTHON, "-m", "gcs_formation", *args, "--socket",
                           str(socket_path)], capture_output=True, text=True, timeout=timeout)


def _answered_ok(p: subprocess.CompletedProcess, names: list[str], what: str) -> None:
    assert p.returncode == 0, f"{what}: exit {p.returncode}: {p.stdout} {p.stderr}"
    for n in names:
        assert any(line.startswith(f"{n}: ok") for line in p.stdout.splitlines()), (
            f"{what}: no 'ok' line for {n}: {p.stdout}")


def test_operator_path_run_driven_by_every_command(fleet: kit.SitlFleet, out: Path,
                                                   flown: dict[str, kit.Flight]) -> None:
    """``run`` against SITL; status, arm, takeoff, start, stop, land each answered."""
    fleet.wait_armable()
    # No mode reset: the vehicles are where the chevron's landing left them (PX4 OFFBOARD or
    # AUTO.LAND, ArduCopter LAND, none armable), and the station must arm them from there.
    # From where the chevron left the fleet (its target), a short leg south, no obstacles.
    here = _leader_now(fleet, flown)
    flight = kit.flight_yaml(CHEVRON, fleet.vehicles,
                             leader={"start_m": here, "target_m": [here[0], here[1] - 3, 0.0]},
                             obstacles=[])
    d = out / "operator"
    d.mkdir(parents=True, exist_ok=True)
    path = d / "operator.yaml"
    path.write_text(yaml.safe_dump(flight, sort_keys=False))
    sock = Path(f"/tmp/gcs-formation-sitl-{os.getpid()}.sock")
    names = [n for n, _ in SPEC]
    t0 = time.monotonic()
    with (d / "run.log").open("w") as log:
        run = subprocess.Popen([kit.PYTHON, "-m", "gcs_formation", "run", str(path), "--socket",
                                str(sock), "--no-table", "--tlog", str(d / "run.tlog")],
                               stdout=log, stderr=subprocess.STDOUT,
                               env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            deadline = time.monotonic() + 120
            while True:
                st = _cli("status", "--json", socket_path=sock, timeout=30)
                if st.returncode == 0:
                    break
                assert run.poll() is None, (d / "run.log").read_text()[-2000:]
                assert time.monotonic() < deadline, f"no station answered: {st.stderr}"
                time.sleep(1)
            status = json.loads(st.stdout)
            assert status["ok"] and status["status"]["state"] == "connected", status
            assert sorted(r["vehicle"] for r in status["status"]["vehicles"]) == sorted(names)
            steps: dict[str, float] = {}
            for cmd in ("arm", "takeoff", "start"):
                t = time.monotonic()
                _answered_ok(_cli(cmd, socket_path=sock), names, cmd)
                steps[cmd] = time.monotonic() - t
            time.sleep(6)   # the formation flies toward its target
            st = _cli("status", "--json", socket_path=sock)
            assert st.returncode == 0 and json.loads(st.stdout)["status"]["state"] in (
                "assembling", "formation"), st.stdout[:2000]
            for cmd, then in (("stop", ("holding",)), ("land", ("landing", "landed"))):
                t = time.monotonic()
                _answered_ok(_cli(cmd, socket_path=sock), names, cmd)
                steps[cmd] = time.monotonic() - t
                st = _cli("status", "--json", socket_path=sock)
                state = json.loads(st.stdout)["status"]["state"] if st.returncode == 0 else None
                assert state in then, f"after {cmd}: station state {state!r}, not {then}"
            deadline = time.monotonic() + 90
            while True:
                st = _cli("status", "--json", socket_path=sock)
                assert st.returncode == 0, st.stderr
                rows = json.loads(st.stdout)["status"]["vehicles"]
                down = [r["vehicle"] for r in rows
                        if r.get("landed") == "on_ground" and not r.get("armed")]
                if sorted(down) == sorted(names):
                    break
                assert time.monotonic() < deadline, f"not all landed and disarmed: {rows}"
                time.sleep(2)
        finally:
            if run.poll() is None:
                run.send_signal(signal.SIGINT)
                try:
                    run.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    run.kill()
                    run.wait()
    assert run.returncode in (0, 130), (d / "run.log").read_text()[-2000:]
    flown["operator"] = kit.Flight("run", run.returncode, {}, [], time.monotonic() - t0, d)
    kit.FIGURES.append("SITL operator path (run + status/arm/takeoff/start/stop/land): "
                       + ", ".join(f"{k} {v:.1f} s" for k, v in steps.items())
                       + f", all 5 landed+disarmed, wall {time.monotonic() - t0:.0f} s")


# -- a link cut on real SITL ---------------------------------------------------------------
class Watch(threading.Thread):
    """A second client on an ArduCopter's SERIAL1: every HEARTBEAT (mode, armed) and
    GLOBAL_POSITION_INT with the monotonic time it came; sysid 254 sends no heartbeat, so it
    is not the station (MAV_GCS_SYSID 255) to the GCS failsafe."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil
        self.conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=254,
                                               source_component=191)
        self.beats: list[tuple[float, int, bool]] = []
        self.positions: list[tuple[float, float, float, float]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        m = self.conn.mav
        last_req = 0.0
        while not self.stop.is_set():
            if time.monotonic() - last_req > 5:
                # Rates are per port; GLOBAL_POSITION_INT (33) at 10 Hz.
                m.command_long_send(self.conn.target_system or 0, 1, 511, 0, 33, 100000,
                                    0, 0, 0, 0, 0)
                last_req = time.monotonic()
            msg = self.conn.recv_match(type=["HEARTBEAT", "GLOBAL_POSITION_INT"],
                                       blocking=True, timeout=0.5)
            if msg is None or msg.get_srcComponent() != 1:
                continue
            now = time.monotonic()
            if msg.get_type() == "HEARTBEAT":
                self.beats.append((now, int(msg.custom_mode), bool(msg.base_mode & 0x80)))
            else:
                self.positions.append((now, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3))
        self.conn.close()


def test_link_cut_mid_flight_fails_safe_and_nothing_collides(
        fleet: kit.SitlFleet, out: Path, flown: dict[str, kit.Flight]) -> None:
    fleet.wait_armable()
    cut_name = "right2"
    cut = next(v for v in fleet.vehicles if v.name == cut_name)
    d = out / "cut"
    watch = Watch(cut.second_port)
    watch.start()
    cut_at: list[float] = []
    with TcpRelay([cut.port]) as relay:
        urls = [f"tcp://127.0.0.1:{relay.station_ports[0]}" if v is cut else v.url
                for v in fleet.vehicles]
        # Back south through both obstacles from where the operator path left the fleet;
        # the vehicles' own GCS-loss failsafe set to land before take-off.
        here = _leader_now(fleet, flown)
        back = -32.0 if here[1] > 20 else 32.0
        flight = kit.flight_yaml(CHEVRON, fleet.vehicles, urls=urls,
                                 leader={"start_m": here,
                                         "target_m": [here[0], here[1] + back, 0.0]},
                                 safety={"lost_link_failsafe": "land"})

        def on_line(line: str) -> None:
            # Mid-flight: ten seconds after the reference is released.
            if "t+10s:" in line and not cut_at:
                relay.__exit__(None, None, None)
                cut_at.append(time.monotonic())

        f = kit.fly(flight, d, "cut", hold_s=HOLD_S, on_line=on_line, timeout_s=400)
        flown["cut"] = f
    # The cut vehicle, seen on its own port: LAND (mode 9) by FS_GCS, then disarmed.
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if cut_at and any(t > cut_at[0] and not armed for t, _, armed in watch.beats):
            break
        time.sleep(1)
    watch.stop.set()
    watch.join(timeout=5)
    assert cut_at, "the flight never reached t+10s:\n" + "\n".join(f.lines[-30:])
    t_cut = cut_at[0]
    land = [t - t_cut for t, mode, _ in watch.beats if t > t_cut and mode == 9]
    disarm = [t - t_cut for t, _, armed in watch.beats if t > t_cut and not armed]
    assert land, f"{cut_name} never switched to LAND after the cut: {watch.beats[-5:]}"
    assert disarm, f"{cut_name} never disarmed after the cut: {watch.beats[-5:]}"
    assert land[0] <= 12.0, f"{cut_name} landed by its failsafe only {land[0]:.1f} s after"

    r = f.report
    assert r, f"no report (exit {f.returncode}):\n" + "\n".join(f.lines[-30:])
    stale = [e.get("vehicle") for e in r.get("link", {}).get("stale_events", [])]
    assert stale == [cut_name], f"stale events: {r.get('link', {}).get('stale_events')}"
    others = sorted(n for n, _ in SPEC if n != cut_name)
    assert sorted(n for n in f.landed_disarmed() if n != cut_name) == others, f.vehicles()
    cd = _collision_distance()
    assert r["collisions"] == 0 and r["min_separation_m"] > cd, (r["collisions"],
                                                                 r["min_separation_m"])
    # After the cut the station no longer sees the cut vehicle: its own track (SERIAL1)
    # against the others' (the station's log) from the cut to the end. Not aligned in time,
    # so the nearest pair over any two instants: a lower bound of the true separation.
    sep = _min_sep_after_cut(f, watch, t_cut, cut_name)
    assert sep > cd, f"{cut_name}'s track came {sep:.2f} m from another vehicle's"
    kit.figures_line(f"SITL link cut ({cut_name}, ArduCopter, at t+10s)", f,
                     FS_GCS_LAND_after=f"{land[0]:.1f} s", disarmed_after=f"{disarm[0]:.1f} s",
                     cut_track_min_distance=f"{sep:.2f} m")


def _min_sep_after_cut(f: kit.Flight, watch: Watch, t_cut: float, cut_name: str) -> float:
    import pymap3d

    flight = yaml.safe_load((f.out / f"{f.label}.yaml").read_text())
    o = flight["origin"]
    lat0, lon0, alt0 = o["lat_deg"], o["lon_deg"], o["alt_m"]
    track = np.array([pymap3d.geodetic2enu(lat, lon, alt, lat0, lon0, alt0)
                      for t, lat, lon, alt in watch.positions if t >= t_cut - 1.0])
    assert len(track), "no position of the cut vehicle after the cut"
    log = np.load(f.out / f"{f.label}-log.npz")
    names = [str(x) for x in log["names"]]
    times, pos = log["times_s"], log["positions_m"]
    # The cut in the log's own time: the first tick the cut vehicle is out of the formation
    # (its stale event) after it was in.
    active = log["active"][:, names.index(cut_name)].astype(bool)
    first_in = int(np.argmax(active))
    out_at = first_in + int(np.argmin(active[first_in:]))
    assert not active[out_at], "the cut vehicle never left the formation in the log"
    keep = times >= times[out_at] - 1.0
    start_alt = float(f.report.get("settings", {}).get("start_alt_m", 5.0))
    best = np.inf
    for k, n in enumerate(names):
        if n == cut_name:
            continue
        other = pos[keep, k, :] + np.array([0.0, 0.0, start_alt])
        dist = np.linalg.norm(track[:, None, :] - other[None, :, :], axis=2)
        best = min(best, float(dist.min()))
    return best


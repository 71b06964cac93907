"""``gcs-formation demo --distributed``: the demo flown by one agent process per vehicle.

Starts the emulator, a local mosquitto (password file, ACL: each agent writes only its own
topics), optionally a second mosquitto bridged to the first (``--bridged``: every other agent
on it) and a delay relay in front of the broker (``--broker-latency-ms``), then one
``gcs-formation agent`` per vehicle; as the operator it sends signed arm, takeoff, start,
watches the agents' nav for arrival (a formation that holds while every agent is heard again
is resumed with a new start after 3 s, as an operator watching it would; at most 5 times,
each one reported), holds, lands, and merges the agents' logs into the same
report and table as the demo (``report.json``, ``plot.png`` in ``--output``; each agent's own
log and output in ``OUTPUT/agents/``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from gcs_formation.errors import GcsError
from gcs_formation.flightlog.trajectories import write_json

OPERATOR = "operator"
ARRIVE_TOL_M = 0.1
HOLD_S = 5.0
MAX_FLIGHT_S = 400.0
#: The demo's operator: a formation holding this long (station s) while every agent is heard
#: again is resumed with a signed start, at most MAX_RESUMES times (each one is reported).
RESUME_AFTER_S = 3.0
MAX_RESUMES = 5


def mqtt_section(url: str, key: Path) -> dict[str, Any]:
    """``station.mqtt`` of the agents' flight file: the broker, the operator's key, and the
    agents' broker-loss policy (land after 10 s without the broker)."""
    return {"url": url, "operators": {OPERATOR: str(key.resolve())}, "rate_hz": 5,
            "on_broker_loss": "land", "broker_loss_after_s": 10.0}


def start_proxy(target_port: int, delay_ms: float, log: Path) -> tuple[subprocess.Popen[str], int]:
    """The delay relay (``mqtt.delay_proxy``) in front of 127.0.0.1:``target_port``."""
    proc = subprocess.Popen([sys.executable, "-m", "gcs_formation.mqtt.delay_proxy",
                             "--target", f"127.0.0.1:{target_port}", "--delay-ms",
                             f"{delay_ms:g}"], stdout=subprocess.PIPE,
                            stderr=log.open("w"), text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line.startswith("delay-proxy: ready"):
        proc.kill()
        raise GcsError(f"delay proxy did not start (see {log})")
    return proc, int(line.split()[-1])


def bridge_conf(name: str, port: int, password: str) -> list[str]:
    """mosquitto ``connection`` lines: bridge every flight topic, both ways, to 127.0.0.1:port."""
    return [f"connection {name}", f"address 127.0.0.1:{port}", "remote_username bridge",
            f"remote_password {password}", f"remote_clientid {name}",
            "topic gcs-formation/# both 1", "cleansession true", "restart_timeout 1 5"]


def agent_command(flight: Path, name: str, port: int, password_file: Path, out: Path,
                  args: argparse.Namespace) -> list[str]:
    return [sys.executable, "-m", "gcs_formation", "agent", str(flight), "--vehicle", name,
            "--mqtt", f"mqtt://{name}@127.0.0.1:{port}", "--password-file",
            str(password_file), "--output", str(out), "--exit-when-landed",
            "--speedup", f"{args.speedup:g}", "--start-alt", f"{args.start_alt:g}"]


def run_distributed(args: argparse.Namespace, raw: dict[str, Any], out: Path, n: int,
                    udp_ports: list[int], tcp_base: int) -> int:
    from gcs_formation.config import load_config
    from gcs_formation.emulator import EmulatorProcess, fleet_for
    from gcs_formation.mqtt.auth import read_key_file, write_key_file
    from gcs_formation.mqtt.broker import LocalBroker

    names = [str(v["name"]) for v in raw["vehicles"]]
    agents_dir = out / "agents"
    agents_dir.mkdir(parents=True, exist_ok=True)
    for old in agents_dir.glob("*.npz"):
        old.unlink()
    say = lambda line: print(f"gcs-formation: demo: {line}", file=sys.stderr,  # noqa: E731
                             flush=True)
    with contextlib.ExitStack() as stack:
        b1 = stack.enter_context(LocalBroker(out / "mqtt", operators=[OPERATOR],
                                             dashboards=["dashboard"], agents=names,
                                             bridges=["bridge"], verbose=False))
        key_file = out / "mqtt" / "keys" / f"{OPERATOR}.key"
        write_key_file(key_file)
        raw.setdefault("station", {})["mqtt"] = mqtt_section(b1.url, key_file)
        flight = out / "flight.yaml"
        flight.write_text(yaml.safe_dump(raw, sort_keys=False))
        config = load_config(flight)
        port_of = {nm: b1.port for nm in names}
        pw_of = {nm: b1.password_file(nm) for nm in names}
        if args.bridged:
            b2 = stack.enter_context(LocalBroker(
                out / "mqtt2", operators=[], dashboards=[], agents=names, verbose=False,
                extra_conf=bridge_conf("to-main", b1.port, b1.password("bridge"))))
            for nm in names[1::2]:
                port_of[nm], pw_of[nm] = b2.port, b2.password_file(nm)
            say(f"two brokers bridged: {b1.url} ({', '.join(names[0::2])}) <-> {b2.url} "
                f"({', '.join(names[1::2])})")
        if args.broker_latency_ms:
            proxies: dict[int, int] = {}
            for port in sorted(set(port_of.values())):
                proc, via = start_proxy(port, args.broker_latency_ms,
                                        out / f"delay-proxy-{port}.log")
                stack.callback(_stop, proc)
                proxies[port] = via
            port_of = {nm: proxies[p] for nm, p in port_of.items()}
            say(f"agents reach the broker through a {args.broker_latency_ms:g} ms delay "
                "(each way)")
        say(f"watch: {b1.sub_command('gcs-formation/#')}")
        origin = config.origin
        assert origin is not None
        fleet = fleet_for(names, config.starts_m, autopilot=args.autopilot,
                          home=(origin.lat_deg, origin.lon_deg, origin.alt_m),
                          udp_ports=udp_ports, tcp_base=tcp_base, speedup=args.speedup,
                          model=args.model, extra={"ready_after_s": 2.0,
                                                   **({"noise": args.noise} if args.noise
                                                      else {})})
        t0 = time.monotonic()
        say(f"starting sim-bridge ({n} x {args.autopilot}) and {n} agents")
        with EmulatorProcess(fleet, workdir=out, truth=out / "truth.npz") as emu:
            procs = {}
            for nm in names:
                log = (agents_dir / f"{nm}.log").open("w")
                stack.callback(log.close)
                procs[nm] = subprocess.Popen(agent_command(flight, nm, port_of[nm], pw_of[nm],
                                                           agents_dir, args),
                                             stdout=log, stderr=subprocess.STDOUT)
                stack.callback(_stop, procs[nm])
            key = read_key_file(key_file, OPERATOR)
            try:
                summary = asyncio.run(operate(config, b1, key, names, procs, args))
                for nm, p in procs.items():
                    try:
                        p.wait(timeout=120)
                    except subprocess.TimeoutExpired:
                        say(f"agent {nm} did not exit after landing: stopping it")
                        _stop(p)
            finally:
                # Before the emulator goes: a signalled agent holds and lands its vehicle.
                _stop_all(list(procs.values()))
        wall = time.monotonic() - t0
    report = merged_report(config, agents_dir, names, args.start_alt)
    report.setdefault("run", {}).update(wall_s=wall, **summary)
    report["emulator"] = {"autopilot": args.autopilot, "model": args.model,
                          "speedup": args.speedup, "stats": emu.stats_text}
    report["distributed"]["broker_latency_ms"] = args.broker_latency_ms or 0.0
    report["distributed"]["bridged"] = bool(args.bridged)
    write_json(out / "report.json", report)
    traj = report.pop("_trajectory", None)
    if traj is not None:
        _plot(config, traj, out / "plot.png")
        write_json(out / "report.json", report)
    from gcs_formation.cli.fly import print_table

    print_table(report, [])
    d = report["distributed"]
    print(f"distributed: {n} agents; tick time p99 {_ms(d['tick_time_p99_s'])}; neighbour "
          f"state age mean {_ms(d['neighbour_state_age_mean_s'])}, p99 "
          f"{_ms(d['neighbour_state_age_p99_s'])}; broker latency "
          f"{d['broker_latency_ms']:g} ms each way"
          f"{'; two bridged brokers' if args.bridged else ''}")
    landed = summary.get("landed", 0)
    print(f"landed and disarmed: {landed}/{n}; wall time {wall:.0f} s; outputs in {out}/")
    return 0 if landed == n and summary.get("completed") else 1


def _ms(x: float | None) -> str:
    return "-" if x is None else f"{1000 * x:.1f} ms"


def _stop_all(procs: list[subprocess.Popen[Any]], timeout_s: float = 60.0) -> None:
    """SIGTERM every process at once, then wait for them together; kill what is left."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _stop(p: subprocess.Popen[Any]) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


async def operate(config: Any, broker: Any, key: bytes, names: list[str],
                  procs: dict[str, subprocess.Popen[Any]], args: argparse.Namespace
                  ) -> dict[str, Any]:
    """The operator's mission over MQTT: arm, takeoff, start, arrival + hold, land."""
    from gcs_formation.mqtt.fleet_operator import FleetOperator, failed

    shift = np.array([0.0, 0.0, float(args.start_alt)])
    target = np.asarray(config.leader_target_m, dtype=float) + shift
    offsets = np.asarray(config.offsets_m, dtype=float)
    say = lambda line: print(f"gcs-formation: demo: {line}", file=sys.stderr,  # noqa: E731
                             flush=True)
    out: dict[str, Any] = {"completed": False, "landed": 0}
    root = f"gcs-formation/{config.name}"
    async with FleetOperator("127.0.0.1", broker.port, username=OPERATOR,
                             password=broker.password(OPERATOR), operator=OPERATOR, key=key,
                             topic_root=root, agents=names) as op:
        await op.wait_online(120.0 / max(1.0, args.speedup) + 60.0)
        say("every agent online")
        try:
            for cmd in ("arm", "takeoff", "start"):
                say(f"operator: {cmd}")
                bad = failed(await op.command(cmd, timeout_s=180.0))
                if bad:
                    raise GcsError(f"{cmd} refused: {'; '.join(bad)}")
            t_start = time.monotonic()
            arrived = None
            holding_since: float | None = None
            out["resumes"] = []
            while time.monotonic() - t_start < MAX_FLIGHT_S / args.speedup:
                dead = [nm for nm, p in procs.items() if p.poll() is not None]
                if dead:
                    raise GcsError(f"agent(s) exited mid-flight: {', '.join(dead)}")
                now = time.monotonic()
                held = {nm: op.nav[nm].get("hold_reason") for nm in names
                        if (op.nav.get(nm) or {}).get("state") == "holding"}
                if not held:
                    holding_since = None
                elif holding_since is None:
                    holding_since = now
                elif (now - holding_since >= RESUME_AFTER_S / args.speedup
                      and len(out["resumes"]) < MAX_RESUMES
                      and all(now - op.nav_t.get(nm, 0.0) < 0.2 for nm in names)):
                    why = "; ".join(f"{nm}: {r}" for nm, r in held.items())
                    say(f"the formation holds ({why}); every agent is heard again: "
                        "operator: start")
                    bad = failed(await op.command("start", timeout_s=30.0))
                    out["resumes"].append({"t_s": (now - t_start) * args.speedup,
                                           "holding": held, "refused": bad})
                    holding_since = None
                if _arrived(op.nav, names, target, offsets):
                    arrived = arrived or time.monotonic()
                    if time.monotonic() - arrived >= HOLD_S / args.speedup:
                        out["completed"] = True
                        break
                else:
                    arrived = None
                await asyncio.sleep(0.1)
            say("operator: land" if out["completed"] else "not arrived: operator: land")
        except GcsError as exc:
            say(f"{exc}; operator: abort")
            with contextlib.suppress(GcsError):
                await op.command("abort", timeout_s=30.0)
            out["error"] = str(exc)
            await _wait_landed(op, names, procs, 120.0)
            out["landed"] = _count_landed(op, names)
            return out
        bad = failed(await op.command("land", timeout_s=60.0))
        if bad:
            say(f"land refused: {'; '.join(bad)}")
        await _wait_landed(op, names, procs, 120.0)
        out["landed"] = _count_landed(op, names)
    return out


def _arrived(nav: dict[str, Any], names: list[str], target: np.ndarray,
             offsets: np.ndarray) -> bool:
    ref_pos = None
    for nm in names:
        ref = (nav.get(nm) or {}).get("ref")
        if ref and ref.get("pos_enu_m") is not None:
            ref_pos = np.asarray(ref["pos_enu_m"], dtype=float)
    if ref_pos is None or np.linalg.norm(ref_pos - target) > ARRIVE_TOL_M:
        return False
    for i, nm in enumerate(names):
        meas = (nav.get(nm) or {}).get("meas")
        if not meas:
            return False
        if np.linalg.norm(np.asarray(meas["pos_enu_m"], dtype=float) - target
                          - offsets[i]) > ARRIVE_TOL_M:
            return False
    return True


def _count_landed(op: Any, names: list[str]) -> int:
    return sum(1 for nm in names if (op.nav.get(nm) or {}).get("landed") == "on_ground"
               and (op.nav.get(nm) or {}).get("armed") is False)


async def _wait_landed(op: Any, names: list[str], procs: dict[str, Any], timeout_s: float
                       ) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if _count_landed(op, names) == len(names):
            return
        if all(p.poll() is not None for p in procs.values()):
            return
        await asyncio.sleep(0.2)


def merged_report(config: Any, folder: Path, names: list[str], start_alt_m: float
                  ) -> dict[str, Any]:
    """The demo's metrics from the agents' logs: every vehicle's own track (its agent's
    telemetry, the one first-hand measurement) laid onto the reference agent's ticks by wall
    time, with the reference agent's leader reference."""
    import json

    from gcs_formation.report import Trajectory, compute_metrics

    infos = {}
    for nm in names:
        p = folder / f"{nm}.json"
        if p.is_file():
            infos[nm] = json.loads(p.read_text())
    logs = {nm: np.load(folder / f"{nm}.npz") for nm in names if (folder / f"{nm}.npz").is_file()}
    out: dict[str, Any] = {"variant": config.variant}
    ref_name = next((nm for nm, i in infos.items() if i.get("is_reference")), None)
    per_agent = {nm: {"tick_time_p99_s": i.get("loop", {}).get("tick_time_p99_s"),
                      "tick_time_mean_s": i.get("loop", {}).get("tick_time_mean_s"),
                      "overruns": i.get("loop", {}).get("overruns"),
                      "neighbour_state_age_s": i.get("neighbour_state_age_s"),
                      "own_state_age_s": i.get("own_state_age_s"),
                      "nav_refused": i.get("nav_refused"), "mqtt": i.get("mqtt"),
                      "final_state": i.get("final_state"),
                      "safety_incidents": (i.get("safety") or {}).get("incidents")}
                 for nm, i in infos.items()}

    def worst(key: str, sub: str | None = None) -> float | None:
        vals = []
        for a in per_agent.values():
            v = a.get(key)
            v = v.get(sub) if isinstance(v, dict) and sub else v
            if isinstance(v, int | float):
                vals.append(float(v))
        return max(vals) if vals else None

    out["distributed"] = {
        "agents": per_agent, "reference_agent": ref_name,
        "tick_time_p99_s": worst("tick_time_p99_s"),
        "tick_time_mean_s": worst("tick_time_mean_s"),
        "neighbour_state_age_mean_s": worst("neighbour_state_age_s", "mean"),
        "neighbour_state_age_p99_s": worst("neighbour_state_age_s", "p99"),
        "own_state_age_mean_s": worst("own_state_age_s", "mean")}
    out["run"] = {"events": {nm: i.get("events", []) for nm, i in infos.items()},
                  "vehicles": [r for i in infos.values() for r in i.get("vehicle_status", [])]}
    if ref_name is None or ref_name not in logs or len(logs) != len(names):
        out["run"]["error"] = (f"agent logs missing: have {sorted(logs)}, reference "
                               f"{ref_name}")
        return out

    def unix(nm: str) -> np.ndarray:
        d, i = logs[nm], infos[nm]
        return i["unix_at_zero"] + (d["times_s"] + float(d["t0_s"])) / i["speedup"]

    t_ref = unix(ref_name)
    lo = max(unix(nm)[0] for nm in names)
    hi = min(unix(nm)[-1] for nm in names)
    keep = (t_ref >= lo) & (t_ref <= hi)
    t = t_ref[keep]
    n = len(names)
    pos = np.zeros((t.size, n, 3))
    vel = np.zeros((t.size, n, 3))
    acc = np.zeros((t.size, n, 3))
    for k, nm in enumerate(names):
        d, tu = logs[nm], unix(nm)
        for arr, src in ((pos, d["positions_m"]), (vel, d["velocities_mps"]),
                         (acc, d["accels_mps2"])):
            for c in range(3):
                arr[:, k, c] = np.interp(t, tu, src[:, k, c])
    ld = logs[ref_name]
    speed = infos[ref_name]["speedup"]
    traj = Trajectory(times_s=(t - t[0]) * speed + float(ld["times_s"][keep][0]),
                      positions_m=pos, leader_pos_m=ld["leader_pos_m"][keep],
                      velocities_mps=vel, accels_mps2=acc,
                      loop_closure=ld["loop_closure"][keep])
    out.update(compute_metrics(
        traj, offsets_m=config.offsets_m, target_m=config.leader_target_m,
        obstacle_centers_m=config.obstacles.centers_m, obstacle_radii_m=config.obstacles.radii_m,
        influence_m=config.gains.d_o, collision_distance_m=config.limits.collision_distance_m))
    out["run"].update(samples=int(t.size), formation_time_s=float(traj.times_s[-1]))
    out["_trajectory"] = traj
    return out


def _plot(config: Any, traj: Any, path: Path) -> None:
    from gcs_formation.report.plot import plot_flight

    try:
        plot_flight(traj, path, offsets_m=config.offsets_m, target_m=config.leader_target_m,
                    obstacle_centers_m=config.obstacles.centers_m,
                    obstacle_radii_m=config.obstacles.radii_m, influence_m=config.gains.d_o,
                    names=config.names, title=f"{config.name}: distributed (one agent per "
                    "vehicle)", collision_distance_m=config.limits.collision_distance_m)
    except Exception as exc:  # a plot must not lose the report
        print(f"gcs-formation: demo: plot failed: {exc}", file=sys.stderr)

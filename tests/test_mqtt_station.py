"""A ``gcs-formation run`` station bridged to a real mosquitto (password file, ACL), flown
over MQTT by signed commands: retarget and reshape mid-air (over MQTT and from the operator
CLI), every kind of refused command (ACL, signature, replay, stale, unsigned) logged and not
executed, the broker lost mid-flight and back, and abort landing everything."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from gcs_formation.emulator import EmulatorProcess
from gcs_formation.mqtt.auth import read_key_file, sign_command, write_key_file
from gcs_formation.mqtt.broker import LocalBroker
from tests.mqtt_helpers import Dashboard, command, definition_for, publish_as, validate
from tests.test_station_flight import scenario

ROOT = "gcs-formation/mqtt-flight"
SHIFT = np.array([0, 0, 2.0])   # --start-alt 2
NAMES = ("a", "b", "c")


def op(sock: Path, *args: str) -> tuple[int, str, str]:
    r = subprocess.run([sys.executable, "-m", "gcs_formation", *args, "--socket", str(sock)],
                       capture_output=True, text=True, timeout=150,
                       env=dict(os.environ, PYTHONUNBUFFERED="1"))
    return r.returncode, r.stdout, r.stderr


def flight_file(tmp_path: Path, broker: LocalBroker) -> tuple[Path, dict, dict[str, bytes]]:
    path, fleet, _ = scenario(tmp_path, n=3)
    keys = {}
    for who in ("alice", "bob"):
        write_key_file(tmp_path / f"{who}.key")
        keys[who] = read_key_file(tmp_path / f"{who}.key", who)
    raw = yaml.safe_load(path.read_text())
    raw["name"] = "mqtt-flight"
    raw["station"]["mqtt"] = {
        "url": broker.url, "username": "station",
        "password_file": str(broker.password_file("station")), "rate_hz": 5,
        "operators": {"alice": "alice.key", "bob": "bob.key"}, "max_skew_s": 30,
        "on_broker_loss": "hold", "broker_loss_after_s": 2}
    path.write_text(yaml.safe_dump(raw))
    return path, fleet, keys


def slots_reached(dash: Dashboard, target_scn: list[float], offsets: dict[str, list[float]],
                  tol: float = 0.1) -> bool:
    """Every vehicle's last state within ``tol`` of reference-at-target + its offset."""
    for name in NAMES:
        states = dash.on(f"state/{name}")
        if not states or states[-1]["pos_enu_m"] is None:
            return False
        want = np.array(target_scn) + SHIFT + np.array(offsets[name])
        if np.linalg.norm(np.array(states[-1]["pos_enu_m"]) - want) > tol:
            return False
    return True


def reshaped(dash: Dashboard, target_scn: list[float], offsets: dict[str, list[float]]) -> bool:
    form = dash.on("formation")
    return bool(form) and not form[-1]["reshaping"] and slots_reached(dash, target_scn, offsets)


def phase(dash: Dashboard) -> str | None:
    form = dash.on("formation")
    return form[-1]["phase"] if form else None


@pytest.mark.slow
def test_a_station_flown_over_mqtt(tmp_path: Path, broker: LocalBroker) -> None:
    path, fleet, keys = flight_file(tmp_path, broker)
    sock = tmp_path / "gcs.sock"
    offsets = {"a": [0, 0, 0], "b": [1.5, 0, 0.5], "c": [0, 1.5, 0]}

    def alice(cmd: str, args: dict | None = None, **kw: object) -> dict:
        return command(broker, ROOT, "alice", keys["alice"], cmd, args, **kw)  # type: ignore[arg-type]

    with EmulatorProcess(fleet, workdir=tmp_path):
        station = subprocess.Popen(
            [sys.executable, "-m", "gcs_formation", "run", str(path), "--socket", str(sock),
             "--speedup", "2", "--start-alt", "2", "--no-table"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"))
        err_lines: list[str] = []
        pump = threading.Thread(target=lambda: err_lines.extend(station.stderr), daemon=True)  # type: ignore[arg-type]
        pump.start()
        dash = Dashboard(broker.port, broker.password("dashboard"), ROOT)
        try:
            dash.wait_for("online", lambda: [d for d in dash.on("online") if d["online"]], 90)
            # A dashboard that comes later gets the retained announcement at once.
            late = Dashboard(broker.port, broker.password("dashboard"), ROOT)
            got = late.wait_for("retained online", lambda: [
                (d, r) for t, d, r, _ in late.all() if t == f"{ROOT}/online"], 10)
            late.close()
            assert got[0][1] is True and got[0][0]["online"] is True

            # -- the mission, step by step over MQTT ---------------------------------------
            for step in ("arm", "takeoff", "start"):
                ack = alice(step)
                assert ack["accepted"] and ack["ok"], ack
                assert sorted(r["vehicle"] for r in ack["results"]) == list(NAMES)
            dash.wait_for("at the file's target",
                          lambda: slots_reached(dash, [3, 3, 1], offsets), 60)

            # -- retarget and reshape over MQTT, mid-air -----------------------------------
            ack = alice("retarget", {"target_m": [5, 1, 1.5]})
            assert ack["ok"] and all("slot at the target" in r["detail"] for r in ack["results"])
            dash.wait_for("at the new target", lambda: slots_reached(dash, [5, 1, 1.5], offsets))
            assert dash.on("formation")[-1]["target_enu_m"] == [5.0, 1.0, 3.5]
            wide = {"a": [0, 0, 0], "b": [2.2, 0, 0.5], "c": [0, 2.2, 0]}
            ack = alice("reshape", {"offsets_m": {"b": wide["b"], "c": wide["c"]}})
            assert ack["ok"], ack
            dash.wait_for("in the new shape", lambda: reshaped(dash, [5, 1, 1.5], wide))
            assert dash.on("formation")[-1]["offsets_m"]["b"] == [2.2, 0, 0.5]
            # A reshape that would cross two vehicles is refused, and nothing moves.
            ack = alice("reshape", {"offsets_m": {"b": [0, 2.2, 0], "c": [2.2, 0, 0.5]}})
            assert ack["accepted"] and not ack["ok"]
            assert "would come" in ack["error"] and "on the way there" in ack["error"]

            # -- the same from the operator CLI (control socket) ---------------------------
            rc, out, err = op(sock, "retarget", "3", "3", "1")
            assert rc == 0 and "a: ok: slot at the target" in out, out + err
            dash.wait_for("back at the file's target", lambda: slots_reached(dash, [3, 3, 1], wide))
            shape = tmp_path / "shape.yaml"
            shape.write_text(yaml.safe_dump({"offsets_m": offsets}))
            rc, out, err = op(sock, "reshape", str(shape))
            assert rc == 0 and "b: ok: slot moves 0.70 m" in out, out + err
            dash.wait_for("in the file's shape", lambda: reshaped(dash, [3, 3, 1], offsets))
            # ... and the operator CLI over MQTT, signed with the operator's key file.
            mq = ["--mqtt", f"mqtt://alice@127.0.0.1:{broker.port}", "--operator", "alice",
                  "--password-file", str(broker.password_file("alice")), "--topic-root", ROOT]
            r = subprocess.run([sys.executable, "-m", "gcs_formation", "status", *mq,
                                "--key-file", str(tmp_path / "alice.key")],
                               capture_output=True, text=True, timeout=60)
            assert r.returncode == 0 and "station: formation" in r.stdout, r.stdout + r.stderr
            r = subprocess.run([sys.executable, "-m", "gcs_formation", "land", *mq,
                                "--key-file", str(tmp_path / "bob.key")],
                               capture_output=True, text=True, timeout=60)
            assert r.returncode == 1 and "station refused land: rejected (bad_signature): bad " \
                "signature for operator alice" in r.stderr, r.stdout + r.stderr
            bad = tmp_path / "bad.yaml"
            bad.write_text(yaml.safe_dump({"offsets_m": {"b": [0.1, 0, 0]}}))
            rc, _, err = op(sock, "reshape", str(bad))
            assert rc == 1 and "b would come 0.100 m apart in the new shape" in err

            # -- refused commands: logged with their reason, never executed ----------------
            topic = f"{ROOT}/cmd/alice"
            land = sign_command(keys["alice"], operator="alice", topic=topic, cmd="land")
            # A client without the ACL right: the broker refuses it, the station never sees it.
            rc135 = publish_as(broker.port, "dashboard", broker.password("dashboard"), topic,
                               land)
            assert rc135 == 135
            forged = sign_command(keys["bob"], operator="alice", topic=topic, cmd="land")
            assert alice("", payload=forged)["reason"] == "bad_signature"
            old = sign_command(keys["alice"], operator="alice", topic=topic, cmd="land",
                               t_unix_s=time.time() - 60)
            assert alice("", payload=old)["reason"] == "stale"
            unsigned = json.dumps({"body": json.loads(land)["body"]}).encode()
            assert alice("", payload=unsigned)["reason"] == "unsigned"
            on_bobs = sign_command(keys["alice"], operator="alice", topic=f"{ROOT}/cmd/bob",
                                   cmd="land")
            assert command(broker, ROOT, "bob", keys["bob"], "", payload=on_bobs)[
                "reason"] == "wrong_topic"
            hold = sign_command(keys["alice"], operator="alice", topic=topic, cmd="retarget",
                                args={"target_m": [3, 3, 1]})
            first = alice("", payload=hold)
            assert first["accepted"] and first["ok"]
            assert alice("", payload=hold)["reason"] == "replay"
            assert phase(dash) == "formation"   # no land ran

            # -- the broker lost mid-flight and back ---------------------------------------
            seen = len(dash.on("state/a"))
            broker.stop()
            time.sleep(3.0)   # beyond broker_loss_after_s (2 station s = 1 wall s)
            # The policy (on_broker_loss hold): the formation holds where it is, every vehicle
            # in it and airborne, streaming on.
            rc, out, _ = op(sock, "status")
            assert rc == 0 and "station: holding" in out, out
            assert out.count("  yes  ") >= 3 and "out" not in out.split("STATE", 1)[1], out
            broker.start()
            dash.wait_for("states again", lambda: len(dash.on("state/a")) > seen + 10, 60)
            dash.wait_for("online again", lambda: dash.on("online")[-1]["online"])
            # The copy a broker would redeliver after the outage is not executed again (it is
            # still within max_skew_s: the nonce cache, not the clock, refuses it).
            assert alice("", payload=hold)["reason"] == "replay"
            ack = alice("status")
            assert ack["ok"] and ack["status"]["state"] == "holding"
            assert all(v["in_formation"] for v in ack["status"]["vehicles"])
            ack = alice("start")   # resume, now that the operator can reach the station
            assert ack["ok"] and ack["state"] == "formation", ack

            # -- abort over MQTT lands everything ------------------------------------------
            ack = alice("abort")
            assert ack["ok"] and all(r["detail"] == "landing" for r in ack["results"]), ack
            dash.wait_for("all landed", lambda: all(
                dash.on(f"state/{n}")[-1]["landed"] == "on_ground"
                and dash.on(f"state/{n}")[-1]["armed"] is False for n in NAMES), 90)
        finally:
            if station.poll() is None:
                station.send_signal(signal.SIGINT)
            try:
                station.wait(timeout=150)
            except subprocess.TimeoutExpired:
                station.kill()
                station.wait()
            pump.join(5)
            dash.close()
    err = "".join(err_lines)
    assert station.returncode in (0, 130), err[-3000:]

    for reason in ("bad_signature", "stale", "unsigned", "wrong_topic", "replay"):
        assert f"rejected, not executed: {reason}: " in err, reason
    assert "Denied PUBLISH from" in broker.log() and f"'{ROOT}/cmd/alice'" in broker.log()
    assert f"mqtt: broker {broker.url} lost" in err and "connected to" in err and "again after" \
        in err
    # Every command that ran is one "command" event; the refused ones are not among them.
    executed = [d["data"]["command"] for d in dash.on("events") if d["kind"] == "command"]
    assert executed.count("land") == 0 and executed.count("retarget") == 2
    assert "formation holding: MQTT broker lost (on_broker_loss hold)" in err
    assert executed[:3] == ["arm", "takeoff", "start"] and executed[-1] == "abort"
    for t, d, _, _ in dash.all():
        validate(definition_for(ROOT, t), d)
    seps = [f["min_separation_m"] for f in dash.on("formation") if f["min_separation_m"]]
    assert min(seps) >= 0.25
    assert dash.on("online")[-1]["online"] is False

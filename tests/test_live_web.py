"""The live view's page in a real headless Chromium against a real demo flight (the demo,
sim-bridge, the station's websocket server), then the same page replaying that flight's .tlog.

The flight: the three-vehicle test scenario with ``safety.formation_error_max_m: 0.25``: the
assembly takes the vehicles ~0.4 m from their slots (the ideal model, every run), so the
supervisor raises a ``formation_error`` breach a second into the formation, holds and lands
every vehicle: the page must show it as a safety event. A screenshot of the page goes to the
test's folder (and, with ``GCS_FORMATION_SCREENSHOTS=DIR``, a copy to DIR: docs/img's).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from tests.browser import headless_chromium, wait_until

DATA = Path(__file__).parent / "data" / "station-three.yaml"
TOKEN = "correct-horse-battery"
NAMES = ("a", "b", "c")
#: What the page shows, read from its DOM: the table's rows (position attributes, cells) and
#: the time of the frame they show.
READ = """
const body = document.querySelector('#vehicles tbody');
return {t_unix: Number(body.dataset.tUnix), t_s: Number(body.dataset.tS),
        phase: document.getElementById('phase').textContent,
        rows: [...body.querySelectorAll('tr')].map(r => ({
            vehicle: r.dataset.vehicle, e: Number(r.dataset.e), n: Number(r.dataset.n),
            u: Number(r.dataset.u), cells: [...r.children].map(c => c.textContent)}))};
"""


def _read_if(driver: Any, cond: Any) -> dict[str, Any] | None:
    r = driver.execute_script(READ)
    return r if cond(r) else None


def _all_placed(r: dict[str, Any]) -> bool:
    return len(r["rows"]) == 3 and all(
        np.isfinite(np.array([x["e"], x["n"], x["u"]], dtype=float)).all() for x in r["rows"])


def _moved_m(r: dict[str, Any], before: dict[str, Any]) -> float:
    return max(float(np.linalg.norm([a["e"] - b["e"], a["n"] - b["n"], a["u"] - b["u"]]))
               for a, b in zip(r["rows"], before["rows"], strict=True))


def _events(driver: Any) -> list[dict[str, str]]:
    return driver.execute_script(
        "return [...document.querySelectorAll('#events li')].map(li => "
        "({kind: li.dataset.kind, text: li.textContent, cls: li.className}));")


class _Proc:
    """A CLI process whose stderr and stdout are collected by threads; ``url`` is the live
    view's address once it is printed."""

    def __init__(self, args: list[str], cwd: Path):
        # Its own process group: if it must be killed, its emulator goes with it.
        self.p = subprocess.Popen([sys.executable, "-m", "gcs_formation", *args],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  cwd=cwd, env=dict(os.environ, PYTHONUNBUFFERED="1"),
                                  start_new_session=True)
        self.err: list[str] = []
        self.out: list[str] = []
        self._url = threading.Event()
        self.url: str | None = None
        self._threads = [threading.Thread(target=self._pump_err, daemon=True),
                         threading.Thread(target=lambda: self.out.extend(self.p.stdout),  # type: ignore[arg-type]
                                          daemon=True)]
        for t in self._threads:
            t.start()

    def _pump_err(self) -> None:
        assert self.p.stderr is not None
        for line in self.p.stderr:
            self.err.append(line)
            m = re.search(r"live view: (http://127\.0\.0\.1:\d+/)", line)
            if m and self.url is None:
                self.url = m.group(1)
                self._url.set()
        self._url.set()

    def wait_url(self) -> str:
        self._url.wait(120)
        assert self.url is not None, "".join(self.err)[-3000:]
        return self.url

    def wait(self, timeout_s: float) -> int:
        try:
            return self.p.wait(timeout=timeout_s)
        finally:
            self.stop()

    def stop(self) -> None:
        """SIGTERM (a demo lands and stops its emulator), then SIGKILL to the whole group."""
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(60)
            except subprocess.TimeoutExpired:
                pass
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.p.pid, signal.SIGKILL)   # whatever it left behind
        self.p.wait(10)
        for t in self._threads:
            t.join(5)


def _telemetry(tlog: Path, config_origin: tuple[float, float, float]
               ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per sysid: (Unix times, common-frame ENU positions) of every LOCAL_POSITION_NED in the
    log, placed with pymap3d from the vehicle's GPS_GLOBAL_ORIGIN (independently of the
    station's and the replay's own code)."""
    import pymap3d
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tlog))
    origins: dict[int, np.ndarray] = {}
    rows: dict[int, list[tuple[float, np.ndarray]]] = {}
    while True:
        m = log.recv_match(type=["GPS_GLOBAL_ORIGIN", "LOCAL_POSITION_NED"])
        if m is None:
            break
        sysid = m.get_srcSystem()
        if m.get_type() == "GPS_GLOBAL_ORIGIN" and sysid not in origins:
            origins[sysid] = np.array(pymap3d.geodetic2enu(
                m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3, *config_origin))
        elif m.get_type() == "LOCAL_POSITION_NED" and sysid in origins:
            enu = origins[sysid] + np.array([m.y, m.x, -m.z])
            rows.setdefault(sysid, []).append((m._timestamp, enu))
    return {s: (np.array([t for t, _ in r]), np.stack([p for _, p in r]))
            for s, r in rows.items()}


def _check_against_telemetry(read: dict[str, Any], tel: dict[int, Any]) -> None:
    for i, row in enumerate(read["rows"]):
        times, pos = tel[i + 1]
        k = int(np.searchsorted(times, read["t_unix"], side="right")) - 1
        assert k >= 0, f"{row['vehicle']}: the page shows a position before any telemetry"
        shown = np.array([row["e"], row["n"], row["u"]])
        # The latest sample received by the frame's time, or the one before it (the frame is
        # stamped after the snapshot: a sample may land between the two).
        miss = min(np.linalg.norm(shown - pos[j]) for j in (k, max(k - 1, 0)))
        assert miss < 0.1, (f"{row['vehicle']}: page {shown} vs telemetry {pos[k]} "
                            f"({miss:.3f} m) at t={read['t_unix']}")


@pytest.mark.slow
def test_live_page_in_chromium_during_a_demo_flight_then_its_replay(tmp_path: Path) -> None:
    raw = yaml.safe_load(DATA.read_text(encoding="utf-8"))
    raw["station"]["stale_after_s"] = 1.0   # a loaded shared machine may stall 0.25 s
    raw["safety"] = {"formation_error_max_m": 0.25}
    scenario = tmp_path / "scenario.yaml"
    scenario.write_text(yaml.safe_dump(raw, sort_keys=False))
    out = tmp_path / "demo-output"
    with headless_chromium() as driver:   # started first: it takes a few seconds
        demo = _Proc(["demo", "--scenario", str(scenario), "--autopilot", "px4", "--model",
                      "ideal", "--speedup", "2", "--start-alt", "2", "--output", str(out),
                      "--no-table", "--web", "0", "--web-token", TOKEN], cwd=tmp_path)
        try:
            driver.get(demo.wait_url())
            # Every vehicle, with a position.
            first = wait_until(driver, "a position for every vehicle",
                               lambda d: _read_if(d, _all_placed))
            assert [r["vehicle"] for r in first["rows"]] == list(NAMES)
            moved = wait_until(driver, "the vehicles move", lambda d: _read_if(
                d, lambda r: _moved_m(r, first) > 0.01))
            assert moved["t_unix"] > first["t_unix"]
            # Commands: a wrong token is refused by the page's server...
            driver.find_element("id", "token").send_keys("not-the-token")
            driver.find_element("css selector", "button[data-cmd=stop]").click()
            wait_until(driver, "the wrong token refused", lambda d: "wrong token" in
                       d.find_element("id", "command-reply").text)
            # ...the safety event shows, highlighted...
            ev = wait_until(driver, "a safety event", lambda d: next(
                (e for e in _events(d) if e["kind"] == "safety"), None))
            assert "formation_error" in ev["text"] and ev["cls"] == "alert"
            banner = driver.find_element("id", "alert")
            assert banner.is_displayed() and "safety" in banner.text
            shot = tmp_path / "live-view.png"
            assert driver.save_screenshot(str(shot)) and shot.stat().st_size > 10_000
            # ...and the right token reaches the station (it lands everything).
            token = driver.find_element("id", "token")
            token.clear()
            token.send_keys(TOKEN)
            driver.find_element("css selector", "button[data-cmd=land]").click()
            wait_until(driver, "the land command executed", lambda d: any(
                e["kind"] == "command" and "web: land" in e["text"] for e in _events(d)))
            reply = wait_until(driver, "the land command's answer", lambda d: d.find_element(
                "id", "command-reply").text.replace("refused: wrong token: command refused", ""))
            assert "token" not in reply and "read-only" not in reply
            status = demo.wait(240)
        finally:
            demo.stop()
        stdout, stderr = "".join(demo.out), "".join(demo.err)
        assert "landed and disarmed: 3/3" in stdout, stderr[-3000:]
        assert status == 1   # not completed: the safety event ended the flight
        assert "safety: formation_error" in stderr
        o = raw["origin"]
        tel = _telemetry(out / "flight.tlog", (o["lat_deg"], o["lon_deg"], o["alt_m"]))
        _check_against_telemetry(first, tel)
        _check_against_telemetry(moved, tel)
        _copy_screenshot(shot, "live-view-safety.png")

        # The same page replaying the flight: paused at the start, then played fast.
        rp = _Proc(["replay", str(out / "flight.tlog"), "--web", "0", "--paused"],
                   cwd=tmp_path)
        try:
            driver.get(rp.wait_url())
            wait_until(driver, "the replay controls", lambda d: d.find_element(
                "id", "replay").is_displayed())
            assert not driver.find_element("id", "commands").is_displayed()
            paused = wait_until(driver, "a replayed frame", lambda d: _read_if(
                d, lambda r: len(r["rows"]) == 3 and r["t_s"] is not None))
            again = driver.execute_script(READ)
            assert again["t_s"] == paused["t_s"]   # paused: the replay clock stands still
            from selenium.webdriver.support.ui import Select

            Select(driver.find_element("id", "speed")).select_by_value("8")
            driver.find_element("id", "play").click()
            wait_until(driver, "the replayed safety event", lambda d: any(
                e["kind"] == "safety" and "formation_error" in e["text"] for e in _events(d)))
            later = driver.execute_script(READ)
            assert later["t_s"] > paused["t_s"]
            driver.find_element("id", "play").click()   # pause again
            wait_until(driver, "the replay paused", lambda d: d.find_element(
                "id", "play").text == "play")
            shot2 = tmp_path / "replay.png"
            assert driver.save_screenshot(str(shot2))
        finally:
            rp.stop()
        _copy_screenshot(shot2, "live-view-replay.png")


def _copy_screenshot(path: Path, name: str) -> None:
    dest = os.environ.get("GCS_FORMATION_SCREENSHOTS")
    if dest:
        Path(dest).mkdir(parents=True, exist_ok=True)
        shutil.copy(path, Path(dest) / name)

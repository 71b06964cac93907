"""MAVProxy conformance: the PyPI MAVProxy ground station flies sim-bridge's ArduPilot personality.

MAVProxy runs as a real subprocess, connected to the vehicle's TCP port like it connects to
ArduPilot SITL's SERIAL0 (``--master=tcp:127.0.0.1:PORT``), and is driven the way an operator
types into it: its command lines go to its stdin (``mode GUIDED``, ``arm throttle``,
``takeoff 5``, ``status GLOBAL_POSITION_INT``) and what it prints is what is asserted.
The altitude is read twice: from MAVProxy's own decoded GLOBAL_POSITION_INT and from the
emulator's ``--truth`` file (what really happened).
"""

from __future__ import annotations

import csv
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from emulator_process import running_sim_bridge

pytest.importorskip("MAVProxy")

SPEEDUP = 2.0
# The clients see SITL-like estimator error (the station-facing default is none): conformance
# must hold against what real autopilots report, not against a perfect estimate.
SITL_NOISE = ("--noise", "sitl")


class Process:
    """A subprocess whose combined output is collected by a thread, with line waiting."""

    def __init__(self, cmd: list[str], cwd: Path, env: dict[str, str], stdin: bool) -> None:
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self.proc = subprocess.Popen(cmd, cwd=cwd, env=env, text=True, bufsize=1,
                                     stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cv:
                self.lines.append(line)
                self._cv.notify_all()

    def wait_for(self, pattern: str, timeout_s: float, start: int = 0) -> re.Match[str]:
        """The first output line from index ``start`` on that matches ``pattern``."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                for line in self.lines[start:]:
                    if m := rx.search(line):
                        return m
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise AssertionError(f"no output matching {pattern!r} within {timeout_s} s:\n"
                                         + self.tail())
                self._cv.wait(min(left, 0.2))

    def send(self, line: str) -> int:
        """Type one command line; returns the output index from which to look for its effect."""
        with self._cv:
            mark = len(self.lines)
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        return mark

    def tail(self, n: int = 40) -> str:
        return "".join(self.lines[-n:])

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._reader.join(5)


def truth_altitude_m(path: Path) -> float:
    """Height above home of sysid 1 in the last row of the emulator's truth CSV."""
    with path.open() as f:
        rows = [r for r in csv.DictReader(f) if float(r["sysid"]) == 1]
    assert rows, f"no rows for sysid 1 in {path}"
    return -float(rows[-1]["d_m"])


def mavproxy_altitude_m(mavproxy: Process) -> float | None:
    """Height above home as MAVProxy decoded it (``status GLOBAL_POSITION_INT``), or None if
    MAVProxy has not received a GLOBAL_POSITION_INT yet."""
    mark = mavproxy.send("status GLOBAL_POSITION_INT")
    try:
        m = mavproxy.wait_for(r"relative_alt\s*:\s*(-?\d+)", 2.0, mark)
    except AssertionError:
        return None
    return int(m.group(1)) / 1000.0


def until_accepted(mavproxy: Process, line: str, command: str, timeout_s: float) -> int:
    """Type ``line`` until MAVProxy reports ``command: ACCEPTED`` (an operator retrying while the
    vehicle's boot / EKF warm-up still refuses, as ArduPilot does). Returns the output mark."""
    deadline = time.monotonic() + timeout_s
    while True:
        mark = mavproxy.send(line)
        m = mavproxy.wait_for(rf"{command}: (\w+)", 20, mark)
        if m.group(1) == "ACCEPTED":
            return mark
        assert time.monotonic() < deadline, f"{line!r} never accepted:\n" + mavproxy.tail()
        time.sleep(1.0)


@pytest.mark.slow          # ~25 s wall: MAVProxy's own start-up and polling
@pytest.mark.timeout(240)
def test_mavproxy_guided_arm_takeoff_reaches_5m(tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    mavproxy = None
    with running_sim_bridge("--truth", str(truth), *SITL_NOISE, vehicles=1, autopilot="ardupilot",
                            speedup=SPEEDUP) as sb:
        try:
            # HOME points at the temporary directory: no ~/.mavinit.scr, no saved state.
            env = dict(os.environ, HOME=str(tmp_path))
            mavproxy = Process([sys.executable, "-m", "MAVProxy.mavproxy",
                                f"--master=tcp:127.0.0.1:{sb.tcp_port(0)}", "--no-state",
                                "--streamrate=10", "--source-system=255",
                                "--default-modules=link,signing,arm,mode,cmdlong,param,misc"],
                               cwd=tmp_path, env=env, stdin=True)
            mavproxy.wait_for(r"Detected vehicle 1:1", 60)
            # MAVProxy asks for streams (REQUEST_DATA_STREAM ALL) when its streamrate setting
            # changes and then every 15 s; its first request goes out before the vehicle is
            # detected. Changing the setting now makes the request go out at once.
            mavproxy.send("set streamrate 5")
            deadline = time.monotonic() + 30
            while mavproxy_altitude_m(mavproxy) is None:
                assert time.monotonic() < deadline, "no GLOBAL_POSITION_INT:\n" + mavproxy.tail()

            mark = until_accepted(mavproxy, "mode GUIDED", "DO_SET_MODE", 90)
            mavproxy.wait_for(r"GUIDED>", 20, mark)       # MAVProxy's prompt shows the mode
            mark = until_accepted(mavproxy, "arm throttle", "COMPONENT_ARM_DISARM", 90)
            mavproxy.wait_for(r"(?<!DIS)ARMED", 20, mark)
            until_accepted(mavproxy, "takeoff 5", "NAV_TAKEOFF", 20)

            # Poll MAVProxy's own view of the altitude until the climb has settled at 5 m.
            deadline = time.monotonic() + 90
            history: list[float] = []
            while True:
                alt = mavproxy_altitude_m(mavproxy)
                assert alt is not None, "GLOBAL_POSITION_INT stopped:\n" + mavproxy.tail()
                history.append(alt)
                if len(history) >= 3 and all(abs(h - 5.0) < 0.2 for h in history[-3:]):
                    break
                assert time.monotonic() < deadline, f"altitudes seen by MAVProxy: {history}"
                time.sleep(0.5)
            assert max(history) < 5.5, f"overshoot: {history}"
            assert history[0] < 4.0, f"the climb was not observed: {history}"
        except BaseException:
            print("--- MAVProxy:\n" + (mavproxy.tail() if mavproxy else "not started"))
            print("--- sim-bridge:\n" + "\n".join(sb.lines[-20:] + sb.stderr_lines[-20:]))
            raise
        finally:
            if mavproxy is not None:
                mavproxy.stop()
    assert sb.returncode == 0
    # What really happened agrees with what MAVProxy decoded.
    assert truth_altitude_m(truth) == pytest.approx(5.0, abs=0.3)

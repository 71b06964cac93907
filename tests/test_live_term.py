"""The terminal view in a real terminal: ``demo`` in tmux (a private tmux server, so that the
session has this test's environment), read with capture-pane: the table renders (every
vehicle, the summary line) and updates, and Ctrl-C (send-keys C-c) still lands everything."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import yaml

DATA = Path(__file__).parent / "data" / "station-three.yaml"
HEADER = re.compile(r"VEHICLE\s+STATE\s+MODE\s+ARMED\s+LINK\s+BATT\s+ERROR\s+NEAREST\s+OBSTACLE")
SUMMARY = re.compile(r"^formation\s+t (\d+\.\d) s\s+(\d)/3 in formation\s+error max",
                     re.MULTILINE)


class _Tmux:
    def __init__(self, tmp: Path):
        self.sock = f"gcsf-test-{os.getpid()}-{int(time.time() * 1000) % 100000}"
        self.tmp = tmp

    def __call__(self, *args: str) -> str:
        r = subprocess.run(["tmux", "-L", self.sock, "-f", "/dev/null", *args],
                           capture_output=True, text=True, timeout=20)
        assert r.returncode == 0, r.stderr
        return r.stdout

    def screen(self) -> str:
        return self("capture-pane", "-p", "-J", "-S", "-3000", "-t", "view")

    def wait(self, what: str, cond: Callable[[str], object], timeout_s: float = 120.0) -> str:
        """Poll the screen until ``cond(text)``; a bound so that a broken view fails."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            text = self.screen()
            if cond(text):
                return text
            time.sleep(0.1)
        pytest.fail(f"the terminal never showed {what}; last screen:\n{self.screen()[-3000:]}")


@pytest.mark.slow
def test_terminal_view_renders_updates_and_ctrl_c_lands_everything(tmp_path: Path) -> None:
    if shutil.which("tmux") is None:
        pytest.skip("tmux is not installed here (bash .ci/run installs it)")
    raw = yaml.safe_load(DATA.read_text(encoding="utf-8"))
    raw["station"]["stale_after_s"] = 1.0
    scenario = tmp_path / "scenario.yaml"
    scenario.write_text(yaml.safe_dump(raw, sort_keys=False))
    demo = [sys.executable, "-m", "gcs_formation", "demo", "--scenario", str(scenario),
            "--autopilot", "px4", "--model", "ideal", "--start-alt", "2",
            "--output", str(tmp_path / "out")]
    script = tmp_path / "run.sh"
    # The pane stays after the demo exits (its status printed) so the test reads the end.
    script.write_text(f"cd {shlex.quote(str(tmp_path))}\n{shlex.join(demo)}\n"
                      "echo DEMO-EXIT=$?\nsleep 300\n")
    tmux = _Tmux(tmp_path)
    tmux("new-session", "-d", "-s", "view", "-x", "170", "-y", "45", f"bash {script}")
    tmux("resize-window", "-t", "view", "-x", "170", "-y", "45")
    try:
        shown = tmux.wait("the table and the summary in formation", lambda s: HEADER.search(s)
                          and SUMMARY.search(s))
        for name in ("a", "b", "c"):
            assert re.search(rf"^{name}\s+\S+\s+OFFBOARD\s+yes\s", shown, re.MULTILINE), shown
        (tmp_path / "screen.txt").write_text(shown)   # the artifact: the view as drawn
        dest = os.environ.get("GCS_FORMATION_SCREENSHOTS")
        if dest:
            Path(dest).mkdir(parents=True, exist_ok=True)
            (Path(dest) / "live-view-terminal.txt").write_text(shown)
        t0 = float(SUMMARY.findall(shown)[-1][0])
        tmux.wait("the summary's time moving on",
                  lambda s: (m := SUMMARY.findall(s)) and float(m[-1][0]) > t0)
        tmux("send-keys", "-t", "view", "C-c")
        end = tmux.wait("the demo's end", lambda s: "DEMO-EXIT=" in s, timeout_s=180)
    finally:
        subprocess.run(["tmux", "-L", tmux.sock, "kill-server"], capture_output=True,
                       timeout=20)
    assert "interrupted: every vehicle holds, then lands" in end
    assert "landed and disarmed: 3/3" in end
    assert "DEMO-EXIT=130" in end
    # The progress lines scrolled above the view, not through it: each is whole.
    assert re.search(r"^gcs-formation: formation started: leader reference released",
                     end, re.MULTILINE)

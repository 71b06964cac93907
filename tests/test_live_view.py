"""The live view's server and its pure parts, fast (no flight): the address flag, the nearest
distances, the CLI's one-line errors, and a real ``WebView`` on a free port talked to by a
real HTTP client and a real websocket client — the page's files, the read-only refusal, the
token, the cross-origin refusal. (The page against a real flight: test_live_web.py.)"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from gcs_formation.errors import GcsError
from gcs_formation.live.view import make_frame, nearest
from gcs_formation.live.web import READ_ONLY, WebView, parse_web_address

DATA = Path(__file__).parent / "data" / "station-three.yaml"


def test_web_address_defaults_to_this_machine_and_bad_ones_name_the_flag() -> None:
    assert parse_web_address("8080") == ("127.0.0.1", 8080)
    assert parse_web_address("0") == ("127.0.0.1", 0)
    assert parse_web_address("0.0.0.0:80") == ("0.0.0.0", 80)
    assert parse_web_address("[::1]:9000") == ("::1", 9000)
    for bad in ("", "http", "127.0.0.1:", "99999", "-1", "a:b"):
        with pytest.raises(GcsError, match=r"^--web: expected \[HOST:\]PORT"):
            parse_web_address(bad)


def test_nearest_vehicle_and_obstacle_clearance_by_hand() -> None:
    obstacles = [{"center_enu_m": [10.0, 0.0, 0.0], "radius_m": 2.0}]
    out = nearest([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0], None, [0.0, 1.0, 0.0]], obstacles)
    assert out[0] == {"nearest_vehicle": 3, "nearest_vehicle_m": 1.0, "clearance_m": 8.0}
    assert out[1]["nearest_vehicle"] == 3 and out[1]["nearest_vehicle_m"] == pytest.approx(
        18 ** 0.5, abs=1e-3)
    assert out[1]["clearance_m"] == pytest.approx((49 + 16) ** 0.5 - 2, abs=1e-3)
    assert out[2] == {"nearest_vehicle": None, "nearest_vehicle_m": None, "clearance_m": None}
    # One vehicle alone: no neighbour; no obstacles: no clearance.
    assert nearest([[0.0, 0.0, 0.0]], []) == [
        {"nearest_vehicle": None, "nearest_vehicle_m": None, "clearance_m": None}]
    frame = make_frame([{"vehicle": "a", "pos_enu_m": [0, 0, 0]},
                        {"vehicle": "b", "pos_enu_m": [0, 2, 0]}],
                       {"t_s": 1.0, "t_unix_s": 2.0, "obstacles": obstacles})
    assert [v["nearest_vehicle"] for v in frame["vehicles"]] == ["b", "a"]
    assert frame["type"] == "frame" and frame["t_s"] == 1.0


@pytest.mark.parametrize("args, message", [
    (["demo", "--web", "nope"], "--web: expected [HOST:]PORT with a port 0..65535 (got 'nope')"),
    (["fly", str(DATA), "--web-token", "long-enough-token"],
     "--web-token: only with --web [HOST:]PORT"),
    (["fly", str(DATA), "--web", "0", "--web-token", "short"],
     "--web-token: expected at least 8 characters"),
    (["replay", "missing.tlog", "--web", "0"], "missing.tlog: no such flight log"),
    (["replay", "missing.tlog", "--web", "0", "--speed", "0"],
     "--speed: replay speed: expected a number in (0, 64]"),
])
def test_cli_bad_live_view_flags_are_one_line_errors(tmp_path: Path, args: list[str],
                                                     message: str) -> None:
    r = subprocess.run([sys.executable, "-m", "gcs_formation", *args], capture_output=True,
                       text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gcs-formation: error: "), r.stderr
    assert message in lines[0]


class _Source:
    """The smallest source: a fixed scene and frame, the commands it was given."""

    mode = "live"

    def __init__(self) -> None:
        self.commands: list[dict[str, Any]] = []

    def hello(self) -> dict[str, Any]:
        return {"mode": self.mode, "scene": {"flight": "t", "vehicles": ["a"]},
                "history": {"samples": [], "events": []}}

    def frame(self) -> dict[str, Any]:
        return make_frame([{"vehicle": "a", "pos_enu_m": [1.0, 2.0, 3.0]}],
                          {"t_s": 0.0, "t_unix_s": 0.0, "obstacles": []})

    async def next_event(self) -> dict[str, Any]:
        await asyncio.Event().wait()
        raise AssertionError

    async def command(self, msg: dict[str, Any]) -> dict[str, Any]:
        self.commands.append(msg)
        return {"ok": True, "state": "formation"}


def _get(url: str) -> tuple[int, dict[str, str], bytes]:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, dict(exc.headers), exc.read()


async def _ask(ws: Any, msg: dict[str, Any]) -> dict[str, Any]:
    await ws.send(json.dumps(msg))
    while True:
        reply = json.loads(await asyncio.wait_for(ws.recv(), 10))
        if reply["type"] == "ack":
            return reply


def test_server_serves_the_page_refuses_commands_without_the_token_and_foreign_origins(
        ) -> None:
    async def main() -> None:
        for token in (None, "the-right-token"):
            src = _Source()
            async with WebView(src, port=0, token=token, rate_hz=50) as view:
                status, headers, body = await asyncio.to_thread(_get, view.url)
                assert status == 200 and b"<canvas id=\"map\"" in body
                assert "default-src 'self'" in headers["Content-Security-Policy"]
                status, headers, _ = await asyncio.to_thread(_get, view.url + "app.js")
                assert status == 200 and "javascript" in headers["Content-Type"]
                assert (await asyncio.to_thread(_get, view.url + "../pyproject.toml"))[0] == 404
                ws_url = view.url.replace("http://", "ws://") + "ws"
                with pytest.raises(InvalidStatus) as refused:
                    async with connect(ws_url, origin="http://evil.example"):  # type: ignore[arg-type]
                        pass
                assert refused.value.response.status_code == 403
                async with connect(ws_url) as ws:
                    hello = json.loads(await ws.recv())
                    assert hello["type"] == "hello" and hello["commands"] is (token is not None)
                    frame = json.loads(await ws.recv())
                    assert frame["type"] == "frame"
                    assert frame["vehicles"][0]["pos_enu_m"] == [1.0, 2.0, 3.0]
                    ack = await _ask(ws, {"type": "command", "cmd": "land", "id": 7})
                    assert ack["id"] == 7 and ack["ok"] is False
                    if token is None:
                        assert ack["error"] == READ_ONLY
                    else:
                        assert ack["error"] == "wrong token: command refused"
                        ack = await _ask(ws, {"type": "command", "cmd": "land",
                                              "token": token})
                        assert ack["ok"] is True and src.commands[0]["cmd"] == "land"
                    ack = await _ask(ws, {"type": "control", "action": "pause"})
                    assert ack["ok"] is False and "replay only" in ack["error"]
                    await ws.send("not json")
                    assert "bad message" in json.loads(await ws.recv())["error"]
            assert token is not None or not src.commands

    asyncio.run(main())


def test_server_on_a_busy_port_is_a_one_line_error() -> None:
    async def main() -> None:
        async with WebView(_Source(), port=0) as first:
            with pytest.raises(GcsError, match=rf"^--web 127.0.0.1:{first.port}: cannot listen"):
                async with WebView(_Source(), port=first.port):
                    pass

    asyncio.run(main())

"""The control socket's JSON-lines protocol, against a real Unix socket."""

from __future__ import annotations

import asyncio
import json
import socket
from pathlib import Path
from typing import Any

import pytest

from gcs_formation.errors import GcsError, LinkError
from gcs_formation.operator.control_socket import ControlClient, ControlServer


async def _handler(req: dict[str, Any]) -> dict[str, Any]:
    if req["cmd"] == "arm" and req.get("vehicle") == "bad":
        raise GcsError("no vehicle named 'bad'")
    if req["cmd"] == "land":
        raise RuntimeError("boom")
    return {"ok": req["cmd"] != "abort",
            "results": [{"vehicle": "v1", "ok": True, "detail": f"{req['cmd']} {req['args']}"}]}


def _raw(path: Path, payload: bytes) -> dict[str, Any]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(10)
        s.connect(str(path))
        s.sendall(payload)
        buf = b""
        while b"\n" not in buf:
            buf += s.recv(65536)
    return json.loads(buf.split(b"\n")[0])


def test_requests_answers_and_refusals(tmp_path: Path) -> None:
    path = tmp_path / "s.sock"

    def client_side() -> list[dict[str, Any]]:
        out = []
        with ControlClient(path, timeout_s=10) as c:
            out.append(c.request("takeoff", vehicle=None, alt_m=4.0))
            out.append(c.request("arm", vehicle="bad"))
            out.append(c.request("land"))
            out.append(c.request("abort"))
        out.append(_raw(path, b'{"id": 3, "cmd": "fly-to-moon"}\n'))
        out.append(_raw(path, b"not json\n"))
        out.append(_raw(path, b'[1, 2]\n'))
        return out

    async def main() -> list[dict[str, Any]]:
        async with ControlServer(path, _handler):
            assert path.exists() and (path.stat().st_mode & 0o777) == 0o600
            return await asyncio.to_thread(client_side)

    takeoff, bad, land, abort, unknown, notjson, notobj = asyncio.run(main())
    assert takeoff["ok"] and takeoff["id"] == 1
    assert takeoff["results"][0]["detail"] == "takeoff {'alt_m': 4.0}"
    assert not bad["ok"] and bad["error"] == "no vehicle named 'bad'"
    assert not land["ok"] and "internal error: RuntimeError: boom" in land["error"]
    assert not abort["ok"] and abort["error"] is None
    assert unknown["id"] == 3 and "unknown command 'fly-to-moon'" in unknown["error"]
    assert "not JSON" in notjson["error"]
    assert "JSON object" in notobj["error"]
    assert not path.exists()  # removed on exit


def test_no_station_is_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(LinkError, match=r"no station is running on .*nothing\.sock"):
        with ControlClient(tmp_path / "nothing.sock", timeout_s=2):
            pass


def test_stale_socket_file_is_replaced_and_live_one_refused(tmp_path: Path) -> None:
    path = tmp_path / "s.sock"
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(path))
    dead.close()  # a socket file nobody listens on: what a killed station leaves

    async def main() -> None:
        async with ControlServer(path, _handler):
            with pytest.raises(GcsError, match="another station is already serving"):
                async with ControlServer(path, _handler):
                    pass
            r = await asyncio.to_thread(lambda: _raw(path, b'{"id": 1, "cmd": "status"}\n'))
            assert r["ok"], r

    asyncio.run(main())

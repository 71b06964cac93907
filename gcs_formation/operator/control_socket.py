"""The station's local control socket: a small JSON-lines protocol over a Unix socket.

Why a Unix socket: the operator commands (``gcs-formation status|arm|...``) are separate short
processes talking to a long-running ``gcs-formation run`` station on the same machine; a Unix
socket is local only, needs no port and is protected by file permissions (created 0600).

Protocol (one JSON object per line, UTF-8, each way):

request::

    {"id": 7, "cmd": "arm", "vehicle": "v2" | null, "args": {"alt_m": 5.0}}

response::

    {"id": 7, "ok": true, "results": [{"vehicle": "v1", "ok": true, "detail": "armed"}, ...],
     "error": null, "state": "...", "status": {...}}

``ok`` is false when any vehicle refused (``results`` says which and why) or when the whole
request was refused (``error`` says why: unknown command, unknown vehicle, wrong state...).
A client may send several requests on one connection; responses come back in order.
Requests are answered one at a time per connection; lines longer than 64 KiB are refused.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import stat
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

from gcs_formation.errors import GcsError, LinkError

MAX_LINE = 64 * 1024

#: Commands the station understands, in the order ``--help`` shows them (the same list as
#: ``operator.commands.COMMANDS``, kept here so that the client imports nothing of the station).
COMMANDS = ("status", "arm", "takeoff", "start", "stop", "land", "rtl", "abort", "heartbeat",
            "retarget", "reshape")

Handler = Callable[[dict[str, Any]], Awaitable[dict[str, Any]]]


def default_socket_path() -> Path:
    """Where ``run`` listens and the operator commands connect when no path is given.

    ``$GCS_FORMATION_SOCKET`` if set, else ``$XDG_RUNTIME_DIR/gcs-formation.sock``, else
    ``/tmp/gcs-formation-<uid>.sock``.
    """
    env = os.environ.get("GCS_FORMATION_SOCKET")
    if env:
        return Path(env)
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and Path(runtime).is_dir():
        return Path(runtime) / "gcs-formation.sock"
    return Path(f"/tmp/gcs-formation-{os.getuid()}.sock")


class ControlServer:
    """Serves :data:`COMMANDS` on a Unix socket; an async context manager.

    ``handler`` gets each decoded request (already checked to be an object with a known
    ``cmd``) and returns the response body; ``id`` is copied back. A handler that raises a
    ``GcsError`` becomes ``{"ok": false, "error": str(exc)}``; any other exception is reported
    the same way (and the server keeps serving) so that a bug never takes the station down
    mid-flight.
    """

    def __init__(self, path: str | Path, handler: Handler):
        self.path = Path(path)
        self._handler = handler
        self._server: asyncio.base_events.Server | None = None
        self._conns: set[asyncio.StreamWriter] = set()

    async def __aenter__(self) -> ControlServer:
        if self._server is not None:
            raise RuntimeError("ControlServer is not re-entrant")
        if len(os.fsencode(self.path)) > 100:
            raise GcsError(f"control socket path too long for a Unix socket: {self.path}")
        self._remove_stale()
        try:
            self._server = await asyncio.start_unix_server(
                self._serve, path=str(self.path), limit=MAX_LINE
            )
        except OSError as exc:
            raise LinkError(f"cannot listen on control socket {self.path}: {exc}") from exc
        with contextlib.suppress(OSError):
            os.chmod(self.path, 0o600)
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        if self._server is not None:
            self._server.close()
            # Closing each connection ends its reader loop (readline returns b"") cleanly.
            for writer in list(self._conns):
                writer.close()
            with contextlib.suppress(Exception):
                await self._server.wait_closed()
            self._server = None
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def _remove_stale(self) -> None:
        """Remove a socket file left by a dead station; refuse if a live one answers."""
        try:
            mode = self.path.lstat().st_mode
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(mode):
            raise GcsError(f"control socket path exists and is not a socket: {self.path}")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(0.5)
        try:
            probe.connect(str(self.path))
        except OSError:
            self.path.unlink()
            return
        finally:
            probe.close()
        raise GcsError(f"another station is already serving {self.path}")

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._conns.add(writer)
        try:
            while True:
                try:
                    line = await reader.readline()
                except (ValueError, asyncio.LimitOverrunError):
                    await _write(writer, {"id": None, "ok": False, "error": "request too long"})
                    return
                if not line:
                    return
                response = await self._answer(line)
                await _write(writer, response)
        except (ConnectionError, BrokenPipeError):
            return
        finally:
            self._conns.discard(writer)
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    async def _answer(self, line: bytes) -> dict[str, Any]:
        try:
            request = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            return {"id": None, "ok": False, "error": f"request is not JSON: {exc}"}
        if not isinstance(request, dict):
            return {"id": None, "ok": False, "error": "request must be a JSON object"}
        rid = request.get("id")
        cmd = request.get("cmd")
        if cmd not in COMMANDS:
            return {"id": rid, "ok": False,
                    "error": f"unknown command {cmd!r} (expected one of {', '.join(COMMANDS)})"}
        request.setdefault("args", {})
        if not isinstance(request["args"], dict):
            return {"id": rid, "ok": False, "error": "args must be a JSON object"}
        vehicle = request.get("vehicle")
        if vehicle is not None and not isinstance(vehicle, str):
            return {"id": rid, "ok": False, "error": "vehicle must be a name or null"}
        try:
            body = await self._handler(request)
        except GcsError as exc:
            body = {"ok": False, "error": str(exc)}
        except Exception as exc:  # keep serving; report the bug to the operator
            body = {"ok": False, "error": f"internal error: {type(exc).__name__}: {exc}"}
        body = dict(body)
        body["id"] = rid
        body.setdefault("results", [])
        body.setdefault("error", None)
        return body


async def _write(writer: asyncio.StreamWriter, obj: dict[str, Any]) -> None:
    writer.write(json.dumps(obj, allow_nan=False, default=_jsonable).encode() + b"\n")
    await writer.drain()


def _jsonable(obj: object) -> object:
    # numpy scalars and arrays reach the status answer; give them plain JSON forms.
    if hasattr(obj, "tolist"):
        return obj.tolist()  # type: ignore[no-any-return]
    if hasattr(obj, "item"):
        return obj.item()  # type: ignore[no-any-return]
    return str(obj)


class ControlClient:
    """Blocking client for the operator commands (short-lived processes; no event loop needed).

    ``timeout_s`` is the wait for each answer: commands such as ``takeoff`` answer only once
    every vehicle acknowledged, so give them time.
    """

    def __init__(self, path: str | Path | None = None, *, timeout_s: float = 60.0):
        self.path = Path(path) if path is not None else default_socket_path()
        self.timeout_s = timeout_s
        self._sock: socket.socket | None = None
        self._buf = b""
        self._next_id = 1

    def __enter__(self) -> ControlClient:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(self.timeout_s)
        try:
            sock.connect(str(self.path))
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            sock.close()
            raise LinkError(
                f"no station is running on {self.path} (start one with `gcs-formation run FILE`)"
            ) from exc
        except OSError as exc:
            sock.close()
            raise LinkError(f"cannot connect to control socket {self.path}: {exc}") from exc
        self._sock = sock
        return self

    def __exit__(self, *exc_info: object) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def request(self, cmd: str, *, vehicle: str | None = None,
                **args: Any) -> dict[str, Any]:
        """Send one request and return the decoded response."""
        if self._sock is None:
            raise RuntimeError("ControlClient used outside `with`")
        rid = self._next_id
        self._next_id += 1
        line = json.dumps({"id": rid, "cmd": cmd, "vehicle": vehicle, "args": args})
        try:
            self._sock.sendall(line.encode() + b"\n")
            while b"\n" not in self._buf:
                chunk = self._sock.recv(65536)
                if not chunk:
                    raise LinkError(f"station closed the control socket {self.path}")
                self._buf += chunk
        except TimeoutError as exc:
            raise LinkError(
                f"no answer from the station on {self.path} within {self.timeout_s:g} s"
            ) from exc
        except OSError as exc:
            raise LinkError(f"control socket {self.path}: {exc}") from exc
        raw, self._buf = self._buf.split(b"\n", 1)
        try:
            response = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise LinkError(f"station sent a malformed answer: {exc}") from exc
        if not isinstance(response, dict):
            raise LinkError("station sent a malformed answer (not an object)")
        return response

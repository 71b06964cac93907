"""The web view: one HTTP + websocket server (the ``websockets`` library) serving the bundled
page (``live/static``: no CDN, the machines in the field have no internet) and pushing frames.

``GET /`` (and the page's own files) is plain HTTP; ``/ws`` is the websocket. A viewer gets a
``hello`` (the scene, the recent history, whether commands are on), then a ``frame`` every
``1/rate_hz`` wall seconds (the same dicts as MQTT's state stream, ``live.view``) and every
``event`` as it happens. The page sends ``command`` messages (arm/land/abort..., only with the
right token) and, in a replay, ``control`` messages (pause, play, speed, seek).

Security: bound to 127.0.0.1 unless a host is named; read-only unless a token is set, and
then a command must carry it (compared in constant time). A websocket whose ``Origin`` is not
the page's own host is refused, so another web site open in the operator's browser cannot
reach the station through it.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import math
import mimetypes
from importlib import resources
from typing import Any
from urllib.parse import urlsplit

from websockets.asyncio.server import Server, ServerConnection, broadcast, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from gcs_formation.errors import GcsError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_RATE_HZ = 20.0
#: With no viewer connected, frames are built this often only (they feed the history a late
#: viewer is sent): the station's event loop is not spent on a page nobody looks at.
IDLE_PERIOD_S = 0.5
#: A viewer whose socket holds more than this unsent (a stalled browser, a slow link) misses
#: frames until it drains: the server's memory stays bounded (frames are counted as dropped).
MAX_BUFFERED_BYTES = 1 << 20
READ_ONLY = ("commands are off: this page is read-only (start the station with --web-token "
             "TOKEN to enable them)")


def parse_web_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` → (host, port); the host defaults to 127.0.0.1 (this machine only).
    ``GcsError`` naming the flag on anything else."""
    host, sep, port_s = str(text).rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    host = host.strip("[]") or DEFAULT_HOST
    try:
        port = int(port_s)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise GcsError(f"--web: expected [HOST:]PORT with a port 0..65535 (got {text!r})")
    return host, port


def _static_files() -> dict[str, tuple[bytes, str]]:
    """The page's files by URL path, read once (the package's ``live/static``)."""
    root = resources.files("gcs_formation.live") / "static"
    files: dict[str, tuple[bytes, str]] = {}
    for entry in root.iterdir():
        if entry.is_file() and not entry.name.startswith("."):
            ctype = mimetypes.guess_type(entry.name)[0] or "application/octet-stream"
            if ctype.startswith("text/") or ctype.endswith("javascript"):
                ctype += "; charset=utf-8"
            files[f"/{entry.name}"] = (entry.read_bytes(), ctype)
    if "/index.html" not in files:
        raise GcsError("live view: the page is missing from the package (live/static)")
    files["/"] = files["/index.html"]
    return files


def _dumps(obj: Any) -> str:
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


class WebView:
    """An async context manager serving ``source`` (``live.view.LiveSource`` or
    ``live.replay.ReplaySource``) on ``host:port`` (port 0: a free one; :attr:`url` tells).
    ``token``: enables commands (None: read-only). ``rate_hz``: frames per wall second.
    ``say``: where the one-line notices go (the URL, a refused command)."""

    def __init__(self, source: Any, *, host: str = DEFAULT_HOST, port: int = 0,
                 token: str | None = None, rate_hz: float = DEFAULT_RATE_HZ,
                 say: Any = None):
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise GcsError(f"live view: rate must be > 0 Hz (got {rate_hz})")
        self.source = source
        self.host = host
        self.port = port
        self.token = token or None
        self.period_s = 1.0 / rate_hz
        self.say = say or (lambda line: None)
        self.clients: set[ServerConnection] = set()
        self.stats = {"frames": 0, "events": 0, "viewers": 0, "commands": 0, "refused": 0,
                      "dropped": 0}
        self._files = _static_files()
        self._server: Server | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._stack: contextlib.AsyncExitStack | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    async def __aenter__(self) -> WebView:
        if self._stack is not None:
            raise RuntimeError("WebView is not re-entrant")
        self._stack = contextlib.AsyncExitStack()
        try:
            self._server = await serve(self._viewer, self.host, self.port,
                                       process_request=self._http, compression=None,
                                       server_header="gcs-formation", max_size=65536)
        except OSError as exc:
            self._stack = None
            raise GcsError(f"--web {self.host}:{self.port}: cannot listen: "
                           f"{exc.strerror or exc}") from None
        self.port = int(self._server.sockets[0].getsockname()[1])
        self._tg = await self._stack.enter_async_context(asyncio.TaskGroup())
        self._tg.create_task(self._push_frames(), name="web: frames")
        self._tg.create_task(self._push_events(), name="web: events")
        self.say(f"live view: {self.url} ("
                 + ("commands enabled with the token" if self.token else "read-only") + ")")
        if self.token and self.host not in ("127.0.0.1", "localhost", "::1"):
            self.say("live view: WARNING: the token travels in clear over plain HTTP on "
                     f"{self.host}; use it on a trusted network only")
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._stack is not None and self._server is not None
        self._server.close(close_connections=True)
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self._server.wait_closed(), timeout=3.0)
        if self._tg is not None:
            for t in list(self._tg._tasks):  # type: ignore[attr-defined]
                t.cancel()
        await self._stack.aclose()
        close = getattr(self.source, "close", None)
        if close is not None:
            close()

    # -- HTTP ------------------------------------------------------------------------------

    def _http(self, connection: ServerConnection, request: Request) -> Response | None:
        path = urlsplit(request.path).path
        if path == "/ws":
            origin = request.headers.get("Origin")
            host = request.headers.get("Host")
            if origin is not None and urlsplit(origin).netloc != host:
                return self._response(403, b"cross-origin websocket refused\n",
                                      "text/plain; charset=utf-8")
            return None
        found = self._files.get(path)
        if found is None:
            return self._response(404, b"not found\n", "text/plain; charset=utf-8")
        return self._response(200, *found)

    @staticmethod
    def _response(status: int, body: bytes, ctype: str) -> Response:
        reason = {200: "OK", 403: "Forbidden", 404: "Not Found"}[status]
        headers = Headers([("Content-Type", ctype), ("Content-Length", str(len(body))),
                           ("Cache-Control", "no-store"),
                           ("X-Content-Type-Options", "nosniff"),
                           ("Content-Security-Policy",
                            "default-src 'self'; connect-src 'self'; img-src 'self' data:")])
        return Response(status, reason, headers, body)

    # -- the websocket ---------------------------------------------------------------------

    def _hello(self) -> str:
        return _dumps({"type": "hello", "commands": self.token is not None,
                       "rate_hz": 1.0 / self.period_s, **self.source.hello()})

    async def _viewer(self, ws: ServerConnection) -> None:
        self.stats["viewers"] += 1
        try:
            await ws.send(self._hello())
            self.clients.add(ws)
            async for raw in ws:
                reply = await self._message(raw)
                await ws.send(_dumps(reply))
                if reply.get("reset"):
                    broadcast(self.clients, self._hello())
        except ConnectionClosed:
            pass
        finally:
            self.clients.discard(ws)

    async def _message(self, raw: str | bytes) -> dict[str, Any]:
        try:
            msg = json.loads(raw)
            if not isinstance(msg, dict):
                raise ValueError("expected a JSON object")
        except ValueError as exc:
            return {"type": "ack", "ok": False, "error": f"bad message: {exc}"}
        ack: dict[str, Any] = {"type": "ack", "id": msg.get("id"), "kind": msg.get("type")}
        kind = msg.get("type")
        try:
            if kind == "control":
                control = getattr(self.source, "control", None)
                if control is None:
                    return {**ack, "ok": False, "error": "pause/speed work in a replay only"}
                return {**ack, **control(msg)}
            if kind != "command":
                return {**ack, "ok": False, "error": f"unknown message type {kind!r}"}
            if self.token is None:
                self.stats["refused"] += 1
                return {**ack, "ok": False, "error": READ_ONLY}
            given = msg.get("token")
            if not isinstance(given, str) or not hmac.compare_digest(
                    given.encode(), self.token.encode()):
                self.stats["refused"] += 1
                self.say(f"live view: {msg.get('cmd')!r} refused: wrong token")
                return {**ack, "ok": False, "error": "wrong token: command refused"}
            self.stats["commands"] += 1
            return {**ack, **(await self.source.command(msg))}
        except GcsError as exc:
            return {**ack, "ok": False, "error": str(exc)}
        except Exception as exc:  # a bug must not take the view (or the station) down
            return {**ack, "ok": False, "error": f"internal error: {type(exc).__name__}: {exc}"}

    async def _push_frames(self) -> None:
        loop = asyncio.get_running_loop()
        due = loop.time()
        built = -math.inf
        while True:
            due += self.period_s
            now = loop.time()
            if now - due > self.period_s:
                due = now   # fell behind (a stall): no burst of stale frames
            await asyncio.sleep(max(0.0, due - now))
            if not self.clients and loop.time() - built < IDLE_PERIOD_S:
                continue    # nobody watches: a frame now and then, for a late viewer's history
            built = loop.time()
            try:
                frame = self.source.frame()
                text = _dumps(frame)
            except Exception as exc:  # never stop the station for a view's sake
                self.say(f"live view: frame failed: {type(exc).__name__}: {exc}")
                await asyncio.sleep(1.0)
                continue
            self.stats["frames"] += 1
            self._send_all(text)

    async def _push_events(self) -> None:
        while True:
            ev = await self.source.next_event()
            self.stats["events"] += 1
            if self.clients:
                self._send_all(_dumps({"type": "event", **ev}))

    def _send_all(self, text: str) -> None:
        """To every viewer at once, without waiting for any (``broadcast``), but not to one
        whose socket is already full (see ``MAX_BUFFERED_BYTES``)."""
        ready = []
        for ws in self.clients:
            transport = ws.transport
            if transport is not None and (transport.get_write_buffer_size()
                                          > MAX_BUFFERED_BYTES):
                self.stats["dropped"] += 1
            else:
                ready.append(ws)
        if ready:
            broadcast(ready, text)

"""A local mosquitto broker with a password file and an ACL, for ``demo --mqtt`` and the tests.

Never a public broker: it listens on 127.0.0.1 only, on a free port, and every client logs in.
Roles (docs/mqtt.md#broker-and-acl), under ``ROOT`` = ``<prefix>/+`` (every flight):

- the station (``station``): writes ``ROOT/{online,state/#,formation,events,ack/#}``, reads
  ``ROOT/cmd/#``;
- an operator (``operators``): writes only ``ROOT/cmd/<its name>``, reads ``ROOT/ack/<its
  name>`` and the state topics;
- a dashboard (``dashboards``): reads the state topics, writes nothing;
- an agent (``agents``, the distributed mode, docs/distributed.md): writes only
  ``ROOT/agent/<its name>/#``, reads ``ROOT/agent/#``, the commands ``ROOT/cmd/#`` and the
  state topics; operators and dashboards also read the agents' ``nav``, ``online`` and
  ``events``, an operator its acks ``ROOT/agent/+/ack/<its name>``;
- a bridge (``bridges``: another broker's ``connection`` logging in here): reads and writes
  everything under the prefix.

Passwords are random, written to ``<workdir>/passwords/<user>`` (mode 0600) for the clients;
mosquitto's own password file holds their hashes (``mosquitto_passwd``).
"""

from __future__ import annotations

import contextlib
import getpass
import os
import secrets
import shutil
import socket
import subprocess
import time
from pathlib import Path

from gcs_formation.errors import GcsError

STATE_TOPICS = ("online", "state/#", "formation", "events")
#: What operators and dashboards may read of the agents (the distributed mode).
AGENT_TOPICS = ("agent/+/nav", "agent/+/online", "agent/+/events")


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _die_with_parent() -> None:
    """In the child before exec (Linux): SIGTERM when the process that started it dies, so a
    killed demo or test leaves no broker behind."""
    with contextlib.suppress(Exception):
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)


def acl_text(prefix: str, *, station: str, operators: list[str], dashboards: list[str],
             agents: list[str], bridges: list[str] | None = None) -> str:
    root = f"{prefix}/+"
    lines = ["# written by gcs_formation.mqtt.broker: one block per user", ""]
    lines += [f"user {station}"]
    lines += [f"topic write {root}/{t}" for t in ("online", "state/#", "formation", "events",
                                                  "ack/#")]
    lines += [f"topic read {root}/cmd/#", ""]
    for op in operators:
        lines += [f"user {op}", f"topic write {root}/cmd/{op}", f"topic read {root}/ack/{op}",
                  f"topic read {root}/agent/+/ack/{op}"]
        lines += [f"topic read {root}/{t}" for t in STATE_TOPICS + AGENT_TOPICS] + [""]
    for d in dashboards:
        lines += [f"user {d}"] + [f"topic read {root}/{t}" for t in STATE_TOPICS + AGENT_TOPICS]
        lines += [""]
    for a in agents:
        lines += [f"user {a}", f"topic write {root}/agent/{a}/#", f"topic read {root}/agent/#",
                  f"topic read {root}/cmd/#"]
        lines += [f"topic read {root}/{t}" for t in STATE_TOPICS] + [""]
    for b in bridges or []:
        lines += [f"user {b}", f"topic readwrite {prefix}/#", ""]
    return "\n".join(lines) + "\n"


class LocalBroker:
    """``with LocalBroker(workdir, operators=["alice"]) as b:`` runs ``mosquitto -c`` on a free
    127.0.0.1 port until exit. ``b.url``, ``b.password_file(user)``; ``stop()`` / ``start()``
    take it down and bring it back on the same port (a broker lost mid-flight).

    ``verbose``: mosquitto logs everything (denied publishes included) to ``b.log_path``.
    ``tls``: (CA, server certificate, server key) PEM files: the listener speaks TLS only.
    """

    def __init__(self, workdir: str | Path, *, prefix: str = "gcs-formation",
                 station: str = "station", operators: tuple[str, ...] | list[str] = ("operator",),
                 dashboards: tuple[str, ...] | list[str] = ("dashboard",),
                 agents: tuple[str, ...] | list[str] = (), port: int | None = None,
                 verbose: bool = True, tls: tuple[Path, Path, Path] | None = None,
                 bridges: tuple[str, ...] | list[str] = (), extra_conf: list[str] | None = None):
        exe = shutil.which("mosquitto") or (
            "/usr/sbin/mosquitto" if Path("/usr/sbin/mosquitto").is_file() else None)
        if exe is None:
            raise GcsError("mosquitto not found (Debian: apt-get install mosquitto "
                           "mosquitto-clients; or give a broker with --mqtt URL)")
        self.exe = exe
        self.dir = Path(workdir)
        self.prefix = prefix
        self.station = station
        self.operators = list(operators)
        self.dashboards = list(dashboards)
        self.agents = list(agents)
        #: Users another broker's ``connection`` bridge logs in as (read/write everything).
        self.bridges = list(bridges)
        #: Lines appended to mosquitto.conf (a ``connection`` bridge to another broker).
        self.extra_conf = list(extra_conf or [])
        self.port = port or _free_tcp_port()
        self.verbose = verbose
        #: (CA certificate, server certificate, server key): the listener speaks TLS only.
        self.tls = tls
        self.log_path = self.dir / "mosquitto.log"
        self.conf_path = self.dir / "mosquitto.conf"
        self._proc: subprocess.Popen[bytes] | None = None
        self._passwords: dict[str, str] = {}

    @property
    def url(self) -> str:
        return f"{'mqtts' if self.tls else 'mqtt'}://127.0.0.1:{self.port}"

    @property
    def users(self) -> list[str]:
        return [self.station, *self.operators, *self.dashboards, *self.agents, *self.bridges]

    def password_file(self, user: str) -> Path:
        return self.dir / "passwords" / user

    def password(self, user: str) -> str:
        return self._passwords[user]

    def _configure(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        (self.dir / "passwords").mkdir(mode=0o700, exist_ok=True)
        pw_db = self.dir / "mosquitto.passwd"
        _write_private(pw_db, "")
        passwd = shutil.which("mosquitto_passwd") or "/usr/bin/mosquitto_passwd"
        for user in self.users:
            pw = secrets.token_urlsafe(18)
            self._passwords[user] = pw
            _write_private(self.password_file(user), pw + "\n")
            r = subprocess.run([passwd, "-b", str(pw_db), user, pw], capture_output=True,
                               text=True, timeout=30)
            if r.returncode != 0:
                raise GcsError(f"mosquitto_passwd failed for {user}: {r.stderr.strip()}")
        acl = self.dir / "mosquitto.acl"
        _write_private(acl, acl_text(self.prefix, station=self.station,
                                     operators=self.operators, dashboards=self.dashboards,
                                     agents=self.agents, bridges=self.bridges))
        conf = [
            f"listener {self.port} 127.0.0.1",
            *([] if self.tls is None else [f"cafile {self.tls[0]}", f"certfile {self.tls[1]}",
                                           f"keyfile {self.tls[2]}"]),
            "allow_anonymous false",
            f"password_file {pw_db}",
            f"acl_file {acl}",
            "persistence false",
            # Small messages (a command, its ack) must not wait for Nagle's delayed ACK.
            "set_tcp_nodelay true",
            f"log_dest file {self.log_path}",
            # As root mosquitto would drop to user 'mosquitto', who cannot read these 0600
            # files; run it as whoever we are.
            f"user {getpass.getuser()}",
        ]
        conf += ["log_type all"] if self.verbose else ["log_type error", "log_type warning",
                                                      "log_type notice"]
        conf += self.extra_conf
        _write_private(self.conf_path, "\n".join(conf) + "\n")

    def start(self, timeout_s: float = 15.0) -> None:
        if self._proc is not None and self._proc.poll() is None:
            return
        if not self._passwords or not self.conf_path.exists():
            # A first start always writes its own files: a workdir left by an earlier broker
            # holds another port and other passwords. A restart (stop, start) keeps them.
            self._configure()
        self._proc = subprocess.Popen([self.exe, "-c", str(self.conf_path)],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                      preexec_fn=_die_with_parent)
        deadline = time.monotonic() + timeout_s
        while True:
            if self._proc.poll() is not None:
                err = (self._proc.stderr.read() if self._proc.stderr else b"").decode()
                log = self.log_path.read_text() if self.log_path.exists() else ""
                raise GcsError(f"mosquitto exited ({self._proc.returncode}): "
                               f"{(err or log).strip()[-500:]}")
            with contextlib.suppress(OSError), socket.create_connection(
                    ("127.0.0.1", self.port), timeout=0.5):
                return
            if time.monotonic() > deadline:
                self.stop()
                raise GcsError(f"mosquitto did not listen on 127.0.0.1:{self.port} within "
                               f"{timeout_s:g} s")
            time.sleep(0.05)

    def stop(self) -> None:
        p = self._proc
        if p is None:
            return
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if p.stderr is not None:
            p.stderr.close()
        self._proc = None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def sub_command(self, topic: str = "gcs-formation/#", user: str | None = None) -> str:
        """The ``mosquitto_sub`` line that watches the broker as a dashboard."""
        user = user or (self.dashboards[0] if self.dashboards else self.station)
        return (f"mosquitto_sub -h 127.0.0.1 -p {self.port} -u {user} "
                f"-P \"$(cat {self.password_file(user)})\" -t '{topic}' -v")

    def __enter__(self) -> LocalBroker:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

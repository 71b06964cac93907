"""``mqtts://`` with ``station.mqtt.tls.ca_file``: the bridge talks TLS to a real mosquitto
whose certificate a throw-away CA signed (openssl); a client that does not trust that CA is
refused by the TLS handshake, one that does gets the state stream and acks."""

from __future__ import annotations

import asyncio
import os
import signal
import ssl
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from gcs_formation.emulator import EmulatorProcess
from gcs_formation.errors import LinkError
from gcs_formation.mqtt.auth import read_key_file, write_key_file
from gcs_formation.mqtt.broker import LocalBroker
from gcs_formation.mqtt.client import send_command
from tests.test_station_flight import scenario


def make_ca(d: Path) -> tuple[Path, Path, Path]:
    """A CA and a server certificate for 127.0.0.1 signed by it (PEM files)."""
    def ossl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)
    ca_key, ca, key, csr, crt = (d / n for n in ("ca.key", "ca.pem", "server.key",
                                                 "server.csr", "server.pem"))
    ossl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(ca_key), "-out",
         str(ca), "-days", "2", "-subj", "/CN=gcs-formation test CA")
    ossl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(csr),
         "-subj", "/CN=127.0.0.1")
    ext = d / "san.ext"
    ext.write_text("subjectAltName=IP:127.0.0.1\n")
    ossl("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key),
         "-CAcreateserial", "-out", str(crt), "-days", "2", "-extfile", str(ext))
    for p in (key, ca_key):
        os.chmod(p, 0o600)
    return ca, crt, key


@pytest.mark.slow
def test_the_bridge_over_tls(tmp_path: Path) -> None:
    ca, crt, key = make_ca(tmp_path)
    with LocalBroker(tmp_path / "broker", operators=["alice"], tls=(ca, crt, key)) as broker:
        assert broker.url.startswith("mqtts://")
        path, fleet, _ = scenario(tmp_path, n=1)
        write_key_file(tmp_path / "alice.key")
        raw = yaml.safe_load(path.read_text())
        raw["name"] = "tls-flight"
        raw["station"]["mqtt"] = {
            "url": broker.url, "username": "station",
            "password_file": str(broker.password_file("station")),
            "tls": {"ca_file": str(ca)}, "operators": {"alice": "alice.key"}}
        path.write_text(yaml.safe_dump(raw))
        root = "gcs-formation/tls-flight"
        trusted = ssl.create_default_context(cafile=str(ca))

        def status(tls: ssl.SSLContext) -> dict:
            return asyncio.run(send_command(
                "127.0.0.1", broker.port, username="alice", password=broker.password("alice"),
                operator="alice", key=read_key_file(tmp_path / "alice.key", "alice"),
                topic_root=root, cmd="status", timeout_s=60, tls=tls))

        with EmulatorProcess(fleet, workdir=tmp_path):
            station = subprocess.Popen(
                [sys.executable, "-m", "gcs_formation", "run", str(path), "--socket",
                 str(tmp_path / "s.sock"), "--speedup", "2", "--no-table"],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                env=dict(os.environ, PYTHONUNBUFFERED="1"))
            lines: list[str] = []
            pump = threading.Thread(target=lambda: lines.extend(station.stderr),  # type: ignore[arg-type]
                                    daemon=True)
            pump.start()
            try:
                # Commands go to whoever is subscribed: wait until the station is.
                deadline = time.monotonic() + 90
                while not any("mqtt: connected to" in x for x in lines):
                    assert station.poll() is None and time.monotonic() < deadline, \
                        "".join(lines)[-2000:]
                    time.sleep(0.2)
                ack = status(trusted)
                assert ack["accepted"] and ack["ok"] and ack["status"]["state"] == "connected"
                with pytest.raises(LinkError, match="CERTIFICATE_VERIFY_FAILED"):
                    status(ssl.create_default_context())   # the system CAs: not ours
            finally:
                station.send_signal(signal.SIGINT)
                station.wait(timeout=60)
                pump.join(5)
    err = "".join(lines)
    assert f"mqtt: connected to {broker.url}" in err, err[-2000:]

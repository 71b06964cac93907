"""``station.mqtt`` in the flight file and ``--mqtt URL``: validated at load, one-line errors."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from gcs_formation.config import load_config, mqtt_config
from gcs_formation.errors import ConfigError

DATA = Path(__file__).parent / "data" / "station-three.yaml"


def write(tmp_path: Path, mqtt: object) -> Path:
    raw = yaml.safe_load(DATA.read_text())
    raw["station"]["mqtt"] = mqtt
    path = tmp_path / "flight.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def test_every_key_is_read_with_files_beside_the_flight_file(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, {
        "url": "mqtts://station@broker.local", "password_file": "secrets/station.pass",
        "topic_root": "/fleet/one/", "rate_hz": 10, "tls": {"ca_file": "ca.pem"},
        "operators": {"alice": "keys/alice.key"}, "max_skew_s": 2, "nonce_cache": 500,
        "on_broker_loss": "hold", "broker_loss_after_s": 3})).station.mqtt
    assert cfg is not None
    assert (cfg.host, cfg.port, cfg.username) == ("broker.local", 8883, "station")
    assert cfg.password_file == tmp_path / "secrets" / "station.pass"
    assert cfg.topic_root == "fleet/one" and cfg.rate_hz == 10
    assert cfg.tls is not None and cfg.tls.ca_file == tmp_path / "ca.pem"
    assert cfg.operators == (("alice", tmp_path / "keys" / "alice.key"),)
    assert (cfg.max_skew_s, cfg.nonce_cache, cfg.on_broker_loss, cfg.broker_loss_after_s) == (
        2, 500, "hold", 3)
    plain = load_config(write(tmp_path, {"url": "mqtt://127.0.0.1"})).station.mqtt
    assert plain is not None and (plain.port, plain.tls, plain.rate_hz) == (1883, None, 5.0)


@pytest.mark.parametrize("mqtt, error", [
    ({"url": "http://x"}, "station.mqtt.url: expected mqtt://host[:port] or mqtts://host[:port]"
                          " (got scheme 'http')"),
    ({"url": "mqtt://u:secret@h"}, "station.mqtt.url: a password in the URL is refused; use "
                                   "station.mqtt.password_file"),
    ({"url": "mqtt://h:99999"}, "station.mqtt.url: Port out of range 0-65535"),
    ({"rate_hz": 5}, "station.mqtt.url: required (e.g. mqtt://127.0.0.1:1883)"),
    ({"url": "mqtt://h", "rate_hz": 0}, "station.mqtt.rate_hz: expected a number > 0 (got 0)"),
    ({"url": "mqtt://h", "rate": 5}, "station.mqtt.rate: expected a known key (got 'rate'; did "
                                     "you mean 'rate_hz'?)"),
    ({"url": "mqtt://h", "topic_root": "a/+/b"}, "station.mqtt.topic_root: expected a topic "
                                                 "without wildcards (got 'a/+/b')"),
    ({"url": "mqtt://h", "on_broker_loss": "panic"}, "station.mqtt.on_broker_loss: expected "
                                                     "one of continue, hold, land"),
    ({"url": "mqtt://h", "operators": {"a b": "k"}}, "station.mqtt.operators.a b: expected an "
                                                     "operator id of letters, digits, - and _"),
    ({"url": "mqtt://h", "tls": {"cert_file": "c.pem"}}, "station.mqtt.tls: cert_file and "
                                                         "key_file go together"),
])
def test_bad_mqtt_settings_name_the_key(tmp_path: Path, mqtt: dict, error: str) -> None:
    with pytest.raises(ConfigError) as e:
        load_config(write(tmp_path, mqtt))
    assert error in str(e.value)
    assert "\n" not in str(e.value)


def test_the_mqtt_flag_overrides_the_file_url_and_keeps_the_rest(tmp_path: Path) -> None:
    base = load_config(write(tmp_path, {"url": "mqtt://a", "rate_hz": 2,
                                        "username": "st"})).station.mqtt
    got = mqtt_config("mqtt://127.0.0.1:1999", base=base)
    assert (got.host, got.port, got.rate_hz, got.username) == ("127.0.0.1", 1999, 2, "st")
    with pytest.raises(ConfigError, match=r"--mqtt 'tcp://x': expected mqtt://"):
        mqtt_config("tcp://x")


def test_a_bad_mqtt_url_on_the_command_line_is_one_line(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "gcs_formation", "fly", str(DATA), "--mqtt",
                        "mqtt://user:pw@127.0.0.1"], capture_output=True, text=True,
                       timeout=60, env=dict(os.environ))
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "gcs-formation: error: --mqtt 'mqtt://user:***@127.0.0.1': a password in the URL is "
        "refused; use station.mqtt.password_file"]

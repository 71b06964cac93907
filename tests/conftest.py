"""Suite-wide settings and shared fixtures.

The station's default flight logs go to a temporary folder: ``fly`` and ``run`` write
``logs/NAME-TIME.tlog`` in the current folder by default; the many tests that run them without
``--tlog`` would leave those in the checkout.

``broker``: a real mosquitto (installed by .ci/run from Debian's packages) on a free 127.0.0.1
port, with a password file and an ACL: operators ``alice`` and ``bob`` may publish commands on
their own topic, ``dashboard`` only reads, ``station`` writes its own topics
(gcs_formation/mqtt/broker.py). Never a public broker.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from gcs_formation.mqtt.broker import LocalBroker


@pytest.fixture(autouse=True, scope="session")
def _flight_logs_in_a_temporary_folder(tmp_path_factory: pytest.TempPathFactory
                                       ) -> Iterator[None]:
    old = os.environ.get("GCS_FORMATION_LOG_DIR")
    os.environ["GCS_FORMATION_LOG_DIR"] = str(tmp_path_factory.mktemp("flight-logs"))
    yield
    if old is None:
        os.environ.pop("GCS_FORMATION_LOG_DIR", None)
    else:
        os.environ["GCS_FORMATION_LOG_DIR"] = old


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[LocalBroker]:
    with LocalBroker(tmp_path / "broker", operators=["alice", "bob"],
                     dashboards=["dashboard"], agents=["agent-a"]) as b:
        yield b

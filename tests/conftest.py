"""Shared fixtures. ``broker``: a real mosquitto (installed by .ci/run from Debian's packages)
on a free 127.0.0.1 port, with a password file and an ACL: operators ``alice`` and ``bob`` may
publish commands on their own topic, ``dashboard`` only reads, ``station`` writes its own
topics (gcs_formation/station/broker.py). Never a public broker."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from gcs_formation.station.broker import LocalBroker


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[LocalBroker]:
    with LocalBroker(tmp_path / "broker", operators=["alice", "bob"],
                     dashboards=["dashboard"], agents=["agent-a"]) as b:
        yield b

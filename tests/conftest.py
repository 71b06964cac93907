"""Suite-wide settings: the station's default flight logs go to a temporary folder.

``fly`` and ``run`` write ``logs/NAME-TIME.tlog`` in the current folder by default; the many
tests that run them without ``--tlog`` would leave those in the checkout.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest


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

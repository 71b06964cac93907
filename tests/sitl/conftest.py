"""The ``sitl`` tier: every test under tests/sitl/ flies real PX4 SIH / ArduCopter SITL.

Each is marked ``sitl`` here (the main suite runs ``-m "not sitl"``; .ci/run runs the tier in
its own invocation afterwards). ``sitl_dir``: ``$SITL_DIR`` when it is set (.ci/run unpacks
the prebuilt binaries there), else the kit's prebuilt binaries unpacked into a temporary
folder (about 1 s). Without the kit the tests are skipped with the reason; with ``CI=true``
a missing kit is a failure, not a skip. Each flight's figures are printed in the terminal
summary, one line per flight (visible under ``-q``).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.sitl import kit


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        if here in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.sitl)


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if kit.FIGURES:
        terminalreporter.section("SITL flights (figures per flight)")
        for line in kit.FIGURES:
            terminalreporter.write_line(line)


def _absent(reason: str) -> None:
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI=true and the SITL tier cannot run: {reason}", pytrace=False)
    pytest.skip(reason)


@pytest.fixture(scope="session")
def sitl_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    given = os.environ.get("SITL_DIR")
    path = Path(given) if given else None
    if (why := kit.kit_missing(path)) is not None:
        _absent(why)
    if path is None:
        path = tmp_path_factory.mktemp("sitl-dir")
        kit.install(path)
    return path


@pytest.fixture(scope="session")
def sitl_run_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where the instances' run folders go: under ``$SITL_RUN_ROOT`` when set (.ci/run's
    EXIT trap stops whatever a killed pytest left there), else a temporary folder."""
    root = os.environ.get("SITL_RUN_ROOT")
    if root:
        path = Path(root).resolve()
        path.mkdir(parents=True, exist_ok=True)
        return path
    return tmp_path_factory.mktemp("sitl-run")

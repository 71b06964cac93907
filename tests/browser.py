"""A real headless Chromium for the live view's tests: Debian's ``chromium`` and
``chromedriver`` (installed by .ci/run), driven by selenium, which is given both paths and so
never looks for (or downloads) a browser of its own.

``headless_chromium()`` skips the test, saying why, when either is missing on this machine.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from typing import Any

import pytest

CHROMIUM_PATHS = ("/usr/bin/chromium", "/usr/bin/chromium-browser")
DRIVER_PATHS = ("/usr/bin/chromedriver", "/usr/lib/chromium/chromedriver")


def _first(paths: tuple[str, ...], name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    return next((p for p in paths if os.path.exists(p)), None)


@contextlib.contextmanager
def headless_chromium(width: int = 1400, height: int = 1000) -> Iterator[Any]:
    """A selenium WebDriver on headless Chromium; quits (and so stops the browser) on exit."""
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        pytest.skip("selenium is not installed (pip install -e '.[test]')")
    chromium = _first(CHROMIUM_PATHS, "chromium")
    driver_path = _first(DRIVER_PATHS, "chromedriver")
    if chromium is None or driver_path is None:
        pytest.skip("Debian's chromium and chromium-driver are not installed here "
                    "(bash .ci/run installs them)")
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--disable-extensions", "--no-first-run", "--mute-audio",
                f"--window-size={width},{height}"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(driver_path), options=opts)
    try:
        driver.set_page_load_timeout(30)
        yield driver
    finally:
        driver.quit()


def wait_until(driver: Any, what: str, cond: Any, timeout_s: float = 60.0) -> Any:
    """Poll ``cond(driver)`` until it returns something truthy (returned); fail naming
    ``what`` after ``timeout_s`` (a bound so a broken page fails the test, not hangs it)."""
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.support.ui import WebDriverWait

    try:
        return WebDriverWait(driver, timeout_s, poll_frequency=0.05).until(cond)
    except TimeoutException:
        pytest.fail(f"the page never showed {what} within {timeout_s:g} s")

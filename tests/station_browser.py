"""The browser tests' helpers: skip cleanly where the browser cannot run."""

import pytest

from pbd_robot.station.browser import Served, browser_missing, chromium, wait_for  # noqa: F401


def need_browser():
    pytest.importorskip("fastapi")
    why = browser_missing()
    if why:
        pytest.skip(why)

"""The browser tests' helpers: skip cleanly where the browser cannot run, unless
PBD_REQUIRE_BROWSER=1 (as in CI, whose .ci/run installs it): then fail."""

import os

import pytest

from pbd_robot.station.browser import Served, browser_missing, chromium, wait_for  # noqa: F401


def need_browser():
    pytest.importorskip("fastapi")
    why = browser_missing()
    if why and os.environ.get("PBD_REQUIRE_BROWSER") == "1":
        pytest.fail(f"PBD_REQUIRE_BROWSER=1 but {why}")
    if why:
        pytest.skip(why)

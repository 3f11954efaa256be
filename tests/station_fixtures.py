"""Shared helpers of the station tests: a station on a temporary data folder and an HTTP
client that talks to it as a script (bearer token) or as the page (session cookie)."""

from __future__ import annotations

import warnings

import pytest

pytest.importorskip("fastapi")

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from pbd_robot.station.app import create_app   # noqa: E402
from pbd_robot.station.service import Station   # noqa: E402
from pbd_robot.station.storage import Store     # noqa: E402

TOKEN = "t0ken-for-tests-" + "x" * 24
BASE = "http://127.0.0.1:8765"
ORIGIN = BASE
BEARER = {"Authorization": f"Bearer {TOKEN}"}


def make_station(tmp_path, **kw):
    store = Store(tmp_path / "data")
    station = Station(store, sim_workers=kw.pop("sim_workers", 0), **kw)
    app = create_app(station, TOKEN)
    return station, app


def client(app, **kw) -> TestClient:
    return TestClient(app, base_url=BASE, **kw)


def logged_in(app) -> TestClient:
    """A client holding the session cookie, as the page does after opening the printed address."""
    c = client(app)
    r = c.get(f"/?token={TOKEN}", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/"
    return c


def ws(path: str) -> str:
    """A WebSocket address on the station's loopback host (TestClient defaults to 'testserver')."""
    return "ws://127.0.0.1:8765" + path

"""The station's security: every route but /api/health answers 401 without the token
(found by walking the app's route table, so a new route cannot slip past), the token is
exchanged for an HttpOnly SameSite=Strict cookie and leaves the address bar, cross-origin
state-changing requests and foreign Host headers are refused, a non-loopback bind needs
--allow-remote, and request names never leave --data."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
from starlette.routing import Mount, WebSocketRoute
from starlette.testclient import WebSocketDenialResponse

from station_fixtures import BEARER, ORIGIN, TOKEN, client, logged_in, make_station, ws

import pbd_robot


@pytest.fixture()
def app(tmp_path):
    station, app = make_station(tmp_path)
    yield app
    station.close()


def _concrete(path: str) -> str:
    return re.sub(r"\{[^}]+\}", "1", path)


def _all_requests(app):
    """(kind, method, path) for every route of the application."""
    out = []
    for r in app.fastapi.routes:
        if isinstance(r, Mount):
            out.append(("http", "GET", r.path + "/app.js"))
            out.append(("http", "GET", r.path + "/vendor/three/three.module.js"))
        elif isinstance(r, WebSocketRoute) or type(r).__name__ == "APIWebSocketRoute":
            out.append(("ws", "WEBSOCKET", _concrete(r.path)))
        else:
            for m in sorted(r.methods or ()):
                out.append(("http", m, _concrete(r.path)))
    return out


def test_every_route_but_health_needs_the_token(app):
    reqs = _all_requests(app)
    kinds = {k for k, _, _ in reqs}
    assert kinds == {"http", "ws"} and len(reqs) > 25          # the table was really walked
    c = client(app)
    public = []
    for kind, method, path in reqs:
        if kind == "ws":
            with pytest.raises(WebSocketDenialResponse) as e:
                with c.websocket_connect(ws(path), headers={"origin": ORIGIN}):
                    pass
            assert e.value.status_code == 401, path
            continue
        r = c.request(method, path, headers={"origin": ORIGIN})
        if r.status_code != 401:
            public.append((method, path, r.status_code))
    assert public == [("GET", "/api/health", 200), ("HEAD", "/api/health", 405)] or \
        public == [("GET", "/api/health", 200)], public
    # a wrong token or a made-up session is no better than none
    assert c.get("/api/status", headers={"Authorization": "Bearer " + TOKEN[:-1] + "y"}).status_code == 401
    assert c.get("/api/status", cookies={"pbd_station_session": "guessed"}).status_code == 401
    # the login page is the only thing shown without a session (status 401, no data)
    r = c.get("/")
    assert r.status_code == 401 and "token" in r.text and "station_session" not in r.text


def test_token_exchanged_for_a_strict_httponly_cookie(app):
    c = client(app)
    r = c.get(f"/?token={TOKEN}", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/"    # the token leaves the address bar
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and TOKEN not in cookie
    assert c.get("/api/status").status_code == 200
    assert c.get("/").status_code == 200
    with c.websocket_connect(ws("/api/events"), headers={"origin": ORIGIN}) as sock:
        assert sock.receive_json()["type"] == "status"
    bad = client(app).get("/?token=wrong", follow_redirects=False)
    assert bad.status_code == 401 and "set-cookie" not in bad.headers


def test_cross_origin_state_change_is_refused(app):
    c = logged_in(app)
    for origin in ("http://evil.example", "http://127.0.0.1:9999", "null"):
        r = c.post("/api/stop", headers={"origin": origin})
        assert r.status_code == 403, origin
        with pytest.raises(WebSocketDenialResponse) as e:
            with c.websocket_connect(ws("/api/events"), headers={"origin": origin}):
                pass
        assert e.value.status_code == 403
    assert c.post("/api/stop", headers={"origin": ORIGIN}).status_code == 200
    # the cookie without any Origin is a browser that hides where it comes from: refused
    assert c.post("/api/stop").status_code == 403
    # a cross-site fetch is refused even if it claims our origin
    assert c.post("/api/stop", headers={"origin": ORIGIN, "sec-fetch-site": "cross-site"}).status_code == 403
    # scripts: the bearer token without Origin is fine
    assert client(app).post("/api/stop", headers=BEARER).status_code == 200


def test_foreign_host_header_is_refused(app):
    """DNS rebinding: a page on another name that resolves to 127.0.0.1 sends its own Host."""
    c = client(app)
    r = c.get("/api/status", headers={**BEARER, "host": "evil.example:8765"})
    assert r.status_code == 403
    assert c.get("/api/health", headers={"host": "evil.example"}).status_code == 403
    assert c.get("/api/status", headers={**BEARER, "host": "localhost:8765"}).status_code == 200


def test_traversal_in_upload_and_download_names_is_refused(app, tmp_path):
    c = client(app, headers=BEARER)
    pid = c.post("/api/programs").json()["program_id"]
    secret = tmp_path / "secret.txt"
    secret.write_text("not yours")
    for name in ("../../secret.txt", "..%2F..%2Fsecret.txt", "%2e%2e", ".hidden", "a/../../b", str(secret)):
        r = c.get(f"/api/programs/{pid}/files/{name}")
        assert r.status_code in (400, 404, 422), (name, r.status_code)   # 422: normalised onto another route
        assert "not yours" not in r.text
    for kind in ("../stereo", "..%2Fstereo", "stereo.yaml/../../x"):
        r = c.put(f"/api/cell/files/{kind}", content=b"x")
        assert r.status_code in (400, 404, 405), kind
    r = c.post("/api/programs", params={"name": "../escape"})
    assert r.status_code == 400
    data = tmp_path / "data"
    assert sorted(p.name for p in data.parent.iterdir()) == ["data", "secret.txt"]


def test_uploads_are_size_limited_and_read_by_the_cli_readers(app, tmp_path):
    c = client(app, headers=BEARER)
    r = c.put("/api/cell/files/handeye", content=b"x" * ((1 << 20) + 1))
    assert r.status_code == 413
    r = c.put("/api/cell/files/handeye", content=b"T_base_cam: [1, 2, 3]\n")
    assert r.status_code == 400 and "handeye" in r.json()["detail"]
    before = c.get("/api/cell").json()["files"]["handeye"]["version"]
    from pbd_robot.resources import packaged_file
    good = packaged_file("calib", "handeye.yaml")
    r = c.put("/api/cell/files/handeye", content=good.read_bytes())
    assert r.status_code == 200 and r.json()["version"] == before + 1
    pid = c.post("/api/programs").json()["program_id"]
    r = c.post(f"/api/programs/{pid}/demonstrations", content=b'{"format": "nope"}\n')
    assert r.status_code == 400 and "format" in r.json()["detail"]
    # nothing half-written was left behind
    assert not list((tmp_path / "data").rglob(".upload-*"))


def test_serve_refuses_a_remote_bind_without_allow_remote(tmp_path):
    pkg_root = str(Path(pbd_robot.__file__).resolve().parent.parent)
    r = subprocess.run([sys.executable, "-m", "pbd_robot", "serve", "--host", "0.0.0.0", "--data", str(tmp_path / "d")],
                       capture_output=True, text=True, timeout=120, env={"PYTHONPATH": pkg_root, "PATH": "/usr/bin:/bin"})
    assert r.returncode == 1 and "--allow-remote" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "d").exists()
    from pbd_robot.station.server import check_bind
    from pbd_robot.errors import InputError
    for host in ("127.0.0.1", "::1", "localhost", "127.0.0.2"):
        check_bind(host, False)
    for host in ("0.0.0.0", "192.168.1.20", "::", "example.org"):
        with pytest.raises(InputError):
            check_bind(host, False)
        check_bind(host, True)


def test_serve_says_how_to_install_the_extra_when_missing(monkeypatch, capsys):
    import pbd_robot.station as station_pkg
    from pbd_robot.cli import main
    monkeypatch.setattr(station_pkg, "missing_dependencies", lambda: ["fastapi"])
    assert main(["serve"]) == 1
    err = capsys.readouterr().err
    assert "pip install 'pbd-robot[serve]'" in err and "fastapi" in err

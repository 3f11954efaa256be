"""The station's connections while the synthetic rig renders a recording.

A keep-alive connection the station closes (idle for longer than the server's keep-alive
timeout, 5 s) must close for the client as well. It did not: the rig's render processes
were forked at the start of the recording and so held every socket the station had open
then. When the server closed one, the browser saw no close, sent its next request on it,
and nobody read it: the page's requests hung until the recording ended.
"""

import os
import socket
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from station_browser import Served  # noqa: E402

from pbd_robot.station.browser import children  # noqa: E402

KEEPALIVE_TIMEOUT_S = 5.0          # uvicorn's default, which pbd-robot serve keeps


def _api(served, method, path, body=None, timeout=120):
    return served.api(method, path, body, timeout)


def _get_keep_alive(sock, served, path) -> bytes:
    """One request on the open connection ``sock``; the whole response (by Content-Length)."""
    host = served.base[len("http://"):]
    sock.sendall(f"GET {path} HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {served.token}\r\n\r\n".encode())
    data = b""
    while b"\r\n\r\n" not in data:
        data += sock.recv(65536)
    head, body = data.split(b"\r\n\r\n", 1)
    length = int(next(line.split(b":")[1] for line in head.split(b"\r\n") if line.lower().startswith(b"content-length")))
    while len(body) < length:
        body += sock.recv(65536)
    assert head.startswith(b"HTTP/1.1 200"), head
    return body


def _sockets_of(pid: int) -> set[str]:
    out = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            link = os.readlink(fd)
        except OSError:
            continue
        if link.startswith("socket:"):
            out.add(link)
    return out


def test_an_idle_connection_closes_during_a_recording(tmp_path):
    pytest.importorskip("fastapi")
    served = Served(tmp_path / "data")
    try:
        host, port = served.base[len("http://"):].rsplit(":", 1)
        page = socket.create_connection((host, int(port)), timeout=30)
        _get_keep_alive(page, served, "/api/status")          # open and idle, as a page's connection
        idle_since = time.monotonic()
        job = _api(served, "POST", "/api/teach/start", {"max_duration_s": 60})
        deadline = time.monotonic() + 300
        while len(_api(served, "GET", "/api/teach/path")["points_m"]) < 3:        # the render workers run
            assert time.monotonic() < deadline, "the recording did not reach 3 samples"
            time.sleep(0.2)
        workers = children(served.proc.pid)
        assert workers, "no render processes under the station"
        # the station closes the idle connection, and the client sees it closed
        page.settimeout(KEEPALIVE_TIMEOUT_S + 25.0)
        try:
            rest = page.recv(65536)
        except socket.timeout:
            rest = None
        waited_s = time.monotonic() - idle_since
        assert rest == b"", f"the idle connection was still open {waited_s:.1f} s after its last response"
        # the workers hold none of the station's sockets (its listener and connections)
        station_sockets = _sockets_of(served.proc.pid)
        for w in workers:
            assert not (_sockets_of(w) & station_sockets), f"render process {w} holds sockets of the station"
        assert _api(served, "GET", "/api/status")["state"] == "teach"           # while recording
        _api(served, "POST", "/api/teach/stop")
        done = _api(served, "GET", f"/api/jobs/{job['id']}?wait_s=120", timeout=130)
        assert done["state"] in ("done", "stopped"), done
        page.close()
    finally:
        rc = served.stop()
    assert rc == 0, served.lines

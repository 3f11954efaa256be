"""kill -9 of ``pbd-robot serve`` during a recording: the demonstration loses at most the
sample being written, the database opens clean, the station restarts, marks the recording
interrupted with the samples its file holds, and plans it."""

import os
import signal
import sqlite3
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from station_browser import Served  # noqa: E402

from pbd_robot.demonstration import read_demo  # noqa: E402
from pbd_robot.station.browser import children  # noqa: E402


def _api(served, method, path, body=None, timeout=120):
    return served.api(method, path, body, timeout)


def test_kill_9_during_a_recording(tmp_path):
    pytest.importorskip("fastapi")
    data = tmp_path / "data"
    served = Served(data)
    workers = []
    try:
        job = _api(served, "POST", "/api/teach/start", {})
        deadline = time.monotonic() + 300
        while len(_api(served, "GET", "/api/teach/path")["points_m"]) < 25:
            assert time.monotonic() < deadline, "the recording did not reach 25 samples"
            time.sleep(0.2)
        seen = len(_api(served, "GET", "/api/teach/path")["points_m"])
        workers = children(served.proc.pid)
        served.proc.send_signal(signal.SIGKILL)
        served.proc.wait(30)
    finally:
        for w in workers:               # the synthetic rig's render processes of the killed station
            try:
                os.kill(w, signal.SIGKILL)
            except ProcessLookupError:
                pass
        served.stop()
    assert job["kind"] == "teach"
    # the database opens clean
    db = sqlite3.connect(data / "station.sqlite3")
    assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    (path, state), = db.execute("SELECT path, state FROM demonstrations").fetchall()
    assert state == "recording"                 # as the crash left it
    db.close()
    # the demonstration loads, with every sample but at most the one being written
    read = read_demo(data / path)
    assert len(read.dropped) <= 1, read.dropped
    n_file = len(read.demo)
    assert n_file >= seen                       # nothing the station had reported is lost
    text = (data / path).read_text()
    complete_lines = text.count("\n") - 1 - sum(1 for line in text.splitlines() if '"event"' in line)
    assert complete_lines - n_file <= 1

    again = Served(data)
    try:
        assert any("1 recording(s) marked interrupted" in line and f"{n_file} samples" in line for line in again.lines), \
            again.lines
        status = _api(again, "GET", "/api/status")
        last = status["last"]["demonstration"]
        assert last["state"] == "interrupted" and last["samples"] == n_file
        planned = _api(again, "POST", "/api/plan", {"demonstration_id": last["id"]})
        done = _api(again, "GET", f"/api/jobs/{planned['id']}?wait_s=300", timeout=320)
        assert done["state"] == "done", done
    finally:
        assert again.stop() == 0

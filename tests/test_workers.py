"""Nothing outlives its command: after a kill -9 of ``teach`` on the synthetic source, its
rendering workers end too (they watch their parent)."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import pbd_robot

ROOT = str(Path(pbd_robot.__file__).resolve().parent.parent)


def _children(pid: int) -> set[int]:
    out = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.add(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_no_process_of_teach_survives_its_kill_9(tmp_path):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen([sys.executable, "-m", "pbd_robot", "teach", "--out", str(tmp_path / "d.jsonl")],
                         cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    kids: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while len(kids) < 2 and time.monotonic() < deadline and p.poll() is None:
            time.sleep(0.2)
            kids = _children(p.pid)
        assert len(kids) >= 2, "teach started no rendering workers"
        time.sleep(0.5)
        kids = _children(p.pid)
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
        t0 = time.monotonic()
        while any(_alive(k) for k in kids) and time.monotonic() - t0 < 5.0:
            time.sleep(0.1)
        left = [k for k in kids if _alive(k)]
        assert not left, f"{len(left)} of teach's {len(kids)} child processes still run 5 s after its kill -9"
    finally:
        if p.poll() is None:
            p.kill()
        for k in kids | _children(p.pid):          # (a failed run leaves none behind)
            try:
                os.kill(k, signal.SIGKILL)
            except OSError:
                pass

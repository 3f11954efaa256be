"""The product's two commands in sequence on the defaults, in an empty folder (the
installed package's shipped calib/ files only)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pbd_robot


def test_teach_then_replay_the_demonstration_in_an_empty_folder(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(Path(pbd_robot.__file__).resolve().parent.parent))

    def run(*args):
        return subprocess.run([sys.executable, "-m", "pbd_robot", *args], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=900)

    # a short recording keeps the test lean; the whole default one is the README's figure
    p = run("teach", "--out", "d.jsonl", "--max-duration-s", "4")
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    header = json.loads((tmp_path / "d.jsonl").read_text().splitlines()[0])["metadata"]
    assert header["source_kind"] == "synthetic"
    assert [c["kind"] for c in header["calibrations"]] == ["stereo", "handeye"]
    assert {c["method"] for c in header["calibrations"]} == {"synthetic-truth"}
    p = run("replay", "d.jsonl", "--robot", "sim", "--yes")
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-2000:]
    assert "robot TCP: x,y,z,rx,ry,rz = 0,0,0.16," in p.stdout and "PASSED" in p.stdout and "completed" in p.stdout
    traj = json.loads((tmp_path / "d.trajectory.json").read_text())
    assert traj["tcp_source"].startswith("T_flange_tool of ") and len(traj["calibrations"]) == 2

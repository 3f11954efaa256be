"""The README's scripted teach -> plan -> dry-run -> replay over HTTP (the same block as
docs/station.md's), run as it stands against a real ``pbd-robot serve``."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from station_browser import Served  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _readme_script() -> str:
    readme = (ROOT / "README.md").read_text()
    block = readme[readme.index("## The operator's station"):]
    start = block.index("```python\n") + len("```python\n")
    return block[start:block.index("\n```", start)]


def test_readme_script_runs_against_the_station(tmp_path):
    pytest.importorskip("fastapi")
    script = _readme_script()
    assert script in (ROOT / "docs" / "station.md").read_text()
    served = Served(tmp_path / "data")
    try:
        env = dict(os.environ, PBD_STATION=served.base, PBD_TOKEN=served.token)
        p = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=900)
    finally:
        rc = served.stop()
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    out = p.stdout
    assert "samples from" in out and "trajectory for ur5e" in out, out
    assert "PASSED" in out.upper() and "completed" in out, out
    assert rc == 0, served.lines

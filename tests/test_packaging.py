"""The wheel ships every subpackage and the default files (pbd_robot/defaults/calib/, robots/)."""

import shutil
import subprocess
import tomllib
import warnings
from pathlib import Path

import pytest

from pbd_robot.resources import FOLDERS, default_file, packaged_file

ROOT = Path(__file__).resolve().parent.parent
DEFAULTS = ROOT / "pbd_robot" / "defaults"


def test_every_subpackage_is_listed_in_pyproject():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "pbd_robot").rglob("__init__.py")}
    assert found <= listed, f"missing from pyproject.toml packages: {sorted(found - listed)}"


def test_default_files_are_found():
    for folder, name in (("calib", "tool.yaml"), ("calib", "stereo.yaml"), ("calib", "cell.yaml"),
                         ("robots", "ur5e.urdf"), ("robots", "ur5e.yaml")):
        assert packaged_file(folder, name).is_file()
        assert packaged_file(folder, name) == DEFAULTS / folder / name


def test_the_wheel_carries_every_shipped_default(monkeypatch):
    """setuptools' own list of the package data build_py copies into the wheel."""
    pytest.importorskip("setuptools")
    from setuptools.config.pyprojecttoml import apply_configuration
    from setuptools.dist import Distribution
    monkeypatch.chdir(ROOT)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        dist = apply_configuration(Distribution(), "pyproject.toml")
        build_py = dist.get_command_obj("build_py")
        build_py.ensure_finalized()
        shipped = {Path(src, name).relative_to("pbd_robot").as_posix()
                   for _pkg, src, _build, names in build_py.get_data_files_without_manifest() for name in names}
    on_disk = {p.relative_to(ROOT / "pbd_robot").as_posix() for p in DEFAULTS.rglob("*") if p.is_file()
               and "__pycache__" not in p.parts}
    assert on_disk, "pbd_robot/defaults/ is empty"
    assert on_disk <= shipped, f"not in the wheel: {sorted(on_disk - shipped)}"


def test_the_users_calib_is_looked_up_first(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert default_file("calib", "cell.yaml") == packaged_file("calib", "cell.yaml")
    (tmp_path / "calib").mkdir()
    (tmp_path / "calib" / "cell.yaml").write_text("mine")
    assert default_file("calib", "cell.yaml") == tmp_path / "calib" / "cell.yaml"
    assert packaged_file("calib", "cell.yaml").read_text() != "mine"


def test_the_checkouts_top_level_folders_hold_no_second_copy():
    """calib/ and robots/ at the top are the user's folders: the repository tracks only their
    README (and calib/'s .gitignore), so a shipped default has one copy and cannot drift, and
    ``calibrate ... --out calib/NAME`` in a checkout writes an untracked file."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    tracked = subprocess.run(["git", "ls-files", *FOLDERS], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.split()
    assert sorted(tracked) == ["calib/.gitignore", "calib/README.md", "robots/README.md"]
    ignored = subprocess.run(["git", "check-ignore", "-q", "calib/handeye.yaml"], cwd=ROOT)
    assert ignored.returncode == 0, "calib/.gitignore must keep a user's calibration out of the repository"


def test_shipped_handeye_is_the_synthetic_cells_true_pose():
    import numpy as np
    from pbd_robot.handeye import METHOD_SYNTHETIC
    from pbd_robot.handeye_files import load_handeye
    from pbd_robot.sim.operator import SyntheticCell
    he = load_handeye(packaged_file("calib", "handeye.yaml"))
    assert he.method == METHOD_SYNTHETIC
    assert np.allclose(he.T_base_cam, SyntheticCell().T_base_cam, atol=1e-12)

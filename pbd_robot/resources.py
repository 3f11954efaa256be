"""Where the default files are: the user's ``./calib/`` first, else the copies shipped in the package.

The shipped defaults (the synthetic cell's calibration, the supported arms) live in
``pbd_robot/defaults/calib/`` and ``pbd_robot/defaults/robots/`` and go into the wheel as
package data (pyproject.toml). The top-level ``calib/`` of a working folder is the user's:
commands look there first and ``calibrate ... --out calib/NAME`` writes there, so a
calibration never overwrites a shipped default.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from .errors import InputError

FOLDERS = ("calib", "robots")


def packaged_file(folder: str, name: str) -> Path:
    """Path of a default file shipped with pbd-robot, e.g. ``packaged_file("calib", "tool.yaml")``.

    folder : "calib" or "robots" (``pbd_robot/defaults/<folder>/``)
    """
    if folder not in FOLDERS:
        raise ValueError(f"unknown resource folder {folder!r}")
    path = Path(str(resources.files("pbd_robot").joinpath("defaults", folder, name)))
    if not path.is_file():
        raise InputError(f"default file {folder}/{name} is not installed (looked in {path})")
    return path


def default_file(folder: str, name: str) -> Path:
    """A user's own ``./calib/NAME`` (or ``./robots/NAME``) if there is one, else the shipped default."""
    local = Path.cwd() / folder / name
    if local.is_file():
        return local
    return packaged_file(folder, name)

"""Reading and writing the files users keep: atomic writes, format/version checks,
field validation that names the file, the field and what was expected."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .errors import InputError


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file and a rename, so a reader never
    sees half a file. Creates the parent folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def open_new(path: Path, overwrite: bool, hint: str):
    """``path`` opened for writing text (its folder made): a new file, or an existing one
    replaced only when ``overwrite``; InputError "PATH: file exists; HINT" otherwise (a
    recording is never lost to a new one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        return open(path, "w" if overwrite else "x", encoding="utf-8")
    except FileExistsError:
        raise InputError(f"{path}: file exists; {hint}") from None


def json_plain(v: Any):
    """``default=`` for ``json.dumps``: a numpy array as a list, a numpy scalar as a number,
    a path as text; TypeError for anything else (nothing is written as its repr)."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"not JSON-serialisable: {type(v).__name__}")


def read_text(path: str | os.PathLike, what: str = "file") -> str:
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: {what} not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read {what} ({e})") from None


def load_document(path: str | os.PathLike, what: str = "file") -> dict[str, Any]:
    """Load a JSON or YAML mapping (by extension; YAML also reads JSON)."""
    path = Path(path)
    text = read_text(path, what)
    try:
        doc = json.loads(text) if path.suffix.lower() == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as e:
        raise InputError(f"{path}: not a valid {'JSON' if path.suffix.lower() == '.json' else 'YAML'} {what} ({_first_line(e)})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: expected a mapping at the top of the {what}, got {type(doc).__name__}")
    return doc


def check_format(doc: dict, path: str | os.PathLike, fmt: str, versions: tuple[int, ...] = (1,)) -> int:
    """Check the ``format`` and ``version`` fields; return the version."""
    got = doc.get("format")
    if got != fmt:
        raise InputError(f"{path}: format must be {fmt!r}, got {got!r}")
    version = doc.get("version")
    if version not in versions:
        raise InputError(f"{path}: version {version!r} of {fmt} is not supported (this pbd-robot reads {', '.join(map(str, versions))})")
    return version


def field(doc: dict, name: str, path: str | os.PathLike, where: str = "") -> Any:
    if name not in doc:
        raise InputError(f"{path}: {where}missing field {name!r}")
    return doc[name]


def as_array(value: Any, shape: tuple[int | None, ...], path: str | os.PathLike, name: str) -> np.ndarray:
    """Convert ``value`` to a finite float64 array of ``shape`` (None = any length)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{path}: {name} must be numbers of shape {_shape_text(shape)}") from None
    if arr.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, arr.shape)):
        raise InputError(f"{path}: {name} must have shape {_shape_text(shape)}, got {_shape_text(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{path}: {name} contains NaN or infinite values")
    return arr


def as_int(value: Any, path: str | os.PathLike, name: str) -> int:
    """``value`` if it is an integer (true/false are not), else InputError naming the field."""
    if not isinstance(value, int) or isinstance(value, bool):
        raise InputError(f"{path}: {name} must be an integer, got {value!r}")
    return value


def as_float(value: Any, path: str | os.PathLike, name: str, positive: bool = False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{path}: {name} must be a number, got {value!r}") from None
    if not np.isfinite(x) or (positive and x <= 0):
        raise InputError(f"{path}: {name} must be a {'positive ' if positive else ''}finite number, got {value!r}")
    return x


def _shape_text(shape) -> str:
    return "x".join("N" if s is None else str(s) for s in shape) or "scalar"


def _first_line(e: Exception) -> str:
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__

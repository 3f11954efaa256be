"""A demonstration: the tool poses recorded while the operator teaches, and its file.

File (JSON Lines, UTF-8, one JSON object a line):

- line 1, the header: ``{"format": "pbd-robot.demo", "version": 1, "metadata": {...}}``
- a sample: ``{"t": 0.033, "p": [x, y, z], "q": [qx, qy, qz, qw], "markers": 5,
  "ids": [0, 1, 2, 3, 4], "residual_m": 1.2e-4, "reproj_px": 0.31, "waypoint": false}``
  — the pose of the tool frame in the left camera frame (``p`` [m], quaternion scalar
  last); ``"T": [[...] x4]`` (4x4) is accepted instead of ``p`` + ``q``. ``ids`` and
  ``waypoint`` are optional (default: unknown / false).
- an event: ``{"event": "process_on", "t": 1.25}``.
- a segment speed (written by ``pbd-robot edit``): ``{"speed": 0.3, "t0": 1.0, "t1": 2.5}``
  — plan the part of the path taught between t0 and t1 [s] at this fraction (0, 1] of
  the speed it would otherwise get.

A recording is append-only and flushed after every line, so a crash loses at most the
sample being written. :func:`read_demo` keeps every complete, valid line of a truncated
or partly corrupt file and lists the lines it dropped; it fails only when the header is
missing or invalid or no valid sample is left.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import warnings
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .errors import InputError
from .files import open_new, read_text
from .geometry import is_rigid, make_T, matrix_from_xyzw, xyzw_from_matrix

FORMAT = "pbd-robot.demo"
VERSION = 1


@dataclass(frozen=True, eq=False)
class Demonstration:
    """Recorded tool poses with their quality figures.

    times      : (N,) sample times [s], strictly increasing
    T_cam_tool : (N, 4, 4) tool frame (pointer tip) in the left camera frame [m]
    markers    : (N,) number of markers used for the pose fit
    residual_m : (N,) pose-fit residual (RMS marker distance) [m]
    reproj_px  : (N,) reprojection RMS [px]
    waypoint   : (N,) bool, sample flagged as a waypoint by the operator
    events     : ((t [s], name), ...) e.g. ("process_on"), sorted by time; events at the same
                 time keep the order they were recorded in (process_off, process_on at one sample)
    marker_ids : per sample, the ids of the markers used (empty tuple: not recorded)
    metadata   : free-form header values (operator, tool, calibration files, ...; an edited
                 version names its parent: ``parent``, ``edit``)
    speeds     : ((t0 [s], t1 [s], factor), ...) segment speeds, sorted by t0
    """

    times: np.ndarray
    T_cam_tool: np.ndarray
    markers: np.ndarray
    residual_m: np.ndarray
    reproj_px: np.ndarray
    waypoint: np.ndarray
    events: tuple[tuple[float, str], ...] = ()
    marker_ids: tuple[tuple[int, ...], ...] = ()
    metadata: Mapping[str, Any] = dc_field(default_factory=dict)
    speeds: tuple[tuple[float, float, float], ...] = ()

    def __post_init__(self):
        n = len(self.times)
        checks = {"times": (n,), "T_cam_tool": (n, 4, 4), "markers": (n,), "residual_m": (n,),
                  "reproj_px": (n,), "waypoint": (n,)}
        for name, shape in checks.items():
            value = np.asarray(getattr(self, name))
            if value.shape != shape:
                raise InputError(f"demonstration: {name} must have shape {shape}, got {value.shape}")
        if self.marker_ids and len(self.marker_ids) != n:
            raise InputError(f"demonstration: marker_ids must have {n} entries, got {len(self.marker_ids)}")
        if n and np.any(np.diff(self.times) <= 0):
            raise InputError("demonstration: times must be strictly increasing")
        for t0, t1, f in self.speeds:
            if not (t1 > t0 and 0.0 < f <= 1.0):
                raise InputError(f"demonstration: a segment speed needs t0 < t1 and a factor in (0, 1], "
                                 f"got {t0:g}..{t1:g} s x{f:g}")

    def __len__(self) -> int:
        return len(self.times)

    @property
    def duration_s(self) -> float:
        return float(self.times[-1] - self.times[0]) if len(self.times) else 0.0

    @staticmethod
    def from_arrays(times, T_cam_tool, markers=None, residual_m=None, reproj_px=None, waypoint=None,
                    events=(), marker_ids=(), metadata=None, speeds=()) -> "Demonstration":
        """Build a demonstration from array-likes; quality arrays default to 5 markers, 0 residual."""
        times = np.asarray(times, dtype=np.float64)
        n = len(times)
        return Demonstration(
            times=times,
            T_cam_tool=np.asarray(T_cam_tool, dtype=np.float64),
            markers=np.full(n, 5, dtype=np.int64) if markers is None else np.asarray(markers, dtype=np.int64),
            residual_m=np.zeros(n) if residual_m is None else np.asarray(residual_m, dtype=np.float64),
            reproj_px=np.zeros(n) if reproj_px is None else np.asarray(reproj_px, dtype=np.float64),
            waypoint=np.zeros(n, dtype=bool) if waypoint is None else np.asarray(waypoint, dtype=bool),
            events=tuple(sorted(((float(t), str(name)) for t, name in events), key=lambda e: e[0])),  # stable
            marker_ids=tuple(tuple(int(i) for i in ids) for ids in marker_ids),
            metadata=dict(metadata or {}),
            speeds=tuple(sorted((float(a), float(b), float(f)) for a, b, f in speeds)),
        )


# -- hashing --------------------------------------------------------------------------------

# Resolution of the content hash: positions to 0.1 um, rotation-matrix entries to 1e-9.
# Coarse enough that a pose written as position + quaternion and read back hashes the same.
_HASH_POS_M = 1e-7
_HASH_ROT = 1e-9


def demo_hash(demo: Demonstration) -> str:
    """SHA-256 (hex) of a demonstration's content: times, poses, quality figures,
    waypoint flags, events and segment speeds (not the free-form metadata). Poses are hashed at 0.1 um /
    1e-9 resolution so that the value survives a write/read of the demo file."""
    h = hashlib.sha256(b"pbd-robot.demo/1\0")
    h.update(np.round(demo.times * 1e9).astype("<i8").tobytes())  # ns
    h.update(np.round(demo.T_cam_tool[:, :3, 3] / _HASH_POS_M).astype("<i8").tobytes())
    h.update(np.round(demo.T_cam_tool[:, :3, :3] / _HASH_ROT).astype("<i8").tobytes())
    h.update(np.asarray(demo.markers, dtype="<i8").tobytes())
    h.update(np.round(demo.residual_m * 1e9).astype("<i8").tobytes())
    h.update(np.round(demo.reproj_px * 1e6).astype("<i8").tobytes())
    h.update(np.asarray(demo.waypoint, dtype=np.uint8).tobytes())
    h.update(json.dumps([[round(t, 9), name] for t, name in demo.events]).encode())
    if demo.speeds:
        h.update(json.dumps([[round(a, 9), round(b, 9), round(f, 9)] for a, b, f in demo.speeds]).encode())
    return h.hexdigest()


# -- writing --------------------------------------------------------------------------------

def _sample_record(t: float, T_cam_tool: np.ndarray, markers: int, residual_m: float, reproj_px: float,
                   waypoint: bool, marker_ids=None) -> dict:
    T = np.asarray(T_cam_tool, dtype=np.float64)
    rec = {"t": float(t),
           "p": [float(x) for x in T[:3, 3]],
           "q": [float(x) for x in xyzw_from_matrix(T[:3, :3])],
           "markers": int(markers), "residual_m": float(residual_m), "reproj_px": float(reproj_px),
           "waypoint": bool(waypoint)}
    if marker_ids:
        rec["ids"] = [int(i) for i in marker_ids]
    return rec


class DemoRecorder:
    """Append-only writer of a demonstration file; use as a context manager::

        with DemoRecorder("demo.jsonl", metadata={"operator": "ana"}) as rec:
            rec.add(t, T_cam_tool, markers=5, residual_m=2e-4, reproj_px=0.4)
            rec.event(t, "process_on")

    Each line is flushed to the OS when written (a crashed process loses at most the line
    being written); the file is fsync'ed every ``fsync_every`` lines or ``fsync_interval_s``
    seconds, whichever comes first, and on close (a power cut loses at most that much).
    Refuses to overwrite an existing file unless ``overwrite`` is set.
    """

    def __init__(self, path: str | os.PathLike, metadata: Mapping[str, Any] | None = None, *,
                 overwrite: bool = False, fsync_every: int = 50, fsync_interval_s: float = 0.5):
        self.path = Path(path)
        self.metadata = dict(metadata or {})
        self.overwrite = overwrite
        self.fsync_every = max(1, int(fsync_every))
        self.fsync_interval_s = float(fsync_interval_s)
        self._f = None
        self._last_t: float | None = None
        self._unsynced = 0
        self._last_sync = 0.0
        self.samples = 0

    def __enter__(self) -> "DemoRecorder":
        self._f = open_new(self.path, self.overwrite, "choose another name or allow overwriting")
        header = {"format": FORMAT, "version": VERSION, "metadata": self.metadata,
                  "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        self._write(header)
        self._sync()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._f is not None:
            self._sync()
            self._f.close()
            self._f = None

    def add(self, t: float, T_cam_tool: np.ndarray, *, markers: int, residual_m: float, reproj_px: float,
            waypoint: bool = False, marker_ids=None) -> None:
        """Append one sample. t [s] must increase; T_cam_tool (4, 4) [m]; residual_m [m]; reproj_px [px]."""
        if self._f is None:
            raise InputError(f"{self.path}: recorder is not open (use it in a with-block)")
        t = float(t)
        if not np.isfinite(t) or (self._last_t is not None and t <= self._last_t):
            raise InputError(f"{self.path}: sample {self.samples}: time {t} must be finite and after {self._last_t}")
        if not is_rigid(T_cam_tool, tol=1e-5):
            raise InputError(f"{self.path}: sample {self.samples}: T_cam_tool must be a rigid 4x4 pose")
        self._write(_sample_record(t, T_cam_tool, markers, residual_m, reproj_px, waypoint, marker_ids))
        self._last_t = t
        self.samples += 1

    def event(self, t: float, name: str) -> None:
        """Append an event (e.g. "process_on") at time t [s]."""
        if self._f is None:
            raise InputError(f"{self.path}: recorder is not open (use it in a with-block)")
        if not name or not isinstance(name, str):
            raise InputError(f"{self.path}: an event needs a name")
        self._write({"event": name, "t": float(t)})

    def speed(self, t0: float, t1: float, factor: float) -> None:
        """Append a segment speed: the path taught from t0 to t1 [s] at ``factor`` (0, 1]."""
        if self._f is None:
            raise InputError(f"{self.path}: recorder is not open (use it in a with-block)")
        self._write({"speed": float(factor), "t0": float(t0), "t1": float(t1)})

    def _write(self, record: dict) -> None:
        self._f.write(json.dumps(record, separators=(",", ":")) + "\n")
        self._f.flush()
        self._unsynced += 1
        if self._unsynced >= self.fsync_every or time.monotonic() - self._last_sync >= self.fsync_interval_s:
            self._sync()

    def _sync(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())
        self._unsynced = 0
        self._last_sync = time.monotonic()


def save_demo(demo: Demonstration, path: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write a whole demonstration (through :class:`DemoRecorder`)."""
    ids = demo.marker_ids or ((),) * len(demo)
    with DemoRecorder(path, demo.metadata, overwrite=overwrite, fsync_every=10**9, fsync_interval_s=1e9) as rec:
        events = list(demo.events)
        for i in range(len(demo)):
            while events and events[0][0] <= demo.times[i]:
                rec.event(*events.pop(0))
            rec.add(demo.times[i], demo.T_cam_tool[i], markers=int(demo.markers[i]),
                    residual_m=float(demo.residual_m[i]), reproj_px=float(demo.reproj_px[i]),
                    waypoint=bool(demo.waypoint[i]), marker_ids=ids[i])
        for ev in events:
            rec.event(*ev)
        for t0, t1, f in demo.speeds:
            rec.speed(t0, t1, f)
    return Path(path)


# -- reading --------------------------------------------------------------------------------

@dataclass(frozen=True)
class DroppedLine:
    line: int        # 1-based line number in the file
    reason: str


@dataclass(frozen=True, eq=False)
class DemoRead:
    """A demonstration read from a file, with the lines that had to be dropped."""

    demo: Demonstration
    dropped: tuple[DroppedLine, ...]
    lines: int       # lines in the file, header included

    def summary(self, path: str | os.PathLike = "demo") -> str:
        if not self.dropped:
            return f"{path}: {len(self.demo)} samples, {len(self.demo.events)} events"
        shown = "; ".join(f"line {d.line}: {d.reason}" for d in self.dropped[:5])
        more = f"; ... {len(self.dropped) - 5} more" if len(self.dropped) > 5 else ""
        return (f"{path}: dropped {len(self.dropped)} of {self.lines} lines ({shown}{more}); "
                f"kept {len(self.demo)} samples")


class DemoRecoveryWarning(UserWarning):
    """Some lines of a demonstration file were dropped while reading it."""


def _number(rec: dict, name: str) -> float:
    if name not in rec:
        raise ValueError(f"missing field {name!r}")
    value = rec[name]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def _parse_sample(rec: dict) -> tuple:
    t = _number(rec, "t")
    if "T" in rec:
        T = np.asarray(rec["T"], dtype=np.float64) if isinstance(rec["T"], list) else None
        if T is None or T.shape != (4, 4) or not is_rigid(T, tol=1e-6):
            raise ValueError("T must be a rigid 4x4 pose")
    else:
        if "p" not in rec or "q" not in rec:
            raise ValueError("missing pose (p and q, or T)")
        try:
            p = np.asarray(rec["p"], dtype=np.float64)
            q = np.asarray(rec["q"], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError("p and q must be numbers") from None
        if p.shape != (3,) or q.shape != (4,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise ValueError("p must be 3 numbers and q 4 numbers (qx, qy, qz, qw)")
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise ValueError(f"q must be a unit quaternion, |q| = {np.linalg.norm(q):.4g}")
        T = make_T(matrix_from_xyzw(q), p)
    markers = rec.get("markers")
    if isinstance(markers, bool) or not isinstance(markers, int) or markers < 0:
        raise ValueError(f"markers must be a non-negative integer, got {markers!r}")
    residual = _number(rec, "residual_m")
    reproj = _number(rec, "reproj_px")
    if residual < 0 or reproj < 0:
        raise ValueError("residual_m and reproj_px must not be negative")
    waypoint = rec.get("waypoint", False)
    if not isinstance(waypoint, bool):
        raise ValueError(f"waypoint must be true or false, got {waypoint!r}")
    ids = rec.get("ids", [])
    if not isinstance(ids, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
        raise ValueError("ids must be a list of integers")
    return t, T, markers, residual, reproj, waypoint, tuple(ids)


def read_demo(path: str | os.PathLike) -> DemoRead:
    """Read a demonstration file, recovering every complete, valid line.

    Dropped (and listed): lines that are not JSON, truncated lines, samples with a
    missing/invalid field, samples whose time does not increase. Raises InputError when
    the header is missing or invalid, or when no valid sample is left.
    """
    path = Path(path)
    text = read_text(path, "demonstration")
    raw_lines = text.split("\n")
    ends_with_newline = text.endswith("\n")
    if ends_with_newline:
        raw_lines = raw_lines[:-1]
    if not raw_lines or not raw_lines[0].strip():
        raise InputError(f"{path}: empty file, expected a {FORMAT} header line")
    try:
        header = json.loads(raw_lines[0])
    except json.JSONDecodeError:
        raise InputError(f"{path}: line 1: the header is not valid JSON (expected {{\"format\": \"{FORMAT}\", ...}})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        got = header.get("format") if isinstance(header, dict) else header
        raise InputError(f"{path}: line 1: format must be {FORMAT!r}, got {got!r}")
    if header.get("version") != VERSION:
        raise InputError(f"{path}: version {header.get('version')!r} of {FORMAT} is not supported (this pbd-robot reads {VERSION})")
    metadata = header.get("metadata", {})
    if not isinstance(metadata, dict):
        raise InputError(f"{path}: line 1: metadata must be a mapping")

    dropped: list[DroppedLine] = []
    samples: list[tuple] = []
    events: list[tuple[float, str]] = []
    speeds: list[tuple[float, float, float]] = []
    last_t = -np.inf
    for k, line in enumerate(raw_lines[1:], start=2):
        if not line.strip():
            continue
        truncated = (k == len(raw_lines)) and not ends_with_newline
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            dropped.append(DroppedLine(k, "truncated line" if truncated else "not valid JSON"))
            continue
        if not isinstance(rec, dict):
            dropped.append(DroppedLine(k, "not a JSON object"))
            continue
        try:
            if "event" in rec:
                name = rec["event"]
                if not isinstance(name, str) or not name:
                    raise ValueError("event name must be a non-empty string")
                events.append((_number(rec, "t"), name))
                continue
            if "speed" in rec:
                t0, t1, f = _number(rec, "t0"), _number(rec, "t1"), _number(rec, "speed")
                if not (t1 > t0 and 0.0 < f <= 1.0):
                    raise ValueError(f"a segment speed needs t0 < t1 and speed in (0, 1], got {t0}..{t1} x{f}")
                speeds.append((t0, t1, f))
                continue
            sample = _parse_sample(rec)
        except ValueError as e:
            dropped.append(DroppedLine(k, str(e)))
            continue
        if sample[0] <= last_t:
            dropped.append(DroppedLine(k, f"time {sample[0]} does not increase (previous {last_t})"))
            continue
        last_t = sample[0]
        samples.append(sample)
    if not samples:
        raise InputError(f"{path}: no valid sample in the file ({len(dropped)} lines dropped)")
    t, T, markers, residual, reproj, waypoint, ids = zip(*samples)
    demo = Demonstration.from_arrays(
        times=t, T_cam_tool=np.stack(T), markers=markers, residual_m=residual, reproj_px=reproj,
        waypoint=waypoint, events=events,
        marker_ids=ids if any(ids) else (), metadata=metadata, speeds=speeds)
    return DemoRead(demo=demo, dropped=tuple(dropped), lines=len(raw_lines))


def load_demo(path: str | os.PathLike) -> Demonstration:
    """Read a demonstration file (see :func:`read_demo`); dropped lines raise a
    :class:`DemoRecoveryWarning` naming how many and which."""
    result = read_demo(path)
    if result.dropped:
        warnings.warn(result.summary(path), DemoRecoveryWarning, stacklevel=2)
    return result.demo

"""Edits of a demonstration that never lose the original.

Each edit is a plain function of a :class:`Demonstration` returning a new one (trim the
start or end, cut a span, delete or move a waypoint, set a segment's speed, add, move or
delete an event, smooth a span more strongly). :func:`edit_file` applies one to a file and
writes the result as a new *version*: a demonstration file whose header names its parent
by content hash (``metadata.parent = {demo_hash, file}``) and says what was done
(``metadata.edit``). The parent file is only read, never written. :func:`history` follows
the chain back to the original and checks every link's hash.

Times are the demonstration's own clock [s] (the ``t`` of its samples, as ``plan`` names
them); positions of a waypoint move are in the robot base frame [m] (through the hand-eye
calibration ``T_base_cam``). The operator page calls the same functions (:data:`EDITS`).
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
from scipy.spatial.transform import Rotation

from .demonstration import Demonstration, demo_hash, read_demo, save_demo
from .errors import InputError
from .geometry import min_jerk

BLEND_S = 0.3        # a moved waypoint's neighbourhood follows it over this long each side [s]


def _keep(demo: Demonstration, keep: np.ndarray, **changes) -> Demonstration:
    """The demonstration with only the samples ``keep`` (bool (N,)), and other fields changed."""
    if keep.sum() < 2:
        raise InputError(f"the edit would leave {int(keep.sum())} sample(s); a demonstration needs at least 2")
    ids = tuple(i for i, k in zip(demo.marker_ids, keep) if k) if demo.marker_ids else ()
    fields = dict(times=demo.times[keep], T_cam_tool=demo.T_cam_tool[keep], markers=demo.markers[keep],
                  residual_m=demo.residual_m[keep], reproj_px=demo.reproj_px[keep], waypoint=demo.waypoint[keep],
                  marker_ids=ids)
    fields.update(changes)
    return replace(demo, **fields)


def _span(demo: Demonstration, t0: float, t1: float, what: str) -> None:
    if not (math.isfinite(t0) and math.isfinite(t1) and t1 > t0):
        raise InputError(f"{what}: the span must be t0 < t1 [s], got {t0:g} .. {t1:g}")
    if t1 < demo.times[0] or t0 > demo.times[-1]:
        raise InputError(f"{what}: {t0:g} .. {t1:g} s is outside the demonstration "
                         f"({demo.times[0]:.3f} .. {demo.times[-1]:.3f} s)")


def trim(demo: Demonstration, start_s: float | None = None, end_s: float | None = None) -> Demonstration:
    """Drop the samples before ``start_s`` and after ``end_s`` [s] (and their events / speeds)."""
    lo = -math.inf if start_s is None else float(start_s)
    hi = math.inf if end_s is None else float(end_s)
    if not lo < hi:
        raise InputError(f"trim: start {lo:g} s must be before end {hi:g} s")
    keep = (demo.times >= lo) & (demo.times <= hi)
    return _keep(demo, keep, events=tuple(e for e in demo.events if lo <= e[0] <= hi),
                 speeds=tuple((max(a, lo), min(b, hi), f) for a, b, f in demo.speeds if b > lo and a < hi))


def cut(demo: Demonstration, t0: float, t1: float) -> Demonstration:
    """Remove the samples (and events) between t0 and t1 [s]; the path then goes straight on
    from the last sample before the cut to the first after it."""
    _span(demo, t0, t1, "cut")
    keep = ~((demo.times > t0) & (demo.times < t1))
    return _keep(demo, keep, events=tuple(e for e in demo.events if not t0 < e[0] < t1))


@dataclass(frozen=True)
class DemoWaypoint:
    """A waypoint of a demonstration: samples ``first``..``last`` (a dwell, or one flagged sample)."""
    index: int
    first: int
    last: int
    t_s: float
    kind: str           # "dwell" or "flag"


def waypoints(demo: Demonstration) -> list[DemoWaypoint]:
    """The demonstration's waypoints as ``plan --mode waypoints`` finds them: dwells (the tool
    held still, found on the smoothed poses) and flagged samples, in time order."""
    from .trajectory.filtering import FilterSettings, smooth_path
    from .trajectory.waypoints import WaypointSettings, find_waypoints
    f = FilterSettings()
    T_smooth = smooth_path(demo.times, demo.T_cam_tool, f.smooth_window_s, f.smooth_order, f.smooth_rot_window_s)
    found = find_waypoints(demo.times, T_smooth, demo.T_cam_tool, demo.waypoint, WaypointSettings())
    return [DemoWaypoint(i, w.first, w.last, w.t_s, w.kind) for i, w in enumerate(found)]


def _waypoint(demo: Demonstration, index: int) -> DemoWaypoint:
    wps = waypoints(demo)
    if not 0 <= index < len(wps):
        raise InputError(f"waypoint {index}: the demonstration has {len(wps)} waypoints (0..{len(wps) - 1}); "
                         "'pbd-robot edit DEMO --list' shows them")
    return wps[index]


def delete_waypoint(demo: Demonstration, index: int) -> Demonstration:
    """A flagged waypoint loses its flag; a dwell loses its still samples but the first, and
    what was taught after it comes earlier by the dwell's duration, so the path passes there
    without stopping."""
    w = _waypoint(demo, index)
    if w.kind == "flag":
        flags = demo.waypoint.copy()
        flags[w.first] = False
        return replace(demo, waypoint=flags)
    keep = np.ones(len(demo), dtype=bool)
    keep[w.first + 1:w.last + 1] = False
    a, b = float(demo.times[w.first]), float(demo.times[w.last])
    shift = lambda t: t - (b - a) if t > b else (a if t > a else t)
    times = np.array([shift(t) for t in demo.times])
    return _keep(demo, keep, times=times[keep], events=tuple((shift(t), n) for t, n in demo.events),
                 speeds=tuple((shift(x), shift(y), f) for x, y, f in demo.speeds if shift(y) > shift(x)))


def move_waypoint(demo: Demonstration, index: int, delta_base_m, T_base_cam) -> Demonstration:
    """Move a waypoint by ``delta_base_m`` (3,) in the robot base frame [m]; the path
    BLEND_S before and after it follows smoothly (minimum-jerk ramp)."""
    d = np.asarray(delta_base_m, dtype=np.float64).reshape(3)
    w = _waypoint(demo, index)
    d_cam = np.asarray(T_base_cam, dtype=np.float64)[:3, :3].T @ d
    t = demo.times
    a, b = t[w.first], t[w.last]
    u = np.ones(len(t))
    before, after = t < a, t > b
    u[before] = np.clip(1 - (a - t[before]) / BLEND_S, 0, 1)
    u[after] = np.clip(1 - (t[after] - b) / BLEND_S, 0, 1)
    u = min_jerk(u)
    T = demo.T_cam_tool.copy()
    T[:, :3, 3] += u[:, None] * d_cam
    return replace(demo, T_cam_tool=T)


def set_speed(demo: Demonstration, t0: float, t1: float, factor: float) -> Demonstration:
    """Plan the path taught between t0 and t1 [s] at ``factor`` (0, 1] of its speed."""
    _span(demo, t0, t1, "speed")
    if not 0.0 < factor <= 1.0:
        raise InputError(f"speed: the factor must be in (0, 1], got {factor:g}")
    return replace(demo, speeds=tuple(sorted(demo.speeds + ((float(t0), float(t1), float(factor)),))))


def add_event(demo: Demonstration, t: float, name: str) -> Demonstration:
    """Add an event ``name`` at time t [s] (within the demonstration)."""
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.-]*", str(name)):
        raise InputError(f"event name must be a word (letters, digits, _ . -), got {name!r}")
    if not demo.times[0] <= t <= demo.times[-1]:
        raise InputError(f"event at {t:g} s is outside the demonstration ({demo.times[0]:.3f} .. {demo.times[-1]:.3f} s)")
    return replace(demo, events=tuple(sorted(demo.events + ((float(t), str(name)),), key=lambda e: e[0])))


def _event(demo: Demonstration, index: int):
    if not 0 <= index < len(demo.events):
        raise InputError(f"event {index}: the demonstration has {len(demo.events)} events "
                         f"(0..{len(demo.events) - 1}); 'pbd-robot edit DEMO --list' shows them")
    return demo.events[index]


def move_event(demo: Demonstration, index: int, t: float) -> Demonstration:
    """Move event ``index`` to time t [s]."""
    _, name = _event(demo, index)
    rest = replace(demo, events=demo.events[:index] + demo.events[index + 1:])
    return add_event(rest, t, name)


def delete_event(demo: Demonstration, index: int) -> Demonstration:
    _event(demo, index)
    return replace(demo, events=demo.events[:index] + demo.events[index + 1:])


def smooth_span(demo: Demonstration, t0: float, t1: float, window_s: float) -> Demonstration:
    """Smooth the poses between t0 and t1 [s] with a window of ``window_s`` [s] (the plan's
    default is 0.1 s): a local cubic fit over the whole demonstration, blended in over
    0.1 s at each end of the span."""
    from .trajectory.filtering import smooth_path
    _span(demo, t0, t1, "smooth")
    if not 0.0 < window_s <= 5.0:
        raise InputError(f"smooth: the window must be in (0, 5] s, got {window_s:g}")
    t = demo.times
    S = smooth_path(t, demo.T_cam_tool, window_s, 3, window_s)
    edge = 0.1
    u = np.clip(np.minimum(t - t0, t1 - t) / edge, 0.0, 1.0)
    u[(t < t0) | (t > t1)] = 0.0
    T = demo.T_cam_tool.copy()
    T[:, :3, 3] += u[:, None] * (S[:, :3, 3] - T[:, :3, 3])
    R0 = Rotation.from_matrix(T[:, :3, :3])
    dR = (R0.inv() * Rotation.from_matrix(S[:, :3, :3])).as_rotvec()
    T[:, :3, :3] = (R0 * Rotation.from_rotvec(u[:, None] * dR)).as_matrix()
    return replace(demo, T_cam_tool=T)


# name -> (function, description of what it did from its arguments); the CLI and the
# operator page call these
EDITS: dict[str, tuple[Callable[..., Demonstration], Callable[..., str]]] = {
    "trim": (trim, lambda start_s=None, end_s=None: "trim" + (f" start {start_s:g} s" if start_s is not None else "")
             + (f" end {end_s:g} s" if end_s is not None else "")),
    "cut": (cut, lambda t0, t1: f"cut {t0:g} .. {t1:g} s"),
    "delete_waypoint": (delete_waypoint, lambda index: f"delete waypoint {index}"),
    "move_waypoint": (move_waypoint, lambda index, delta_base_m, T_base_cam:
                      f"move waypoint {index} by ({', '.join(f'{x * 1e3:g}' for x in delta_base_m)}) mm (base frame)"),
    "set_speed": (set_speed, lambda t0, t1, factor: f"speed x{factor:g} from {t0:g} to {t1:g} s"),
    "add_event": (add_event, lambda t, name: f"add event {name} at {t:g} s"),
    "move_event": (move_event, lambda index, t: f"move event {index} to {t:g} s"),
    "delete_event": (delete_event, lambda index: f"delete event {index}"),
    "smooth": (smooth_span, lambda t0, t1, window_s: f"smooth {t0:g} .. {t1:g} s with a {window_s:g} s window"),
}


@dataclass(frozen=True)
class EditResult:
    path: Path
    demo: Demonstration
    parent_hash: str
    demo_hash: str
    description: str


def next_version_path(path: str | os.PathLike) -> Path:
    """``demo.jsonl`` -> ``demo.v2.jsonl``, ``demo.v2.jsonl`` -> ``demo.v3.jsonl`` (the first
    that does not exist)."""
    path = Path(path)
    m = re.fullmatch(r"(.*)\.v(\d+)", path.stem)
    stem, n = (m.group(1), int(m.group(2)) + 1) if m else (path.stem, 2)
    while (out := path.with_name(f"{stem}.v{n}{path.suffix}")).exists():
        n += 1
    return out


def edit_file(path: str | os.PathLike, op: str, out: str | os.PathLike | None = None, **args: Any) -> EditResult:
    """Apply edit ``op`` (a key of :data:`EDITS`) with ``args`` to the demonstration file
    ``path`` and write the result as a new version (default :func:`next_version_path`);
    the original is only read. Refuses to overwrite a file."""
    if op not in EDITS:
        raise InputError(f"edit must be one of {', '.join(EDITS)}, got {op!r}")
    path = Path(path)
    read = read_demo(path)
    if read.dropped:
        raise InputError(f"{read.summary(path)}: edit a complete demonstration (plan it once to see what is missing)")
    fn, describe = EDITS[op]
    new = fn(read.demo, **args)
    description = describe(**args)
    parent = demo_hash(read.demo)
    if demo_hash(new) == parent:
        raise InputError(f"{path}: '{description}' changes nothing")
    out = next_version_path(path) if out is None else Path(out)
    if out.resolve() == path.resolve():
        raise InputError(f"{out}: an edit never overwrites its original; choose another --out")
    meta = dict(read.demo.metadata)
    meta["parent"] = {"demo_hash": parent, "file": os.path.relpath(path.resolve(), out.resolve().parent)}
    meta["edit"] = description
    new = replace(new, metadata=meta)
    save_demo(new, out)
    return EditResult(out, new, parent, demo_hash(new), description)


@dataclass(frozen=True)
class Version:
    """One demonstration of a chain: its file, hash, the edit that made it ('' for the
    original), and a problem with its link to the parent ('' when the parent is there with
    the hash the version names)."""
    path: Path
    demo_hash: str
    edit: str
    samples: int
    events: int
    problem: str = ""


def history(path: str | os.PathLike, max_depth: int = 1000) -> list[Version]:
    """The chain from ``path`` back to the original (newest first), every parent checked
    against the hash its child names."""
    chain: list[Version] = []
    path = Path(path)
    seen = set()
    while len(chain) < max_depth:
        demo = read_demo(path).demo
        h = demo_hash(demo)
        parent = demo.metadata.get("parent")
        v = Version(path, h, str(demo.metadata.get("edit", "")), len(demo), len(demo.events))
        if h in seen:
            chain.append(replace(v, problem="the chain loops"))
            break
        seen.add(h)
        if not isinstance(parent, dict):
            chain.append(v)
            break
        parent_path = (path.parent / str(parent.get("file", ""))).resolve()
        if not parent_path.is_file():
            chain.append(replace(v, problem=f"its parent {parent.get('file')} ({str(parent.get('demo_hash'))[:12]}) "
                                            "is missing"))
            break
        got = demo_hash(read_demo(parent_path).demo)
        if got != parent.get("demo_hash"):
            chain.append(replace(v, problem=f"its parent {parent_path.name} was changed (hash {got[:12]}, "
                                            f"expected {str(parent.get('demo_hash'))[:12]})"))
            break
        chain.append(v)
        path = parent_path
    return chain

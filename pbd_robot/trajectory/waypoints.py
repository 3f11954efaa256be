"""The targets of a path: waypoints (dwells and flagged samples), dwells collapsed to
stops in a continuous path, and Douglas-Peucker decimation to the fewest knots."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class WaypointSettings:
    dwell_s: float = 0.5                    # held still at least this long: a waypoint
    dwell_m: float = 1.5e-3                 # ... within this distance
    dwell_rad: float = math.radians(2.0)    # ... and this angle of the dwell's first pose
    trim_fraction: float = 0.2              # dwell ends left out of the robust mean (each side)


@dataclass(frozen=True)
class Waypoint:
    T_base_tcp: np.ndarray    # (4, 4) [m]
    first: int                # index range (into the path's samples) it was taken from
    last: int
    t_s: float                # time of the waypoint's middle [s]
    kind: str                 # "dwell" or "flag"


def _still_run_end(P: np.ndarray, R: np.ndarray, i: int, tol_m: float, tol_rad: float) -> int:
    """Last index j >= i such that samples i..j stay within tol of sample i."""
    n, width = len(P), 32
    while True:       # look at a growing window: a still run is short next to the path
        end = min(i + width, n)
        d = np.linalg.norm(P[i:end] - P[i], axis=1)
        c = (np.einsum("nij,ij->n", R[i:end], R[i]) - 1.0) / 2.0
        out = (d > tol_m) | (np.arccos(np.clip(c, -1, 1)) > tol_rad)
        if out.any():
            return i + int(np.argmax(out)) - 1
        if end == n:
            return n - 1
        width *= 2


def find_waypoints(times: np.ndarray, T_smooth: np.ndarray, T_raw: np.ndarray, flags: np.ndarray,
                   settings: WaypointSettings = WaypointSettings()) -> list[Waypoint]:
    """Waypoints: dwells found on the smoothed poses T_smooth (N, 4, 4), and flagged
    samples outside a dwell. A dwell's pose is the robust mean of the raw (outlier-free,
    unsmoothed) poses T_raw over its middle part: median position, SO(3) mean rotation
    (scipy ``Rotation.mean``). A flagged sample's pose is the smoothed one."""
    n = len(times)
    P, R = T_smooth[:, :3, 3], T_smooth[:, :3, :3]
    runs: list[list[int]] = []
    i = 0
    while i < n:
        j = _still_run_end(P, R, i, settings.dwell_m, settings.dwell_rad)
        if times[j] - times[i] >= settings.dwell_s:
            # a dwell entered while still creeping can break into two runs: join runs that
            # follow each other and whose poses agree within the tolerance
            if runs and runs[-1][1] == i - 1:
                a = runs[-1][0]
                d = np.linalg.norm(P[a:j + 1] - np.median(P[a:j + 1], axis=0), axis=1).max()
                if d <= settings.dwell_m:
                    runs[-1][1] = j
                    i = j + 1
                    continue
            runs.append([i, j])
            i = j + 1
        else:
            i += 1
    out: list[Waypoint] = []
    in_dwell = np.zeros(n, dtype=bool)
    for i, j in runs:
        cut = int(round((j - i + 1) * settings.trim_fraction))
        sel = slice(i + cut, j - cut + 1)
        T = np.eye(4)
        T[:3, 3] = np.median(T_raw[sel, :3, 3], axis=0)
        T[:3, :3] = Rotation.from_matrix(T_raw[sel, :3, :3]).mean().as_matrix()
        out.append(Waypoint(T, i, j, float(0.5 * (times[i] + times[j])), "dwell"))
        in_dwell[i:j + 1] = True
    for k in np.flatnonzero(flags & ~in_dwell):
        out.append(Waypoint(T_smooth[k].copy(), int(k), int(k), float(times[k]), "flag"))
    out.sort(key=lambda w: w.first)
    return out


def collapse_dwells(times: np.ndarray, T_smooth: np.ndarray, T_raw: np.ndarray,
                    settings: WaypointSettings = WaypointSettings()):
    """A path's dwells (as :func:`find_waypoints` finds them) collapsed to one sample each,
    at the dwell's robust mean pose: where the operator held the tool still, the robot is
    to stop, not pass by. Only dwells with motion before and after count: the path goes
    more than twice the dwell tolerance away from the dwell on both sides, and no other
    still stretch follows it back to back (the tool creeping, as at the start and end of a
    slow move, gives such chains).

    Returns (times (R,), T (R, 4, 4), index (R,) of each sample in the input, stops (S,)
    the collapsed samples' indices, dwell_s (S,) how long each dwell lasted [s]); the
    times after a dwell are moved earlier by its duration (the dwell becomes a hold).
    """
    n = len(times)
    found = find_waypoints(times, T_smooth, T_raw, np.zeros(n, dtype=bool), settings)
    bounds = [(-2, -2)] + [(w.first, w.last) for w in found] + [(n + 1, n + 1)]
    P = T_smooth[:, :3, 3]

    def moves_away(sel: slice, w: Waypoint) -> bool:
        return float(np.linalg.norm(P[sel] - w.T_base_tcp[:3, 3], axis=1).max(initial=0.0)) > 2 * settings.dwell_m

    dwells = [w for k, w in enumerate(found, start=1)
              if bounds[k - 1][1] + 1 < w.first and w.last + 1 < bounds[k + 1][0]
              and moves_away(slice(0, w.first), w) and moves_away(slice(w.last + 1, n), w)]
    keep = np.ones(n, dtype=bool)
    T = T_smooth.copy()
    t = np.asarray(times, dtype=np.float64).copy()
    for w in dwells:
        keep[w.first + 1:w.last + 1] = False
        T[w.first] = w.T_base_tcp
        t[w.last + 1:] -= times[w.last] - times[w.first]
    index = np.flatnonzero(keep)
    stops = np.searchsorted(index, [w.first for w in dwells]).astype(int)
    dwell_s = np.array([times[w.last] - times[w.first] for w in dwells])
    return t[index], T[index], index, stops, dwell_s


def decimate(T: np.ndarray, tol_m: float, tol_rad: float, max_step_m: float = math.inf,
             max_step_rad: float = math.inf, keep: Sequence[int] = ()) -> np.ndarray:
    """Douglas-Peucker over position and orientation: the fewest knots (sorted indices into
    T (N, 4, 4), ends and ``keep`` included) such that every sample lies within tol_m of
    the chord between its neighbouring knots and within tol_rad of the slerp between their
    rotations (at the chord parameter of its projection), and no two consecutive knots
    are more than max_step_m / max_step_rad apart."""
    n = len(T)
    inner = sorted({int(k) for k in keep if 0 < int(k) < n - 1})
    if inner:
        bounds = [0, *inner, n - 1]
        return np.unique(np.concatenate([a + decimate(T[a:b + 1], tol_m, tol_rad, max_step_m, max_step_rad)
                                         for a, b in zip(bounds[:-1], bounds[1:])]))
    if n <= 2:
        return np.arange(n)
    P = T[:, :3, 3]
    R = Rotation.from_matrix(T[:, :3, :3])
    keep = np.zeros(n, dtype=bool)
    keep[[0, n - 1]] = True
    stack = [(0, n - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        k = np.arange(i + 1, j)
        chord = P[j] - P[i]
        L2 = float(chord @ chord)
        tau = np.clip(((P[k] - P[i]) @ chord) / L2, 0, 1) if L2 > 0 else np.linspace(0, 1, len(k) + 2)[1:-1]
        e_pos = np.linalg.norm(P[i] + tau[:, None] * chord - P[k], axis=1)
        rv = (R[i].inv() * R[j]).as_rotvec()
        interp = R[i] * Rotation.from_rotvec(tau[:, None] * rv)
        e_rot = (interp.inv() * R[k]).magnitude()
        err = np.maximum(e_pos / tol_m, e_rot / tol_rad)
        too_long = math.sqrt(L2) > max_step_m or np.linalg.norm(rv) > max_step_rad
        worst = int(np.argmax(err))
        if err[worst] > 1.0 or too_long:
            m = int(k[worst]) if err[worst] > 1.0 else (i + j) // 2
            keep[m] = True
            stack += [(i, m), (m, j)]
    return np.flatnonzero(keep)

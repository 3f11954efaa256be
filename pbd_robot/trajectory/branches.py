"""Choosing the arm's configuration for a path, before timing it.

A UR arm reaches most poses in up to eight configurations (shoulder, elbow, wrist:
:func:`~pbd_robot.ur_ik.ur_ik_branches`); path IK keeps the one it starts in. The
nearest to a seed is not always a good one: the upper arm may lie in the table, or the
path may cross a singularity in it. :func:`choose_branch` follows the path's knots in
every configuration of its first pose (a few knots at a time, leaving a configuration at
its first problem), keeps those that reach every knot without a flip or a singularity and
with every link (and the tool) clear of the cell at every knot and half-way between
knots, and takes the clearest (clearance counted up to
``CLEAR_ENOUGH_M``; then the nearest to the preferred seed). When none can, the
PlanError names, for each configuration, where it fails.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import PlanError, UnreachableError

CLEAR_ENOUGH_M = 0.05     # beyond this clearance, configurations count as equally clear


@dataclass(frozen=True)
class BranchChoice:
    """q_start : (6,) joints of the chosen configuration at the first knot [rad]; q_knots :
    (K, 6) its path IK; label : which configuration; clearance_m : its smallest clearance
    at the checked points (nan: not checked); rejected : (label, why) of the others."""
    q_start: np.ndarray
    q_knots: np.ndarray
    report: object
    label: str
    clearance_m: float
    rejected: tuple[tuple[str, str], ...]

    def note(self) -> str:
        clear = "" if math.isnan(self.clearance_m) else f", {self.clearance_m * 1e3:.0f} mm clear of the cell"
        others = f"; {len(self.rejected)} other(s) rejected" if self.rejected else ""
        return f"configuration {self.label}{clear}{others}"


def _label(q: np.ndarray) -> str:
    """The configuration of joints q in words: the sign of sin q3 (elbow) and sin q5 (wrist),
    and the shoulder's side (the sign of the wrist centre's offset seen from the base)."""
    elbow = "elbow +" if math.sin(q[2]) >= 0 else "elbow -"
    wrist = "wrist +" if math.sin(q[4]) >= 0 else "wrist -"
    return f"{elbow}, {wrist}, shoulder {q[0]:+.2f} rad"


def _candidates(robot, T_first: np.ndarray, q_pref: np.ndarray) -> list[np.ndarray]:
    """Joints within the limits for each configuration of the first pose, nearest to q_pref first."""
    from ..ur_ik import ur_ik_branches
    seeds = []
    if getattr(robot, "dh", None) is not None:
        T_flange = T_first @ np.linalg.inv(robot.T_flange_tcp)
        sols, _ = ur_ik_branches(robot.dh, T_flange, float(q_pref[5]))
        seeds = [np.asarray(s, dtype=float) for s in sols]
    out: list[np.ndarray] = []
    for s in [q_pref] + seeds:
        try:
            q = robot.ik(T_first, s)
        except UnreachableError:
            continue
        if not any(np.allclose(q, o, atol=1e-6) for o in out):
            out.append(q)
    rest = sorted(out[1:], key=lambda q: float(np.abs(q - q_pref).max()))
    return out[:1] + rest


CHUNK_KNOTS = 8      # a configuration is followed this many knots at a time, and left at its first problem


def _follow(robot, T_knots, q0, arm, where, what, max_joint_step):
    """Follow the knots from q0, CHUNK_KNOTS at a time: path IK, then (with ``arm``) every
    link clear of the cell at each knot and half-way to the next. Returns (PathIK of all
    knots or None, clearance [m] (nan: not checked), why it fails or ""), stopping at the
    first chunk with a problem (the rest would not change the verdict). PlanError when a
    knot is out of reach (in one configuration: in every one), naming every such knot."""
    from ..reachability import PathIK, ReachabilityReport
    parts, clearance, prev = [], (math.inf if arm is not None else math.nan), None
    for a in range(0, len(T_knots), CHUNK_KNOTS):
        b = min(a + CHUNK_KNOTS, len(T_knots))
        ik = robot.ik_path(T_knots[a:b], q0 if prev is None else prev, max_joint_step=max_joint_step)
        if not ik.report.reachable.all():
            full = robot.ik_path(T_knots, q0, max_joint_step=max_joint_step)   # name every one
            unreachable = np.flatnonzero(~full.report.reachable)
            parts_ = [f"{where(int(i))}: {full.report.details[i]}" for i in unreachable[:8]]
            more = f"; ... and {len(unreachable) - 8} more" if len(unreachable) > 8 else ""
            raise PlanError(f"{what}: part of it cannot be reached, refusing to plan: " + "; ".join(parts_) + more)
        if not ik.report.ok:
            i = int(ik.report.failing[0])
            detail = ik.report.details[i]
            if a and i == 0:          # the chunk's start is the previous knot, not the path's start
                detail = detail.replace("from the start", "from the previous sample")
            return None, clearance, f"{where(a + i)}: {detail}"
        if arm is not None:
            # each knot and half-way to the next: knot, mid, knot, ..., from the last knot of
            # the chunk before (checked there) when there is one
            Q = ik.q if prev is None else np.vstack([prev[None], ik.q])
            points = np.empty((2 * len(Q) - 1, Q.shape[1]))
            points[0::2], points[1::2] = Q, 0.5 * (Q[1:] + Q[:-1])
            first = a if prev is None else a - 1          # the knot of Q[0]
            for k in range(0 if prev is None else 1, len(points)):
                arm.set_joints(points[k])
                slack, who = arm.closest(CLEAR_ENOUGH_M)
                clearance = min(clearance, slack)
                if slack < 0:
                    return None, clearance, f"{where(first + k // 2)}{'' if k % 2 == 0 else ' (and the next knot)'}: {who}"
        parts.append(ik)
        prev = ik.q[-1]
    reps = [p.report for p in parts]
    report = ReachabilityReport(
        reachable=np.concatenate([r.reachable for r in reps]), flags=sum((r.flags for r in reps), ()),
        details=sum((r.details for r in reps), ()),
        **{k: np.concatenate([getattr(r, k) for r in reps]) for k in
           ("joint_margin", "manipulability", "sigma_min", "wrist", "elbow", "shoulder_m", "max_joint_step")})
    return PathIK(np.concatenate([p.q for p in parts]), report), clearance, ""


def choose_branch(robot, T_knots: np.ndarray, q_pref: np.ndarray, cell=None,
                  where: Callable[[int], str] = str, what: str = "the path",
                  max_joint_step: float = 0.3) -> BranchChoice:
    """The configuration to follow the knots T_knots (K, 4, 4) in (see the module
    docstring). q_pref (6,): the preferred start (the user's seed, or the IK's default);
    cell: the dry run's Cell (None: no collision check); max_joint_step: a larger joint
    step between knots is a branch flip [rad] (waypoints: 2 pi). PlanError when no
    configuration can follow the path, naming where each fails."""
    cands = _candidates(robot, T_knots[0], np.asarray(q_pref, dtype=float))
    if not cands:
        raise PlanError(f"{what}: {where(0)} cannot be reached in any configuration")
    arm = None
    if cell is not None:
        from ..sim.arm import PyBulletArm
        arm = PyBulletArm(robot, cell=cell)
    try:
        good, rejected = [], []
        for n, q0 in enumerate(cands):
            label = f"{n + 1} ({_label(q0)})"
            ik, clearance, why = _follow(robot, T_knots, q0, arm, where, what, max_joint_step)
            if why:
                rejected.append((label, why))
                continue
            good.append((q0, ik, label, clearance))
        if not good:
            raise PlanError(f"{what}: no configuration of the arm follows it clear of the cell and away from "
                            f"singularities, refusing to plan: " + "; ".join(f"{lab}: {why}" for lab, why in rejected))
        # the clearest (up to CLEAR_ENOUGH_M), then the nearest to the preferred start (the list's order)
        best = max(range(len(good)), key=lambda i: (min(good[i][3], CLEAR_ENOUGH_M)
                                                   if not math.isnan(good[i][3]) else 0.0, -i))
        q0, ik, label, clearance = good[best]
        rejected += [(g[2], "less clear") for i, g in enumerate(good) if i != best]
        return BranchChoice(q0, ik.q, ik.report, label, float(clearance), tuple(rejected))
    finally:
        if arm is not None:
            arm.close()

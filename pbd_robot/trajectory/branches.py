"""Choosing the arm's configuration for a path, before timing it.

A UR arm reaches most poses in up to eight configurations (shoulder, elbow, wrist:
:func:`~pbd_robot.ur_ik.ur_ik_branches`); path IK keeps the one it starts in. The
nearest to a seed is not always a good one: the upper arm may lie in the table, or the
path may cross a singularity in it. :func:`choose_branch` follows the path's knots in
every configuration of its first pose, keeps those that reach every knot without a flip
or a singularity and with every link (and the tool) clear of the cell at every knot and
half-way between knots, and takes the clearest (clearance counted up to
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
            ik = robot.ik_path(T_knots, q0, max_joint_step=max_joint_step)
            unreachable = np.flatnonzero(~ik.report.reachable)
            if len(unreachable):      # out of reach in one configuration: in every one
                parts = [f"{where(int(i))}: {ik.report.details[i]}" for i in unreachable[:8]]
                more = f"; ... and {len(unreachable) - 8} more" if len(unreachable) > 8 else ""
                raise PlanError(f"{what}: part of it cannot be reached, refusing to plan: " + "; ".join(parts) + more)
            if not ik.report.ok:
                i = int(ik.report.failing[0])
                rejected.append((label, f"{where(i)}: {ik.report.details[i]}"))
                continue
            clearance, why = math.nan, ""
            if arm is not None:
                Q = ik.q
                mid = 0.5 * (Q[1:] + Q[:-1])
                points = np.empty((2 * len(Q) - 1, Q.shape[1]))
                points[0::2], points[1::2] = Q, mid
                clearance = math.inf
                for k, q in enumerate(points):
                    arm.set_joints(q)
                    slack, who = arm.closest(CLEAR_ENOUGH_M)
                    clearance = min(clearance, slack)
                    if slack < 0:
                        at = k // 2
                        why = f"{where(at)}{'' if k % 2 == 0 else ' (and the next knot)'}: {who}"
                        break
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

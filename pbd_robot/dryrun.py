"""Rehearse a trajectory in PyBullet before anything moves.

Checks, each finding named by time, sample and joint or link pair:

- limits: ``trajectory.check_limits`` against the trajectory's own limits and against
  the robot description's (a file cannot claim wider limits than the arm has);
- TCP speed: the planned TCP speed against ``tcp_speed_max_m_s``;
- singularities: ``RobotModel.singularity_measures`` (|sin q5|, |sin q3|, wrist-centre
  distance from the shoulder singularity) against ``SingularityThresholds``;
- collisions: self collisions between non-adjacent links and collisions with the cell
  (table plane, boxes), by ``p.getClosestPoints`` on a kinematic placement of the joints.
  Conservative advancement keeps it fast and exact at the sample level: with slack
  ``s`` (distance minus clearance) at a checked sample, the samples whose accumulated
  motion bound ``sum_j rho_j |dq_j|`` (see ``PyBulletArm._motion_bounds``) stays below
  ``s`` cannot collide and are skipped. The first collision is therefore the first
  sample at which one occurs;
- tracking: the trajectory is streamed to the simulated arm with dynamics (gravity,
  URDF masses, joint effort and speed limits), and the TCP deviation from the planned
  pose is measured at the end of every period.

The :class:`DryRunReport` carries the trajectory's hash; it is written as JSON next to
the trajectory (``NAME.dryrun.json``). Only a passing report of exactly this trajectory
lets :func:`pbd_robot.robot.stream` move a real arm.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .files import atomic_write_text, check_format, json_plain, load_document
from .geometry import inv_T
from .kinematics import load_robot
from .reachability import SingularityThresholds
from .sim.arm import Cell, PyBulletArm, load_cell
from .trajectory.model import JointLimits, Trajectory, check_limits

REPORT_FORMAT = "pbd-robot.dryrun"
KINDS = ("limit", "tcp speed", "singularity", "self collision", "cell collision", "tracking")


@dataclass(frozen=True)
class DryRunSettings:
    """cell : the Cell (default: a table at z = 0); tracking_tolerance_m : largest allowed TCP
    deviation of the simulated arm from the plan [m]; tcp_speed_max_m_s : TCP speed limit
    [m/s] (None: the trajectory's own); singularity : thresholds; lookahead_m : collision
    query distance beyond the clearances [m] (larger: fewer checks far from obstacles);
    tracking : run the dynamics (False: kinematic checks only)."""
    cell: Cell = field(default_factory=Cell)
    tracking_tolerance_m: float = 1.0e-3
    tcp_speed_max_m_s: float | None = None
    singularity: SingularityThresholds = SingularityThresholds()
    lookahead_m: float = 0.05
    tracking: bool = True


@dataclass(frozen=True)
class Finding:
    """One failed check: kind (one of KINDS), sample, time [s], where (joint 1..6 or a link
    pair), what (a sentence with the numbers)."""
    kind: str
    sample: int
    t_s: float
    where: str
    what: str

    def __str__(self) -> str:
        return f"{self.kind} at sample {self.sample} (t = {self.t_s:.3f} s), {self.where}: {self.what}"


@dataclass(frozen=True)
class DryRunReport:
    """Result of a dry run. ``findings``: the first finding of each kind, earliest first;
    ``figures``: the worst values (SI), each with its sample where it applies."""
    trajectory_hash: str
    robot: str
    passed: bool
    n_samples: int
    duration_s: float
    findings: tuple[Finding, ...]
    figures: dict
    cell: str
    wall_time_s: float

    @property
    def first(self) -> Finding | None:
        return self.findings[0] if self.findings else None

    @property
    def realtime_factor(self) -> float:
        return self.duration_s / self.wall_time_s if self.wall_time_s > 0 else math.inf

    def summary(self) -> str:
        f = self.figures
        lines = [f"dry run of {self.trajectory_hash[:12]} ({self.robot}, {self.n_samples} samples, "
                 f"{self.duration_s:.2f} s) in {self.cell}: {'PASSED' if self.passed else 'FAILED'} "
                 f"({self.wall_time_s:.2f} s, {self.realtime_factor:.0f}x real time)"]
        if self.first is not None:
            lines.append(f"first violation: {self.first}")
            lines += [f"  also: {x}" for x in self.findings[1:]]
        lines.append(
            f"worst: tracking {f['max_tracking_error_m'] * 1e3:.4f} mm, clearance {f['min_clearance_m'] * 1e3:.1f} mm "
            f"({f['min_clearance_pair']}), TCP speed {f['peak_tcp_speed_m_s'] * 1e3:.0f} mm/s, "
            f"|sin q5| {f['min_wrist']:.3f}, |sin q3| {f['min_elbow']:.3f}, shoulder {f['min_shoulder_m'] * 1e3:.0f} mm")
        for e in f.get("process_events", ()):
            v = ("on" if e["value"] else "off") if isinstance(e["value"], bool) else f"{e['value']:g}"
            lines.append(f"process: {e['output']} {v} ({e['event']}) at t = {e['t_s']:.3f} s, "
                         f"{e['path_s_m'] * 1e3:.1f} mm along the path, TCP ("
                         + ", ".join(f"{x * 1e3:.1f}" for x in e["xyz_m"])
                         + f") mm; commanded at sample {e['sample']} ({e['lead_s'] * 1e3:.0f} ms early)")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {"format": REPORT_FORMAT, "version": 1, "trajectory_hash": self.trajectory_hash, "robot": self.robot,
                "passed": self.passed, "n_samples": self.n_samples, "duration_s": self.duration_s,
                "cell": self.cell, "wall_time_s": self.wall_time_s,
                "first_violation": None if self.first is None else vars(self.first),
                "findings": [vars(x) for x in self.findings], "figures": self.figures}


def report_path(trajectory_path: str | os.PathLike) -> Path:
    """Where the dry-run report of a trajectory file goes: ``NAME.dryrun.json`` beside it."""
    p = Path(trajectory_path)
    return p.with_name(p.stem + ".dryrun.json")


def save_report(report: DryRunReport, path: str | os.PathLike) -> Path:
    return atomic_write_text(path, json.dumps(report.to_dict(), indent=2, default=json_plain) + "\n")


def load_report(path: str | os.PathLike) -> DryRunReport:
    path = Path(path)
    doc = load_document(path, "dry-run report")
    check_format(doc, path, REPORT_FORMAT)
    try:
        findings = tuple(Finding(**x) for x in doc["findings"])
        return DryRunReport(str(doc["trajectory_hash"]), str(doc["robot"]), bool(doc["passed"]), int(doc["n_samples"]),
                            float(doc["duration_s"]), findings, dict(doc["figures"]), str(doc["cell"]),
                            float(doc["wall_time_s"]))
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"{path}: malformed dry-run report ({e})") from None


def tcp_offset_of(model, traj: Trajectory) -> np.ndarray:
    """T_flange_tcp (4, 4) the trajectory's TCP poses were computed with: from sample 0,
    checked on every sample and against the TCP the trajectory records (InputError if one
    disagrees by more than 1e-6 in any matrix entry: the trajectory is not of this robot
    description, or was changed). ``model``: the robot description (any TCP)."""
    T_fl = np.stack([model.fk(q) for q in traj.q])
    T_flange_tcp = inv_T(T_fl[0]) @ traj.T_base_tcp[0]
    err = np.abs(T_fl @ T_flange_tcp - traj.T_base_tcp).max(axis=(1, 2))
    if err.max() > 1e-6:
        k = int(np.argmax(err > 1e-6))
        raise InputError(f"trajectory sample {k}: T_base_tcp does not match {model.name}'s forward kinematics "
                         f"of q (off by {float(err[k]):.2e}); planned for another robot description?")
    recorded = getattr(traj, "provenance", None)
    if recorded is not None and np.abs(recorded.T_flange_tcp - T_flange_tcp).max() > 1e-6:
        raise InputError(f"the trajectory records the TCP T_flange_tcp {recorded.T_flange_tcp[:3, 3].tolist()} m but "
                         f"its poses are of {T_flange_tcp[:3, 3].tolist()} m; it was changed after planning")
    return T_flange_tcp


def dry_run(traj: Trajectory, settings: DryRunSettings = DryRunSettings(), model=None) -> DryRunReport:
    """Rehearse ``traj`` (see the module docstring). ``model``: the RobotModel (default
    ``load_robot(traj.robot)``)."""
    t_start = time.perf_counter()
    model = load_robot(traj.robot) if model is None else model
    if model.name != traj.robot:
        raise InputError(f"the trajectory was planned for {traj.robot}, not {model.name}")
    if len(traj) < 2:
        raise InputError(f"the trajectory has {len(traj)} sample(s); a dry run needs at least 2")
    model = model.with_tcp(tcp_offset_of(model, traj))
    q, t, M = np.asarray(traj.q), np.asarray(traj.t), len(traj)
    findings: list[Finding] = []
    figures: dict = {}

    # limits: the trajectory's own, and the arm's
    arm_limits = JointLimits.from_robot(model.limits)
    every = 6 * M * 4 + 10     # all violations, so the earliest can be named
    viol = check_limits(traj, max_report=every) + check_limits(traj, arm_limits, max_report=every)
    viol = [v for v in viol if v.quantity != "tcp speed"]
    if viol:
        v = min(viol, key=lambda v: (v.sample, v.joint))
        findings.append(Finding("limit", v.sample, v.t, f"joint {v.joint + 1}",
                                f"{v.quantity} {v.value:.6g}, limit {v.limit:.6g} (SI)"))
    lo, hi = model.limits.q_min, model.limits.q_max
    margin = np.minimum(q - lo, hi - q)
    k, j = np.unravel_index(np.argmin(margin), margin.shape)
    figures["min_joint_margin_rad"], figures["min_joint_margin_at"] = float(margin[k, j]), [int(k), int(j) + 1]

    # TCP speed
    P = np.asarray(traj.T_base_tcp)[:, :3, 3]
    speed = np.r_[0.0, np.linalg.norm(np.diff(P, axis=0), axis=1) / traj.period_s]
    vmax = traj.limits.tcp_speed_max if settings.tcp_speed_max_m_s is None else settings.tcp_speed_max_m_s
    figures["peak_tcp_speed_m_s"], figures["peak_tcp_speed_sample"] = float(speed.max()), int(speed.argmax())
    figures["tcp_speed_limit_m_s"] = None if not math.isfinite(vmax) else float(vmax)
    fast = np.flatnonzero(speed > vmax * (1 + 1e-3))
    if len(fast):
        i = int(fast[0])
        findings.append(Finding("tcp speed", i, float(t[i]), "TCP",
                                f"{speed[i] * 1e3:.1f} mm/s, limit {vmax * 1e3:.1f} mm/s"))

    # singularities
    S = np.array([model.singularity_measures(x) for x in q])
    th = settings.singularity
    names = (("wrist", th.wrist, "|sin q5|", ""), ("elbow", th.elbow, "|sin q3|", ""),
             ("shoulder", th.shoulder_m, "wrist centre from the shoulder singularity", " m"))
    first_sing = None
    for c, (nm, thr, label, unit) in enumerate(names):
        col = S[:, c]
        if np.all(np.isnan(col)):
            figures[f"min_{nm}" + ("_m" if unit else "")] = float("nan")
            continue
        figures[f"min_{nm}" + ("_m" if unit else "")] = float(np.nanmin(col))
        bad = np.flatnonzero(col < thr)
        if len(bad) and (first_sing is None or bad[0] < first_sing.sample):
            i = int(bad[0])
            first_sing = Finding("singularity", i, float(t[i]), f"{nm} singularity",
                                 f"{label} {col[i]:.4f}{unit}, threshold {thr}{unit}")
    if first_sing is not None:
        findings.append(first_sing)

    with PyBulletArm(model, period_s=traj.period_s, q0=q[0], cell=settings.cell) as arm:
        # collisions: conservative advancement over the samples
        step = np.r_[0.0, np.abs(np.diff(q, axis=0)) @ arm.motion_bound_m]
        C = np.cumsum(step)
        k, checks = 0, 0
        min_slack, min_pair, min_at = math.inf, "", -1
        while k < M:
            arm.set_joints(q[k])
            checks += 1
            slack, who = arm.closest(settings.lookahead_m)
            if who is not None and slack < min_slack:
                min_slack, min_pair, min_at = slack, f"{who.a} / {who.b}", k
            if slack < 0:
                kind = "cell collision" if who.b in ("table",) + tuple(b.name for b in settings.cell.boxes) else "self collision"
                findings.append(Finding(kind, k, float(t[k]), f"{who.a} / {who.b}", str(who)))
                break
            if k == M - 1:
                break
            nxt = int(np.searchsorted(C, C[k] + slack, side="left"))
            k = min(max(nxt, k + 1), M - 1)
        figures["min_clearance_m"] = float(min_slack if math.isfinite(min_slack) else settings.lookahead_m)
        figures["min_clearance_pair"] = min_pair or f"nothing within {settings.lookahead_m * 1e3:.0f} mm"
        figures["min_clearance_sample"] = int(min_at)
        figures["collision_checks"] = int(checks)

        # tracking with dynamics
        dev = np.zeros(M)
        if settings.tracking:
            arm.reset(q[0])
            Tp = np.asarray(traj.T_base_tcp)
            Q_meas = arm.follow(q)
            for i in range(M):
                dev[i] = math.dist(model.fk_tcp(Q_meas[i])[:3, 3], Tp[i, :3, 3])
            i = int(dev.argmax())
            bad = np.flatnonzero(dev > settings.tracking_tolerance_m)
            if len(bad):
                b = int(bad[0])
                findings.append(Finding("tracking", b, float(t[b]), "TCP",
                                        f"simulated arm {dev[b] * 1e3:.3f} mm from the planned pose, tolerance "
                                        f"{settings.tracking_tolerance_m * 1e3:.3f} mm (worst {dev[i] * 1e3:.3f} mm "
                                        f"at sample {i})"))
        figures["max_tracking_error_m"] = float(dev.max())
        figures["max_tracking_error_sample"] = int(dev.argmax())
        figures["tracking_checked"] = bool(settings.tracking)
    if traj.events:      # where each process output switches (the table of the report)
        from .trajectory.events import at_time
        figures["process_events"] = [{"event": e.name, "output": e.output, "value": e.value, "sample": e.sample,
                                      "t_s": e.t, "lead_s": e.lead_s, "path_s_m": e.path_s,
                                      "xyz_m": at_time(P, traj.period_s, e.t).tolist()} for e in traj.events]
    findings.sort(key=lambda f: (f.sample, KINDS.index(f.kind)))
    wall = time.perf_counter() - t_start
    return DryRunReport(traj.trajectory_hash, traj.robot, not findings, M, traj.duration_s, tuple(findings), figures,
                        settings.cell.name, wall)


def load_cell_or_default(path: str | os.PathLike | None) -> Cell:
    """The cell in ``path``, or ``./calib/cell.yaml`` / the shipped default cell."""
    if path is None:
        from .resources import default_file
        path = default_file("calib", "cell.yaml")
    return load_cell(path)

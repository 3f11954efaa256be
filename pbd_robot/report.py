"""The HTML report of a workflow run: ``report.html`` and its PNGs (matplotlib, Agg).

Figures: the taught, planned and executed tool-tip paths in 3-D with the drawn (true)
path and the holes (``paths.png``); the executed path's distance from the drawn one
along the replay (``deviation.png``); joint positions against their limits
(``joints.png``) and joint speeds against theirs (``speeds.png``); the time of each
stage (``stages.png``). Tables: accuracy figures, calibration figures, stage times.
"""

from __future__ import annotations

import html
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .files import atomic_write_text

JOINTS = ("base", "shoulder", "elbow", "wrist 1", "wrist 2", "wrist 3")


@dataclass(frozen=True, eq=False)
class ReportData:
    """Everything the report shows. Paths are (N, 3) tool-tip positions in the robot base
    frame [m]; traj_t (M,) [s], traj_q / traj_qd (M, 6) [rad], [rad/s]; limits (6,);
    exec_t (K,) when each executed sample's measurement was taken, on the trajectory's time
    axis (the controller's timestamps from the stream's first period on) [s]; exec_q,
    exec_qd (K, 6) measured joints [rad] and joint speeds [rad/s] (the controller's
    ``actual_qd``, not differences of samples)."""

    title: str
    drawn_base: np.ndarray
    taught_base: np.ndarray
    planned_base: np.ndarray
    executed_base: np.ndarray
    holes_base: np.ndarray
    traj_t: np.ndarray
    traj_q: np.ndarray
    traj_qd: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    exec_t: np.ndarray
    exec_q: np.ndarray
    exec_qd: np.ndarray
    fidelity: object
    executed_deviation_m: np.ndarray    # (K,) distance of each executed sample from the drawn path [m]
    figures: dict
    stage_s: dict
    notes: tuple[str, ...] = ()
    files: dict = field(default_factory=dict)
    process: tuple = ()     # ProcessSwitch per output switch of a process event


@dataclass(frozen=True)
class ProcessSwitch:
    """Where a process output switched, against where the operator switched it, base frame [m].

    operator_xyz : the tool tip when the operator pressed the pedal (the truth)
    planned_xyz : the planned tool tip at the event's place
    executed_xyz : the executed tool tip when the output took effect (switched on the
        controller + its lead: the valve's latency); None if it never switched
    """
    event: str
    output: str
    value: object
    operator_xyz: np.ndarray
    planned_xyz: np.ndarray
    executed_xyz: np.ndarray | None
    switched_t_s: float | None      # when it switched, on the trajectory's time axis [s]


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path: Path) -> str:
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    os.replace(tmp, path)
    return path.name


def plot_paths(data: ReportData, path: Path) -> str:
    plt = _plt()
    fig = plt.figure(figsize=(11, 5.2))
    mm = 1e3
    curves = ((data.drawn_base, dict(color="0.2", lw=2.4, alpha=0.35), "drawn (true)"),
              (data.taught_base, dict(color="tab:orange", lw=0, marker=".", ms=2), "taught (tracked)"),
              (data.planned_base, dict(color="tab:blue", lw=1.0), "planned"),
              (data.executed_base, dict(color="tab:red", lw=0.8, ls="--"), "executed"))
    H = data.holes_base * mm
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    for P, style, label in curves:
        ax.plot(P[:, 0] * mm, P[:, 1] * mm, P[:, 2] * mm, label=label, **style)
    ax.scatter(H[:, 0], H[:, 1], H[:, 2], color="k", marker="x", s=30, label="holes")
    ax.set_xlabel("x [mm]"); ax.set_ylabel("y [mm]"); ax.set_zlabel("z [mm]")
    ax.view_init(elev=28, azim=-60)
    ax.set_title("3-D view")
    ax.legend(loc="upper left", fontsize=8)
    top = fig.add_subplot(1, 2, 2)
    for P, style, label in curves:
        top.plot(P[:, 0] * mm, P[:, 1] * mm, label=label, **style)
    top.scatter(H[:, 0], H[:, 1], color="k", marker="x", s=30, label="holes")
    for i, sw in enumerate(data.process):
        for P, style, label in ((sw.operator_xyz, dict(color="tab:green", marker="*", s=140), "operator switched"),
                                (sw.executed_xyz, dict(facecolors="none", edgecolors="tab:red", marker="o", s=90),
                                 "output switched (executed)")):
            if P is None:
                continue
            lab = label if i == 0 else None
            ax.scatter([P[0] * mm], [P[1] * mm], [P[2] * mm], label=lab, **style)
            top.scatter([P[0] * mm], [P[1] * mm], label=lab, **style)
        top.annotate(f"{sw.event}", (sw.operator_xyz[0] * mm, sw.operator_xyz[1] * mm), fontsize=7,
                     xytext=(4, 4), textcoords="offset points", color="tab:green")
    if data.process:
        ax.legend(loc="upper left", fontsize=8)
    top.set_xlabel("x [mm]"); top.set_ylabel("y [mm]")
    top.set_aspect("equal", adjustable="datalim")
    top.grid(alpha=0.3)
    top.set_title("from above")
    fig.suptitle("tool-tip paths in the robot base frame")
    fig.subplots_adjust(wspace=0.35)
    name = _save(fig, path)
    plt.close(fig)
    return name


def plot_deviation(data: ReportData, path: Path, distances_m: np.ndarray) -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 3.2))
    ax.plot(data.exec_t, distances_m * 1e3, lw=0.8, color="tab:red")
    f = data.fidelity
    ax.axhline(f.rms_m * 1e3, color="k", ls="--", lw=0.8, label=f"RMS {f.rms_m * 1e3:.3f} mm")
    ax.set_xlabel("trajectory time [s]"); ax.set_ylabel("distance [mm]")
    ax.set_title("executed tool tip: distance from the drawn path (base frame)")
    ax.legend()
    ax.grid(alpha=0.3)
    name = _save(fig, path)
    plt.close(fig)
    return name


def plot_joints(data: ReportData, path: Path, speeds: bool) -> str:
    plt = _plt()
    fig, axes = plt.subplots(2, 3, figsize=(12, 5.5), sharex=True)
    for j, ax in enumerate(axes.ravel()):
        if speeds:
            ax.plot(data.traj_t, data.traj_qd[:, j], lw=1.0, label="planned")
            if len(data.exec_t):
                ax.plot(data.exec_t, data.exec_qd[:, j], lw=0.6, ls="--", color="tab:red", label="executed")
            for s in (-1, 1):
                ax.axhline(s * data.qd_max[j], color="k", lw=0.8, ls=":")
            ax.set_ylabel("speed [rad/s]")
        else:
            ax.plot(data.traj_t, data.traj_q[:, j], lw=1.0, label="planned")
            if len(data.exec_t):
                ax.plot(data.exec_t, data.exec_q[:, j], lw=0.6, ls="--", color="tab:red", label="executed")
            lo, hi = data.q_min[j], data.q_max[j]
            span = max(np.ptp(data.traj_q[:, j]), 0.2)
            mid = data.traj_q[:, j].mean()
            ax.set_ylim(max(lo, mid - span) - 0.1, min(hi, mid + span) + 0.1)
            ax.set_ylabel("position [rad]")
            ax.set_title(f"{JOINTS[j]}: limits {lo:.2f} .. {hi:.2f} rad", fontsize=9)
        if speeds:
            peak = float(np.abs(data.traj_qd[:, j]).max())
            ax.set_title(f"{JOINTS[j]}: peak {peak:.2f} of {data.qd_max[j]:.2f} rad/s", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("joint speeds against the (speed-scaled) limits" if speeds else "joint positions")
    name = _save(fig, path)
    plt.close(fig)
    return name


def plot_stages(stage_s: dict, path: Path) -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 0.45 * len(stage_s) + 1))
    names = list(stage_s)
    ax.barh(names[::-1], [stage_s[n] for n in names[::-1]], color="tab:blue")
    for i, n in enumerate(names[::-1]):
        ax.text(stage_s[n], i, f" {stage_s[n]:.1f} s", va="center", fontsize=8)
    ax.set_xlabel("wall time [s]")
    ax.set_title(f"time per stage (total {sum(stage_s.values()):.1f} s)")
    name = _save(fig, path)
    plt.close(fig)
    return name


def _table(rows) -> str:
    body = "".join(f"<tr><th>{html.escape(str(a))}</th><td>{html.escape(str(b))}</td></tr>" for a, b in rows)
    return f"<table>{body}</table>"


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    return str(v)


def write_report(folder: str | os.PathLike, data: ReportData) -> Path:
    """Write ``folder/report.html`` and its PNGs; returns the HTML's path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    d = data.executed_deviation_m
    images = {
        "paths": plot_paths(data, folder / "paths.png"),
        "deviation": plot_deviation(data, folder / "deviation.png", d),
        "joints": plot_joints(data, folder / "joints.png", speeds=False),
        "speeds": plot_joints(data, folder / "speeds.png", speeds=True),
    }
    stage = dict(data.stage_s)
    images["stages"] = plot_stages(stage, folder / "stages.png")
    f = data.fidelity
    acc = [("executed vs drawn path, RMS", f"{f.rms_m * 1e3:.3f} mm"),
           ("executed vs drawn path, max", f"{f.max_m * 1e3:.3f} mm"),
           ("drawn path not covered by the executed one, max", f"{f.coverage_max_m * 1e3:.3f} mm"),
           ("holes: distance to the executed path, mean / max",
            f"{f.holes_m.mean() * 1e3:.3f} / {f.holes_m.max() * 1e3:.3f} mm"),
           ("executed samples", f.samples)]
    sections = []
    for name, values in data.figures.items():
        if isinstance(values, dict):
            sections.append(f"<h3>{html.escape(name)}</h3>" + _table((k, _fmt(v)) for k, v in values.items()))
    process = ""
    if data.process:
        head = ("event", "output", "value", "switched at t [s]", "operator switched at [mm]", "planned place [mm]",
                "executed, when it switched [mm]", "planned - operator [mm]", "executed - operator [mm]")
        rows = []
        for sw in data.process:
            xyz = lambda P: "-" if P is None else ", ".join(f"{x * 1e3:.1f}" for x in P)
            dist = lambda P: "-" if P is None else f"{np.linalg.norm(P - sw.operator_xyz) * 1e3:.2f}"
            rows.append((sw.event, sw.output, _fmt(sw.value), "-" if sw.switched_t_s is None else f"{sw.switched_t_s:.3f}",
                         xyz(sw.operator_xyz), xyz(sw.planned_xyz), xyz(sw.executed_xyz), dist(sw.planned_xyz),
                         dist(sw.executed_xyz)))
        cells = lambda r, tag: "".join(f"<{tag}>{html.escape(str(c))}</{tag}>" for c in r)
        process = ("<h2>Process: where the outputs switched</h2><p>The scripted operator switched the dispenser "
                   "with a pedal while teaching; the plan placed each switch at its place on the path, and replay "
                   "set the output early by its lead (the dispenser's latency), so that it takes effect there. "
                   "Positions are tool tips in the robot base frame; executed: the true tip when the output took "
                   "effect (the stand-in's own output bits, plus the lead). Markers on the path plots above: "
                   "star = operator, circle = executed.</p>"
                   f"<table><tr>{cells(head, 'th')}</tr>" + "".join(f"<tr>{cells(r, 'td')}</tr>" for r in rows)
                   + "</table>")
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in data.notes) or "<li>none</li>"
    files = _table(data.files.items())
    doc = f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{html.escape(data.title)}</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:2em auto;color:#222}}
table{{border-collapse:collapse;margin:0.5em 0 1em}}th,td{{border:1px solid #ccc;padding:3px 8px;text-align:left}}
th{{background:#f3f3f3;font-weight:normal}}img{{max-width:100%;border:1px solid #ddd;margin:0.5em 0}}</style></head>
<body><h1>{html.escape(data.title)}</h1>
<h2>Fidelity: what the robot did against what the operator drew</h2>
<p>The executed tool tip (measured joints, forward kinematics with the tool as it is really bolted on) against the
tip path the scripted operator drew, both in the robot base frame of the synthetic cell (true camera pose).
This is tracking, both calibrations, planning and execution together.</p>
{_table(acc)}
<img src="{images['paths']}" alt="paths"><img src="{images['deviation']}" alt="deviation">
{process}
<h2>Joints</h2><img src="{images['joints']}" alt="joints"><img src="{images['speeds']}" alt="speeds">
<h2>Stages</h2>{_table((k, f"{v:.2f} s") for k, v in stage.items())}<img src="{images['stages']}" alt="stages">
<h2>Figures per stage</h2>{''.join(sections)}
<h2>Notes</h2><ul>{notes}</ul>
<h2>Files</h2>{files}
</body></html>
"""
    return atomic_write_text(folder / "report.html", doc)

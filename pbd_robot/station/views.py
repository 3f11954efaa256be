"""What the station's page shows, in plain JSON-able values: the planned and taught paths,
joints and speeds, the arm's links along a trajectory, the dry run's verdict and worst
sample, executed against planned, and the cell."""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from .storage import CELL_KINDS

PATH_POINTS_MAX = 4000          # points of a path sent to the page


class PageViews:
    """The page's data of :class:`~pbd_robot.station.service.Station` (a part of it)."""

    def trajectory_view(self, tid: int) -> dict:
        """Planned path, joints and speeds (decimated) and the taught path, in the base frame."""
        from ..demonstration import read_demo
        from ..export import load_trajectory
        from ..handeye_files import load_handeye
        row = self.trajectory_row(tid)
        traj = load_trajectory(self.store.root / row["path"])
        step = max(1, len(traj) // 1500)
        idx = np.r_[np.arange(0, len(traj), step), len(traj) - 1]
        P = traj.T_base_tcp[:, :3, 3]
        v = np.r_[0.0, np.linalg.norm(np.diff(P, axis=0), axis=1) / traj.period_s]
        taught = []
        if row["demonstration_id"] is not None:
            d = self.demonstration(row["demonstration_id"])
            demo = read_demo(self.store.root / d["path"]).demo
            T_base_cam = load_handeye(self.cell_file("handeye")).T_base_cam
            Pd = np.einsum("ij,njk->nik", T_base_cam, demo.T_cam_tool)[:, :3, 3]
            taught = _decimate(Pd, PATH_POINTS_MAX)
        return {"trajectory_id": tid, "trajectory_hash": traj.trajectory_hash, "robot": traj.robot,
                "duration_s": traj.duration_s, "period_s": traj.period_s, "samples": len(traj),
                "t_s": traj.t[idx].tolist(), "q_rad": traj.q[idx].tolist(), "qd_rad_s": traj.qd[idx].tolist(),
                "qd_max_rad_s": traj.limits.qd_max.tolist(), "tcp_speed_m_s": v[idx].tolist(),
                "tcp_m": np.round(P[idx], 5).tolist(),
                "planned_m": _decimate(P, PATH_POINTS_MAX), "taught_m": taught}

    def animation(self, tid: int, fps: float = 25.0) -> dict:
        """Link frames of the arm along the trajectory's joint samples (what the dry run
        rehearses), ``fps`` frames per second of trajectory time."""
        from ..export import load_trajectory
        from ..replay import replay_model
        row = self.trajectory_row(tid)
        traj = load_trajectory(self.store.root / row["path"])
        model = replay_model(traj)
        step = max(1, int(round(1.0 / (fps * traj.period_s))))
        idx = np.r_[np.arange(0, len(traj), step), len(traj) - 1]
        frames = [link_points(model, traj.q[k]) for k in idx]
        return {"trajectory_id": tid, "t_s": traj.t[idx].tolist(), "sample": idx.tolist(), "links_m": frames}

    def dry_run_view(self, rid: int) -> dict:
        from ..dryrun import load_report
        row = self.dry_run_row(rid)
        rep = load_report(self.store.root / row["report_path"])
        f = rep.figures
        worst = None
        if rep.first is not None:
            worst = {"sample": rep.first.sample, "t_s": rep.first.t_s, "what": str(rep.first)}
        elif int(f.get("min_clearance_sample", -1)) >= 0:
            k = int(f["min_clearance_sample"])
            worst = {"sample": k, "what": f"closest approach {f['min_clearance_m'] * 1e3:.1f} mm "
                                          f"({f['min_clearance_pair']})"}
        elif int(f.get("max_tracking_error_sample", -1)) >= 0:
            k = int(f["max_tracking_error_sample"])
            worst = {"sample": k, "what": f"largest simulated tracking error {f['max_tracking_error_m'] * 1e3:.4f} mm "
                                          f"(nothing of the cell within {f['min_clearance_m'] * 1e3:.0f} mm)"}
        return {"dry_run_id": rid, "trajectory_id": row["trajectory_id"], "passed": rep.passed,
                "summary": rep.summary(), "findings": [dataclasses.asdict(x) for x in rep.findings],
                "figures": json.loads(json.dumps(f, default=float)), "worst": worst}

    def run_view(self, rid: int) -> dict:
        """Executed against planned (from the run's CSV)."""
        import csv
        row = self.run_row(rid)
        out = dict(row)
        if row["executed_path"]:
            with open(self.store.root / row["executed_path"], newline="") as f:
                rows = list(csv.DictReader(f))
            step = max(1, len(rows) // 1500)
            rows = rows[::step]
            out["t_s"] = [float(r["t_s"]) for r in rows]
            out["q_rad"] = [[float(r[f"q{j}_rad"]) for j in range(1, 7)] for r in rows]
            out["q_plan_rad"] = [[float(r[f"q{j}_plan_rad"]) for j in range(1, 7)] for r in rows]
            out["executed_m"] = [[float(r[c]) for c in ("x_m", "y_m", "z_m")] for r in rows]
            out["deviation_mm"] = [float(r["path_deviation_m"]) * 1e3 for r in rows]
        return out

    def cell_view(self) -> dict:
        """Table and boxes (base frame) and the arm at rest, for the 3-D view."""
        from ..dryrun import load_cell_or_default
        from ..kinematics import load_robot
        cell = load_cell_or_default(self.cell_file("cell"))
        model = load_robot("ur5e")
        return {"cell": self.cell, "table_z_m": cell.table_z_m,
                "boxes": [{"name": b.name, "T_base_box": np.asarray(b.T_base_box).tolist(),
                           "size_m": np.asarray(b.size_m).tolist()} for b in cell.boxes],
                "arm_links_m": link_points(model, np.array([0.0, -1.9, 1.9, -1.57, -1.57, 0.0])),
                "files": {k: self.store.cell_file(self.cell, k) for k in CELL_KINDS}}


def link_points(model, q) -> list:
    """Positions (8, 3) [m]: base, the six joint origins, the TCP, for joints q (6,) [rad]."""
    import pinocchio as pin
    pin.forwardKinematics(model.model, model.data, np.asarray(q, dtype=float))
    P = [[0.0, 0.0, 0.0]] + [model.data.oMi[i].translation.tolist() for i in range(1, model.model.njoints)]
    P.append(model.fk_tcp(q)[:3, 3].tolist())
    return [[round(x, 5) for x in p] for p in P]


def _decimate(P: np.ndarray, n_max: int) -> list:
    step = max(1, int(np.ceil(len(P) / n_max)))
    idx = np.r_[np.arange(0, len(P), step), len(P) - 1] if len(P) else np.arange(0)
    return np.round(P[idx], 5).tolist()

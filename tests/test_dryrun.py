"""Dry run: each check against ground truth (a brute-force scan, known configurations)."""

import math

import numpy as np
import pytest

from pbd_robot.testing import waypoint_trajectory
from pbd_robot.dryrun import DryRunSettings, dry_run, load_report, report_path, save_report
from pbd_robot.errors import InputError
from pbd_robot.geometry import make_T
from pbd_robot.kinematics import load_robot
from pbd_robot.sim.arm import Box, Cell, PyBulletArm, load_cell
from pbd_robot.trajectory import JointLimits, Trajectory, concatenate, time_ptp


@pytest.fixture(scope="module")
def model():
    return load_robot("ur5e")


@pytest.fixture(scope="module")
def traj(model):
    return waypoint_trajectory(model, 1.5, seed=1)


def _ptp(model, qs, speed=0.5):
    lim = JointLimits.from_robot(model.limits).scaled(speed)
    parts = [time_ptp(a, b, lim, model.period_s) for a, b in zip(qs[:-1], qs[1:])]
    w = concatenate(parts, model.period_s)
    n = len(w.q)
    return Trajectory(robot=model.name, period_s=model.period_s, t=np.arange(n) * model.period_s, q=w.q, qd=w.qd,
                      qdd=w.qdd, T_base_tcp=np.stack([model.fk_tcp(x) for x in w.q]), limits=lim, speed=speed,
                      mode="waypoints", demo_hash="test", knots=np.asarray(w.knot), segments=("joint",) * (len(w.knot) - 1))


def _first_contact_brute_force(model, traj, cell):
    with PyBulletArm(model, cell=cell) as arm:
        for k, q in enumerate(traj.q):
            arm.set_joints(q)
            if arm.contacts():
                return k, arm.contacts()[0]
    return None, None


def test_valid_trajectory_passes_with_figures(model, traj, tmp_path):
    rep = dry_run(traj, model=model)
    assert rep.passed and rep.first is None and rep.trajectory_hash == traj.trajectory_hash
    assert rep.figures["max_tracking_error_m"] < 1e-4
    assert rep.figures["collision_checks"] < len(traj)          # conservative advancement skips samples
    path = save_report(rep, report_path(tmp_path / "t.json"))
    assert path.name == "t.dryrun.json"
    back = load_report(path)
    assert back.passed and back.trajectory_hash == traj.trajectory_hash and back.figures == rep.figures


@pytest.mark.parametrize("k_box", [200, 450, 700])
def test_first_cell_collision_is_the_brute_force_first(model, traj, k_box):
    rng = np.random.default_rng(k_box)
    p = traj.T_base_tcp[k_box, :3, 3] + rng.normal(0, 0.02, 3)
    cell = Cell(boxes=(Box("post", make_T(np.eye(3), p), np.array([0.08, 0.08, 0.08])),))
    rep = dry_run(traj, DryRunSettings(cell=cell, tracking=False), model)
    k_true, c_true = _first_contact_brute_force(model, traj, cell)
    assert k_true is not None
    assert not rep.passed and rep.first.kind == "cell collision"
    assert rep.first.sample == k_true and rep.first.t_s == pytest.approx(traj.t[k_true])
    assert "post" in rep.first.where


def test_table_collision_names_link_and_table(model):
    q0 = np.array([0.0, -1.9, 1.9, -1.57, -1.57, 0.0])
    q1 = np.array([0.0, -0.2, 1.0, -1.57, -1.57, 0.0])   # reaches down past the table top
    tr = _ptp(model, [q0, q1])
    rep = dry_run(tr, DryRunSettings(cell=Cell(table_z_m=0.0), tracking=False), model)
    k_true, c_true = _first_contact_brute_force(model, tr, Cell(table_z_m=0.0))
    assert rep.first.kind == "cell collision" and rep.first.sample == k_true and "table" in rep.first.where


def test_self_collision_of_a_folding_elbow(model):
    q0 = np.array([0.0, -1.0, 2.0, -1.5, -1.5, 0.0])
    q1 = np.array([0.0, -1.0, 3.0, -1.5, -1.5, 0.0])
    rep = dry_run(_ptp(model, [q0, q1]), DryRunSettings(cell=Cell(table_z_m=None), tracking=False), model)
    assert rep.first.kind == "self collision"
    assert "upper_arm_link" in rep.first.where or "shoulder_link" in rep.first.where


def test_singularity_and_tcp_speed(model):
    q0 = np.array([0.0, -1.9, 1.9, -1.57, -0.6, 0.0])
    q1 = np.array([0.0, -1.9, 1.9, -1.57, 0.6, 0.0])     # wrist 2 through 0: |sin q5| = 0
    tr = _ptp(model, [q0, q1])
    rep = dry_run(tr, DryRunSettings(tracking=False, tcp_speed_max_m_s=0.05), model)
    kinds = {f.kind: f for f in rep.findings}
    s = np.abs(np.sin(tr.q[:, 4]))
    assert kinds["singularity"].sample == int(np.flatnonzero(s < 0.05)[0])
    assert "wrist" in kinds["singularity"].where
    v = np.r_[0, np.linalg.norm(np.diff(tr.T_base_tcp[:, :3, 3], axis=0), axis=1)] / tr.period_s
    assert kinds["tcp speed"].sample == int(np.flatnonzero(v > 0.05 * 1.001)[0])


def test_limit_violation_names_joint(model, traj):
    lim = traj.limits
    tight = JointLimits(lim.q_min, lim.q_max, lim.qd_max * 0.5, lim.qdd_max, lim.qddd_max)
    bad = Trajectory(robot=traj.robot, period_s=traj.period_s, t=traj.t, q=traj.q, qd=traj.qd, qdd=traj.qdd,
                     T_base_tcp=traj.T_base_tcp, limits=tight, speed=traj.speed, mode=traj.mode,
                     demo_hash=traj.demo_hash, knots=traj.knots, segments=traj.segments)
    rep = dry_run(bad, DryRunSettings(tracking=False), model)
    assert rep.first.kind == "limit" and rep.first.where.startswith("joint ") and "velocity" in rep.first.what
    v = np.abs(np.diff(traj.q, axis=0)) / traj.period_s
    assert rep.first.sample == int(np.flatnonzero((v > tight.qd_max * (1 + 1e-6) + 1e-9).any(axis=1))[0]) + 1


def test_tracking_is_measured(model, traj):
    # a 1 nm tolerance cannot be met by the dynamic simulation: the check must fire
    rep = dry_run(traj, DryRunSettings(tracking_tolerance_m=1e-9), model)
    assert not rep.passed and any(f.kind == "tracking" for f in rep.findings)
    assert 1e-9 < rep.figures["max_tracking_error_m"] < 1e-3


def test_trajectory_of_another_tcp_is_refused(model, traj):
    T = traj.T_base_tcp.copy()
    T[len(T) // 2, 2, 3] += 1e-3
    bad = Trajectory(robot=traj.robot, period_s=traj.period_s, t=traj.t, q=traj.q, qd=traj.qd, qdd=traj.qdd,
                     T_base_tcp=T, limits=traj.limits, speed=traj.speed, mode=traj.mode, demo_hash="x",
                     knots=traj.knots, segments=traj.segments)
    with pytest.raises(InputError, match="does not match ur5e's forward kinematics"):
        dry_run(bad, model=model)


def test_cell_file(tmp_path):
    from pbd_robot.resources import packaged_file
    c = load_cell(packaged_file("calib", "cell.yaml"))
    assert c.table_z_m == 0.0 and c.boxes == () and c.table_ignore == ("base",)
    good = tmp_path / "c.yaml"
    good.write_text("format: pbd-robot.cell\nversion: 1\ntable: null\nboxes:\n"
                    "  - {name: a, size_m: [0.1, 0.2, 0.3], xyz_m: [0.5, 0, 0.1], rotvec_rad: [0, 0, 1.5707963]}\n")
    c = load_cell(good)
    assert c.table_z_m is None and c.boxes[0].name == "a"
    np.testing.assert_allclose(c.boxes[0].T_base_box[:3, 0], [0, 1, 0], atol=1e-6)
    for text, msg in (("format: x\nversion: 1\n", "format must be"),
                      ("format: pbd-robot.cell\nversion: 1\nboxes:\n  - {size_m: [0.1, -1, 1], xyz_m: [0, 0, 0]}\n",
                       r"boxes\[0\].size_m must be positive"),
                      ("format: pbd-robot.cell\nversion: 1\nboxes:\n  - {size_m: [0.1, 1], xyz_m: [0, 0, 0]}\n",
                       r"boxes\[0\].size_m must have shape 3"),
                      ("format: pbd-robot.cell\nversion: 1\ntable: {height_m: 0, ignore_links: [foot]}\n", "foot")):
        p = tmp_path / "bad.yaml"
        p.write_text(text)
        with pytest.raises(InputError, match=msg):
            PyBulletArm("ur5e", cell=load_cell(p)).close()

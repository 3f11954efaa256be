"""The arm's configuration is chosen to keep every link and the tool clear of the cell;
the tool is a collision body in the dry run."""

import math

import numpy as np
import pytest

from pbd_robot.testing import synthetic_demo
from pbd_robot.dryrun import DryRunSettings, dry_run
from pbd_robot.errors import PlanError
from pbd_robot.kinematics import load_robot
from pbd_robot.sim.arm import Box, Cell, ToolShape, load_cell
from pbd_robot.tcp import parse_tcp
from pbd_robot.trajectory import JointLimits, PlanRequest, Trajectory, plan

KINEMATIC = dict(tracking=False)


@pytest.fixture(scope="module")
def robot():
    return load_robot("ur5e")


def _near_table_demo(seed):
    """A small continuous path 7-12 cm above the table, somewhere around the robot (as the bench's)."""
    rng = np.random.default_rng(seed)
    c = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.55, -0.25) * rng.choice([-1, 1]), rng.uniform(0.07, 0.12)])
    return synthetic_demo(rng, "continuous", n_samples=300, size_m=0.08, centre_m=c)


def test_configuration_keeps_the_arm_clear_where_the_nearest_one_collides(robot):
    """Seed 1: the configuration nearest the IK's default start folds the upper arm into
    the wrist (the dry run fails); the chosen one passes its dry run."""
    sd = _near_table_demo(1)
    cell = Cell()
    nearest = plan(PlanRequest(sd.demo, robot, sd.T_base_cam)).trajectory          # no cell: the old choice
    assert not dry_run(nearest, DryRunSettings(cell=cell, **KINEMATIC), robot).passed
    res = plan(PlanRequest(sd.demo, robot, sd.T_base_cam, cell=cell))
    assert any(n.startswith("configuration ") for n in res.notes)
    assert dry_run(res.trajectory, DryRunSettings(cell=cell), robot).passed


def test_no_configuration_clear_is_refused_naming_where(robot):
    """A box over the whole work area at the path's height: no configuration is clear;
    the error names the box and the demonstration samples."""
    sd = _near_table_demo(0)
    P = sd.T_base_tcp_true[:, :3, 3]
    centre = 0.5 * (P.min(axis=0) + P.max(axis=0))
    box = Box("fixture", np.block([[np.eye(3), centre[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]),
              np.array([0.6, 0.6, 0.04]))
    with pytest.raises(PlanError, match=r"no configuration .* fixture.*demo sample") as e:
        plan(PlanRequest(sd.demo, robot, sd.T_base_cam, cell=Cell(boxes=(box,))))
    assert str(e.value).count("fixture") >= 2      # each configuration says where it fails


def test_a_configuration_followed_in_chunks_is_the_path_ik_of_all_knots(robot):
    """choose_branch follows each configuration a few knots at a time and leaves it at its first
    problem: the chosen one's joints and report are what one path IK of every knot gives, and a
    rejected one is rejected at the knot where the whole path's check finds its first problem."""
    from pbd_robot.trajectory.branches import CHUNK_KNOTS, _candidates, _follow, choose_branch
    from pbd_robot.sim.arm import PyBulletArm
    from pbd_robot.trajectory import decimate, smooth_path, tcp_poses
    sd = _near_table_demo(1)
    T = smooth_path(sd.demo.times, tcp_poses(sd.demo, sd.T_base_cam))
    T_knots = T[decimate(T, 0.3e-3, math.radians(0.5), 0.05, math.radians(10))]
    assert len(T_knots) > 2 * CHUNK_KNOTS
    cell = Cell()
    choice = choose_branch(robot, T_knots, robot.ik(T_knots[0]), cell)
    whole = robot.ik_path(T_knots, choice.q_start)
    np.testing.assert_array_equal(choice.q_knots, whole.q)
    assert choice.report.flags == whole.report.flags and choice.report.details == whole.report.details
    for name in ("joint_margin", "manipulability", "sigma_min", "wrist", "elbow", "shoulder_m", "max_joint_step"):
        np.testing.assert_array_equal(getattr(choice.report, name), getattr(whole.report, name))
    # every configuration: rejected exactly when the whole path's IK or its collision check
    # (each knot and half-way, found the slow way) finds a problem, at one of those knots
    arm, rejected = PyBulletArm(robot, cell=cell), 0
    try:
        for q0 in _candidates(robot, T_knots[0], robot.ik(T_knots[0])):
            _, _, why = _follow(robot, T_knots, q0, arm, str, "path", 0.3)
            full = robot.ik_path(T_knots, q0)
            first_flag = int(full.report.failing[0]) if len(full.report.failing) else len(T_knots)
            hit = len(T_knots)
            for k in range(2 * len(T_knots) - 1):
                q = full.q[k // 2] if k % 2 == 0 else 0.5 * (full.q[k // 2] + full.q[k // 2 + 1])
                arm.set_joints(q)
                if arm.closest(0.05)[0] < 0:
                    hit = k // 2
                    break
            assert (why == "") == (min(first_flag, hit) == len(T_knots))
            if why:      # within a chunk an IK problem is named before a collision, as over the whole path
                assert int(why.split(":")[0].split(" ")[0]) in (first_flag, hit)
                rejected += 1
        assert rejected >= 3
    finally:
        arm.close()


def _still(model, q, T_flange_tcp, n=50):
    """A trajectory resting at joints q (n samples)."""
    Q = np.repeat(np.asarray(q, dtype=float)[None], n, 0)
    T = np.stack([model.fk(x) for x in Q]) @ T_flange_tcp
    return Trajectory(robot=model.name, period_s=model.period_s, t=np.arange(n) * model.period_s, q=Q,
                      qd=np.zeros_like(Q), qdd=np.zeros_like(Q), T_base_tcp=T,
                      limits=JointLimits.from_robot(model.limits), speed=1.0, mode="waypoints", demo_hash="still",
                      knots=np.array([0, n - 1]), segments=("joint",))


def test_a_tool_reaching_the_table_fails_the_dry_run(robot, tmp_path):
    q = np.array([0.0, -1.9, 1.9, -1.57, -1.57, 0.0])            # flange pointing down
    z = robot.fk(q)[2, 3]
    short = parse_tcp(f"0,0,{z - 0.1:.4f},0,0,0")                  # ends 10 cm above the table
    long = parse_tcp(f"0,0,{z + 0.05:.4f},0,0,0")                  # its cylinder 4 cm into it
    settings = DryRunSettings(cell=Cell(), **KINEMATIC)
    assert dry_run(_still(robot, q, short), settings, robot).passed
    rep = dry_run(_still(robot, q, long), settings, robot)
    assert not rep.passed and rep.first.kind == "cell collision" and rep.first.where == "tool / table", rep.summary()
    assert rep.first.sample == 0
    # the cell file can give another shape: a thin box ending above the table passes, no tool body passes
    cell = tmp_path / "cell.yaml"
    cell.write_text(f"format: pbd-robot.cell\nversion: 1\ntool: {{shape: box, size_m: [0.02, 0.02, 0.1], "
                    f"xyz_m: [0, 0, 0.06]}}\n")
    assert load_cell(cell).tool.kind == "box"
    assert dry_run(_still(robot, q, long), DryRunSettings(cell=load_cell(cell), **KINEMATIC), robot).passed
    assert dry_run(_still(robot, q, long), DryRunSettings(cell=Cell(tool=ToolShape("none")), **KINEMATIC),
                   robot).passed
    cell.write_text("format: pbd-robot.cell\nversion: 1\ntool: {shape: sphere}\n")
    with pytest.raises(Exception, match="tool.shape must be cylinder or box"):
        load_cell(cell)


def test_the_tool_moves_the_collision_bound(robot):
    """Conservative advancement must count the tool: with it, joint 1's motion bound grows
    by at least the tool's length."""
    from pbd_robot.sim.arm import PyBulletArm
    with PyBulletArm(robot) as bare, PyBulletArm(robot.with_tcp(parse_tcp("0,0,0.3,0,0,0"))) as tooled:
        assert np.all(tooled.motion_bound_m >= bare.motion_bound_m)
        assert tooled.motion_bound_m[0] >= bare.motion_bound_m[0] + 0.25 - 0.1   # wrist links already reach out


def test_bench_cell_sweep_counts_plans_by_their_dry_run(robot):
    from pbd_robot.bench.trajectory import cell_sweep
    out = cell_sweep(robot, 3)
    assert out["near_table"] == 1 and out["failed"] == []
    assert out["passed"] + len(out["no_clear_configuration"]) + len(out["refused_other"]) == 3
    assert len(out["ratios"]) == out["passed"] and all(r > 0.9 for r in out["ratios"])


def test_stops_keep_the_limits_by_construction(robot):
    """The default demonstration (``teach --out d.jsonl`` on the defaults, kept in
    tests/data) moved 0.2 m lower, planned for the flange as the old default did: the
    motion restarting after a stop was 1-3 % over the jerk limit (joint 0 jerk 38.68 > 37.5
    at sample 2970) because the part after the stop started at the knot and not where the
    part before had come to rest. (Its wrist is then in the table: this judges the timing
    only; with the cell the planner refuses it, naming the wrist and the table.)"""
    from pbd_robot.demonstration import read_demo
    from pbd_robot.trajectory import check_limits
    from pathlib import Path
    demo = read_demo(Path(__file__).parent / "data" / "teach_default.jsonl").demo
    T_base_cam = load_handeye_default().T_base_cam.copy()
    T_base_cam[2, 3] -= 0.2
    tr = plan(PlanRequest(demo, robot, T_base_cam)).trajectory
    assert not check_limits(tr)
    with pytest.raises(PlanError, match="wrist_3_link penetrates .* into table"):
        plan(PlanRequest(demo, robot, T_base_cam, cell=Cell()))


def load_handeye_default():
    from pbd_robot.handeye_files import load_handeye
    from pbd_robot.resources import packaged_file
    return load_handeye(packaged_file("calib", "handeye.yaml"))

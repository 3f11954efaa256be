"""Kinematics: FK/IK round trips, limits, unreachable poses, path IK and its report."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest
import yaml

from pbd_robot.cli import main as cli_main
from pbd_robot.errors import InputError, UnreachableError
from pbd_robot.geometry import make_T, random_rotation, rotvec_from_matrix
from pbd_robot.kinematics import JointLimits, load_robot, shipped_robots
from pbd_robot.reachability import BRANCH_FLIP, JOINT_LIMIT, OUT_OF_REACH, SHOULDER_SINGULARITY, WRIST_SINGULARITY
from pbd_robot.ur_ik import ur_ik_branches
from pbd_robot.resources import packaged_file
from pbd_robot.testing import (beyond_reach_poses, demo_path, outside_limits_poses, pose_errors, random_joints,
                               reach_bound)


@pytest.fixture(scope="module")
def ur5e():
    return load_robot("ur5e")


def _nonsingular(robot, q, m=0.1):
    w, e, s = robot.singularity_measures(q)
    return w > m and e > m and s > 0.05


def test_round_trip_warm_and_cold(ur5e, rng):
    q_true = random_joints(ur5e, 300, rng)
    for q in q_true:
        T = ur5e.fk_tcp(q)
        for seed in (q + rng.normal(0, 0.05, 6), None):
            sol = ur5e.ik(T, seed)
            assert ur5e.limits.within(sol)
            dp, dr = pose_errors(ur5e.fk_tcp(sol), T)
            assert dp <= 1e-6 and dr <= 1e-6
            if seed is not None and _nonsingular(ur5e, q):
                # warm start from the true joints plus noise finds the true joints
                assert np.abs(sol - q).max() < 1e-6


@pytest.mark.parametrize("name", [n for n in shipped_robots() if n != "ur5e"])
def test_round_trip_every_robot(name, rng):
    robot = load_robot(name)
    for q in random_joints(robot, 60, rng):
        T = robot.fk_tcp(q)
        sol = robot.ik(T)
        dp, dr = pose_errors(robot.fk_tcp(sol), T)
        assert dp <= 1e-6 and dr <= 1e-6 and robot.limits.within(sol)


def test_closed_form_branches(ur5e, rng):
    """Up to 8 branches (elbow up/down comes in pairs), every one exact; the true joints among them."""
    counts = []
    for q in random_joints(ur5e, 80, rng):
        if not _nonsingular(ur5e, q):
            continue
        T = ur5e.fk(q)
        branches, why = ur_ik_branches(ur5e.dh, T)
        assert why == "" and len(branches) in (2, 4, 6, 8)
        counts.append(len(branches))
        for b in branches:
            assert pose_errors(ur5e.fk(np.array(b)), T)[0] < 1e-9
        # the true joints are one of them (modulo 2 pi)
        wrapped = [np.angle(np.exp(1j * (np.array(b) - q))) for b in branches]
        assert min(np.abs(w).max() for w in wrapped) < 1e-8
    assert counts.count(8) > len(counts) // 4


def test_noisy_targets_give_joints_near_truth(ur5e, rng):
    """A target perturbed by tracking-like noise (0.5 mm, 0.2 deg) is still solved exactly,
    and the solution moves from the true joints by no more than the Jacobian allows."""
    n_checked = 0
    for q in random_joints(ur5e, 200, rng):
        if not _nonsingular(ur5e, q, 0.3):
            continue
        T = ur5e.fk_tcp(q) @ make_T(random_rotation(rng, math.radians(0.2)), rng.normal(0, 0.5e-3 / math.sqrt(3), 3))
        sol = ur5e.ik(T, q)
        dp, dr = pose_errors(ur5e.fk_tcp(sol), T)
        assert dp <= 1e-6 and dr <= 1e-6
        sigma_min = np.linalg.svd(ur5e.jacobian(q), compute_uv=False)[-1]
        bound = 2.0 * (0.5e-3 * 3 + math.radians(0.2) * 3) / sigma_min   # generous first-order bound
        assert np.linalg.norm(sol - q) < bound
        n_checked += 1
    assert n_checked > 20


def test_numeric_solver_round_trip(ur5e, rng):
    for q in random_joints(ur5e, 40, rng):
        T = ur5e.fk_tcp(q)
        sol = ur5e.ik(T, q + rng.normal(0, 0.2, 6), method="numeric")
        dp, dr = pose_errors(ur5e.fk_tcp(sol), T)
        assert dp <= 1e-6 and dr <= 1e-6 and ur5e.limits.within(sol)


def test_limits_never_violated_with_reduced_limits(ur5e, rng):
    lim = ur5e.limits
    for trial in range(10):
        half = rng.uniform(0.6, 2.5, 6)
        centre = rng.uniform(-0.5, 0.5, 6)
        reduced = ur5e.with_limits(JointLimits(centre - half, centre + half, lim.qd_max, lim.qdd_max, lim.qddd_max))
        n_ok = n_lim = 0
        for q in random_joints(ur5e, 30, rng):
            try:
                sol = reduced.ik(ur5e.fk_tcp(q), q)
            except UnreachableError as e:
                assert e.reason == JOINT_LIMIT
                n_lim += 1
                continue
            assert reduced.limits.within(sol)
            assert pose_errors(reduced.fk_tcp(sol), ur5e.fk_tcp(q))[0] <= 1e-6
            n_ok += 1
        # poses of joints within the reduced limits are always found
        for q in rng.uniform(reduced.limits.q_min, reduced.limits.q_max, size=(10, 6)):
            sol = reduced.ik(reduced.fk_tcp(q), q)
            assert reduced.limits.within(sol)


def test_unreachable_poses_raise(ur5e, rng):
    far = beyond_reach_poses(ur5e, 150, rng)
    assert all(np.linalg.norm(T[:3, 3] - [0, 0, ur5e.dh.d[0]]) > reach_bound(ur5e) for T in far)
    for T in far:
        with pytest.raises(UnreachableError) as exc:
            ur5e.ik(T)
        assert exc.value.reason == OUT_OF_REACH
    reduced, poses = outside_limits_poses(ur5e, 150, rng)
    for T in poses:
        ur5e.ik(T)                      # reachable with the full limits ...
        with pytest.raises(UnreachableError, match=r"joint 1 needs -?\d+\.\d\d rad, limit -?0\.79 rad") as exc:
            reduced.ik(T)               # ... but not with the base joint in [-pi/4, pi/4]
        assert exc.value.reason == JOINT_LIMIT
    # the numeric solver does not claim them either
    for T in far[:10]:
        with pytest.raises(UnreachableError) as exc:
            ur5e.ik(T, method="numeric")
        assert exc.value.reason == OUT_OF_REACH
    for T in poses[:10]:
        with pytest.raises(UnreachableError):
            reduced.ik(T, method="numeric")


def test_tcp_offset(ur5e, rng):
    T_flange_tcp = make_T(random_rotation(rng), [0.01, -0.02, 0.15])
    tool = ur5e.with_tcp(T_flange_tcp)
    assert tool.limits is ur5e.limits
    np.testing.assert_array_equal(ur5e.T_flange_tcp, np.eye(4))
    for q in random_joints(ur5e, 30, rng):
        np.testing.assert_allclose(tool.fk_tcp(q), ur5e.fk(q) @ T_flange_tcp, atol=1e-12)
        T = tool.fk_tcp(q)
        sol = tool.ik(T, q + 0.01)
        assert pose_errors(tool.fk_tcp(sol), T)[0] <= 1e-6
        # Jacobian of the TCP: finite differences of fk_tcp
        J = tool.jacobian(q)
        dq = rng.normal(0, 1e-6, 6)
        dT = tool.fk_tcp(q + dq)
        np.testing.assert_allclose(dT[:3, 3] - T[:3, 3], J[:3] @ dq, atol=1e-10)
        np.testing.assert_allclose(rotvec_from_matrix(dT[:3, :3] @ T[:3, :3].T), J[3:] @ dq, atol=1e-10)


@pytest.mark.parametrize("name", ["ur5e", "ur10", "ur3e"])
def test_batched_fk_is_fk_of_every_row(name, rng):
    """fk_tcp_many (numpy, one pass for all rows) against Pinocchio's fk_tcp row by row,
    with a tilted TCP, over the whole joint range."""
    robot = load_robot(name).with_tcp(make_T(random_rotation(rng), [0.02, -0.01, 0.14]))
    Q = rng.uniform(robot.limits.q_min, robot.limits.q_max, (200, 6))
    T = robot.fk_tcp_many(Q)
    assert T.shape == (200, 4, 4)
    for q, T_row in zip(Q, T):
        np.testing.assert_allclose(T_row, robot.fk_tcp(q), atol=1e-12)
    assert robot.fk_tcp_many(np.zeros((0, 6))).shape == (0, 4, 4)
    with pytest.raises(InputError, match="Mx6"):
        robot.fk_tcp_many(Q[:, :5])
    with pytest.raises(InputError, match="finite"):
        robot.fk_tcp_many(np.full((2, 6), np.nan))


def test_singularity_measures_track_jacobian_rank(ur5e, rng):
    def sigma_min(q):
        return np.linalg.svd(ur5e.jacobian(q), compute_uv=False)[-1]

    q = np.array([0.3, -1.2, 1.5, -1.0, 0.0, 0.2])            # wrist: q5 = 0
    assert ur5e.singularity_measures(q)[0] < 1e-12 and sigma_min(q) < 1e-9
    q = np.array([0.3, -1.2, 0.0, -1.0, 1.0, 0.2])            # elbow stretched
    assert ur5e.singularity_measures(q)[1] < 1e-12 and sigma_min(q) < 1e-9
    # shoulder: put the wrist centre at distance d4 from the base axis
    d4, d6 = ur5e.dh.d[3], ur5e.dh.d[5]
    R = random_rotation(rng)
    p5 = np.array([d4 * math.cos(0.7), d4 * math.sin(0.7), 0.4])
    T = make_T(R, p5 + d6 * R[:, 2])
    q = ur5e.ik(T)
    assert ur5e.singularity_measures(q)[2] < 1e-4 and sigma_min(q) < 1e-4
    # far from all three, the Jacobian is well conditioned
    q = np.array([0.0, -1.5, 1.6, -1.6, -1.57, 0.0])
    assert min(ur5e.singularity_measures(q)) > 0.3 and sigma_min(q) > 0.05


def test_smooth_path_single_branch(ur5e, rng):
    Ts, q_true = demo_path(ur5e, 600, rng)
    path = ur5e.ik_path(Ts, q_start=q_true[0] + 0.01)
    rep = path.report
    assert rep.ok and rep.count(BRANCH_FLIP) == 0 and rep.reachable.all()
    assert np.abs(path.q - q_true).max() < 0.02        # tracking noise 0.1 mm / 1 mrad
    assert "600 samples: 600 reachable" in rep.summary() and "OK" in rep.summary()
    assert np.all(rep.joint_margin > 0) and np.all(rep.manipulability > 1e-3)
    # started on another branch (elbow down: same poses), the path stays on that branch
    other = ur5e.ik(Ts[0], q_true[0] * np.array([1, 1, -1, 1, 1, 1]) + np.array([0, 0.7, 0, 0, 0, 0]))
    path2 = ur5e.ik_path(Ts, q_start=other)
    assert path2.report.count(BRANCH_FLIP) == 0
    assert np.all(np.sign(path2.q[:, 2]) == np.sign(other[2])) and np.sign(other[2]) != np.sign(q_true[0, 2])


def test_branch_flip_through_wrist(ur5e):
    """Sweeping wrist 2 through zero with the tool turned 0.1 deg out of that plane forces
    wrist 1 and wrist 3 to spin half a turn within a few samples: a branch flip."""
    q0 = np.array([0.3, -1.2, 1.5, -1.0, 0.0, 0.2])
    ts = np.linspace(-0.5, 0.5, 1001)
    tilt = make_T(_rx(0.002), [0, 0, 0])
    Ts = []
    for t in ts:
        q = q0.copy()
        q[4] = t
        Ts.append(ur5e.fk_tcp(q) @ tilt)
    path = ur5e.ik_path(np.array(Ts), q_start=np.r_[q0[:4], -0.5, q0[5]], max_joint_step=0.3)
    rep = path.report
    flips = [i for i, f in enumerate(rep.flags) if BRANCH_FLIP in f]
    assert flips and all(abs(ts[i]) < 0.02 for i in flips)
    assert all(WRIST_SINGULARITY in rep.flags[i] for i in flips)
    assert not rep.ok and rep.reachable.all()
    text = rep.summary()
    first = text.splitlines()[2]
    assert first.startswith(f"sample {flips[0]}: ") and "branch flip: joint " in first and "jumps" in first
    # the same sweep with the tilt about the wrist-2 axis crosses the singularity smoothly: no flip
    Ts2 = [ur5e.fk_tcp(np.r_[q0[:4], t, q0[5]]) for t in ts]
    rep2 = ur5e.ik_path(np.array(Ts2), q_start=np.r_[q0[:4], -0.5, q0[5]]).report
    assert rep2.count(BRANCH_FLIP) == 0 and rep2.count(WRIST_SINGULARITY) > 0


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def test_report_names_sample_and_joint(ur5e, rng):
    reduced, bad_poses = outside_limits_poses(ur5e, 1, rng)
    q = np.array([0.2, -1.5, 1.6, -1.6, -1.57, 0.0])
    Ts = np.array([reduced.fk_tcp(q + 0.001 * i) for i in range(30)])
    Ts[17] = bad_poses[0]
    Ts[23, :3, 3] = [3.0, 0.0, 0.5]                     # 3 m away: out of reach
    path = reduced.ik_path(Ts, q_start=q)
    rep = path.report
    assert not rep.ok and list(np.flatnonzero(~rep.reachable)) == [17, 23]
    assert np.isnan(path.q[17]).all() and not np.isnan(path.q[18]).any()
    text = rep.summary()
    assert any(line.startswith("sample 17: joint limit: joint 1 needs ") and line.endswith("limit 0.79 rad")
               or (line.startswith("sample 17: joint limit: joint 1 needs ") and "limit -0.79 rad" in line)
               for line in text.splitlines())
    assert any(line.startswith("sample 23: out of reach: ") for line in text.splitlines())
    assert "2 unreachable" in text.splitlines()[0]
    # samples after the gap continue from the last solution: no flip
    assert rep.count(BRANCH_FLIP) == 0


def test_shoulder_singularity_flag(ur5e, rng):
    d4, d6 = ur5e.dh.d[3], ur5e.dh.d[5]
    R = _rx(math.pi)                                  # tool pointing down
    Ts = []
    for x in np.linspace(0.1, 0.0, 11):
        # wrist centre at sqrt(d4^2 + x^2) from the base axis: shoulder measure x [m]
        r = math.hypot(d4, x)
        p5 = np.array([r * math.cos(0.4), r * math.sin(0.4), 0.3])
        Ts.append(make_T(R, p5 + d6 * R[:, 2]))
    rep = ur5e.ik_path(np.array(Ts), q_start=ur5e.ik(Ts[0])).report
    assert SHOULDER_SINGULARITY in rep.flags[-1] and SHOULDER_SINGULARITY not in rep.flags[0]
    assert rep.worst()["shoulder_m"][1] == 10


def test_bad_input(ur5e):
    with pytest.raises(InputError, match="q must be 6 finite joint angles"):
        ur5e.fk(np.zeros(5))
    with pytest.raises(InputError, match="q_seed must be 6"):
        ur5e.ik(np.eye(4), np.array([0, 0, np.nan, 0, 0, 0]))
    T = np.eye(4)
    T[0, 0] = 2
    with pytest.raises(InputError, match="rigid 4x4"):
        ur5e.ik(T)
    Ts = np.tile(ur5e.fk(np.ones(6)), (5, 1, 1))
    Ts[3, :3, :3] *= 1.01
    with pytest.raises(InputError, match="sample 3 is not a rigid"):
        ur5e.ik_path(Ts, np.ones(6))
    with pytest.raises(InputError, match="shape Nx4x4"):
        ur5e.ik_path(np.eye(4), np.ones(6))
    with pytest.raises(InputError, match="T_flange_tcp must be a rigid"):
        ur5e.with_tcp(np.ones((4, 4)))


def test_urdf_path_and_numeric_only_model(tmp_path, rng):
    """A URDF + YAML without a DH table loads and is solved numerically."""
    shutil.copy(packaged_file("robots", "ur5e.urdf"), tmp_path / "arm.urdf")
    doc = yaml.safe_load(packaged_file("robots", "ur5e.yaml").read_text())
    doc.pop("dh")
    doc["urdf"] = "arm.urdf"
    (tmp_path / "arm.yaml").write_text(yaml.safe_dump(doc))
    robot = load_robot(tmp_path / "arm.urdf")
    assert robot.dh is None
    for q in random_joints(robot, 15, rng):
        T = robot.fk_tcp(q)
        sol = robot.ik(T, q + rng.normal(0, 0.1, 6))
        assert pose_errors(robot.fk_tcp(sol), T)[0] <= 1e-6 and robot.limits.within(sol)
    far = make_T(np.eye(3), [2.5, 0, 0.3])
    with pytest.raises(UnreachableError) as exc:
        robot.ik(far)
    assert exc.value.reason == OUT_OF_REACH


def test_cli(capsys, ur5e):
    q = [0.2, -1.4, 1.5, -1.7, -1.57, 0.3]
    assert cli_main(["kinematics", "fk", "ur5e", *map(str, q)]) == 0
    pose = capsys.readouterr().out.split()
    assert cli_main(["kinematics", "ik", "ur5e", *pose, "--seed-rad", *map(str, q)]) == 0
    sol = np.array(capsys.readouterr().out.split(), dtype=float)
    assert np.abs(sol - q).max() < 1e-5            # 6 printed decimals
    assert cli_main(["kinematics", "ik", "ur5e", "3", "0", "0", "0", "0", "0"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "out of reach" in err and "Traceback" not in err
    assert cli_main(["kinematics", "show", "ur10e"]) == 0
    assert "elbow_joint" in capsys.readouterr().out


def test_calibrated_urdf_with_nominal_dh(tmp_path, rng):
    """A URDF that deviates from its DH table by calibration-sized amounts (0.5 mm, 1 mrad)
    is still solved to tolerance: the closed form seeds, Pinocchio on the URDF polishes."""
    text = packaged_file("robots", "ur5e.urdf").read_text()
    for old, new in (('<origin xyz="-0.425 0.0 0.0" rpy="0.0 0.0 0.0"/>', '<origin xyz="-0.4255 0.0003 0.0" rpy="0.0 0.0 0.001"/>'),
                     ('<origin xyz="0.0 0.0 0.1333" rpy="1.570796326794897 0.0 0.0"/>', '<origin xyz="0.0002 0.0 0.1338" rpy="1.5718 0.001 0.0"/>')):
        assert old in text
        text = text.replace(old, new)
    (tmp_path / "cal.urdf").write_text(text)
    doc = yaml.safe_load(packaged_file("robots", "ur5e.yaml").read_text())
    doc["urdf"] = "cal.urdf"
    (tmp_path / "cal.yaml").write_text(yaml.safe_dump(doc))
    robot = load_robot(tmp_path / "cal.yaml")
    nominal = load_robot("ur5e")
    n_far = 0
    for q in random_joints(robot, 100, rng):
        T = robot.fk_tcp(q)
        n_far += pose_errors(nominal.fk_tcp(q), T)[0] > 3e-4
        for seed in (q + rng.normal(0, 0.05, 6), None):
            sol = robot.ik(T, seed)
            dp, dr = pose_errors(robot.fk_tcp(sol), T)
            assert dp <= 1e-6 and dr <= 1e-6 and robot.limits.within(sol)
    assert n_far > 50          # the deviation is real

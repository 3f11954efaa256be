import json
import re

import numpy as np
import pytest
import yaml

from pbd_robot.cli import main
from pbd_robot.demonstration import save_demo
from pbd_robot.errors import InputError
from pbd_robot.export import (UR_JOINT_NAMES, export_trajectory, load_trajectory, read_csv, save_trajectory,
                              trajectory_ros_yaml, trajectory_urscript)
from pbd_robot.geometry import transform_points
from pbd_robot.handeye import calibrate_touch_points
from pbd_robot.handeye_files import save_handeye
from pbd_robot.kinematics import load_robot
from pbd_robot.testing import synthetic_demo
from pbd_robot.trajectory import PlanRequest, plan


@pytest.fixture(scope="module")
def robot():
    return load_robot("ur5e")


@pytest.fixture(scope="module")
def planned(robot):
    sw = synthetic_demo(np.random.default_rng(21), "waypoints", n_waypoints=4)
    sc = synthetic_demo(np.random.default_rng(22), "continuous", n_samples=400)
    return {"waypoints": plan(PlanRequest(sw.demo, robot, sw.T_base_cam, mode="waypoints", segment="linear")).trajectory,
            "continuous": plan(PlanRequest(sc.demo, robot, sc.T_base_cam)).trajectory}


@pytest.mark.parametrize("mode", ["waypoints", "continuous"])
def test_json_round_trip_is_exact(tmp_path, planned, mode):
    tr = planned[mode]
    back = load_trajectory(save_trajectory(tr, tmp_path / "t.json"))
    for name in ("t", "q", "qd", "qdd", "T_base_tcp", "knots"):
        np.testing.assert_array_equal(getattr(back, name), getattr(tr, name))
    for name in ("q_min", "q_max", "qd_max", "qdd_max", "qddd_max"):
        np.testing.assert_array_equal(getattr(back.limits, name), getattr(tr.limits, name))
    assert back.limits.tcp_speed_max == tr.limits.tcp_speed_max
    assert (back.robot, back.period_s, back.speed, back.mode, back.segments, back.demo_hash) == \
           (tr.robot, tr.period_s, tr.speed, tr.mode, tr.segments, tr.demo_hash)
    assert back.trajectory_hash == tr.trajectory_hash


def test_load_trajectory_names_what_is_wrong(tmp_path, planned):
    path = save_trajectory(planned["waypoints"], tmp_path / "t.json")
    good = json.loads(path.read_text())

    def broken(change, match):
        doc = json.loads(json.dumps(good))
        change(doc)
        p = tmp_path / "bad.json"
        p.write_text(json.dumps(doc))
        with pytest.raises(InputError, match=match):
            load_trajectory(p)

    broken(lambda d: d.update(format="other"), "format must be 'pbd-robot.trajectory'")
    broken(lambda d: d.update(version=7), "version 7")
    broken(lambda d: d.pop("qd"), "missing field 'qd'")
    broken(lambda d: d["q"][3].pop(), r"q must (have|be numbers of) shape \d+x6")
    broken(lambda d: d["limits"].pop("qddd_max_rad_s3"), "qddd_max_rad_s3")
    broken(lambda d: d.update(mode="fast"), "mode must be")
    broken(lambda d: d["q"][10].__setitem__(2, d["q"][10][2] + 0.1), "trajectory_hash does not match")
    broken(lambda d: d.update(knots=[0, 5, 3]), "knots")


@pytest.mark.parametrize("mode", ["waypoints", "continuous"])
def test_csv_round_trip(tmp_path, planned, mode):
    tr = planned[mode]
    path = export_trajectory(tr, "csv", tmp_path / "t.csv")
    assert path.read_text().splitlines()[0] == "t,q0,q1,q2,q3,q4,q5"
    t, q = read_csv(path)
    np.testing.assert_array_equal(t, tr.t)
    np.testing.assert_array_equal(q, tr.q)
    (tmp_path / "bad.csv").write_text("t,q0\n0,1\n")
    with pytest.raises(InputError, match="header"):
        read_csv(tmp_path / "bad.csv")


def _numbers(line):
    return np.array([float(x) for x in re.findall(r"\[([^\]]*)\]", line)[0].split(",")])


@pytest.mark.parametrize("mode", ["waypoints", "continuous"])
def test_urscript_is_what_was_rehearsed(planned, mode):
    """Every sample a servoj at the period (waypoint trajectories too: a movej between the
    waypoints would not follow the rehearsed joint moves), the last held for the lookahead
    time; the approach movej at replay's approach speed."""
    from pbd_robot.robot.approach import APPROACH_ACCELERATION_RAD_S2, APPROACH_SPEED_RAD_S
    tr = planned[mode]
    lines = [l.strip() for l in trajectory_urscript(tr).splitlines()]
    assert lines[0] == "def pbd_program():" and lines[-2] == "end" and lines[-1] == "pbd_program()"
    moves = [l for l in lines if l.startswith(("movej(", "movel("))]
    assert len(moves) == 1 and moves[0].startswith("movej(")
    np.testing.assert_allclose(_numbers(moves[0]), tr.q[0], atol=1e-6)
    v = float(re.search(r"v=([0-9.]+)", moves[0]).group(1))
    a = float(re.search(r"a=([0-9.]+)", moves[0]).group(1))
    assert v <= APPROACH_SPEED_RAD_S and a <= APPROACH_ACCELERATION_RAD_S2 and v < tr.limits.qd_max.min()
    servo = [l for l in lines if l.startswith("servoj(")]
    assert len(servo) == len(tr) - 1 + 1           # the samples after the first, and the held last one
    assert all(f"t={tr.period_s:g}," in l for l in servo)
    np.testing.assert_allclose(np.array([_numbers(l) for l in servo[:-1]]), tr.q[1:], atol=1e-6)
    np.testing.assert_allclose(_numbers(servo[-1]), tr.q[-1], atol=1e-6)
    assert "while i < 25:" in lines and lines[-3] == "stopj(2.0)"
    with pytest.raises(InputError):
        trajectory_urscript(tr, servo_gain=5)


def test_gated_exports_refuse_an_unchecked_trajectory(tmp_path, planned, robot):
    """URScript and ROS only for the trajectory whose dry run passed (its hash), else refused
    and nothing written; --unchecked writes it with a warning on top."""
    from pbd_robot.dryrun import DryRunSettings, dry_run
    from pbd_robot.errors import DryRunFailed
    from pbd_robot.testing import waypoint_trajectory
    from pbd_robot.robot.retime import slow_down
    tr = waypoint_trajectory(robot, 0.3, seed=1)
    ok = dry_run(tr, DryRunSettings(tracking=False), robot)
    assert ok.passed
    other = dry_run(slow_down(robot, tr, 0.8), DryRunSettings(tracking=False), robot)
    failed = dry_run(tr, DryRunSettings(tracking=False, tcp_speed_max_m_s=1e-3), robot)
    assert not failed.passed
    for fmt in ("urscript", "ros"):
        out = tmp_path / f"t.{fmt}"
        for approval, why in ((None, "no dry run"), (other, "another trajectory"), (failed, "dry run failed")):
            with pytest.raises(DryRunFailed, match=f"refusing to export .* as {fmt}: .*{why}"):
                export_trajectory(tr, fmt, out, approval=approval)
            assert not out.exists()
        export_trajectory(tr, fmt, out, approval=ok)
        assert "WARNING" not in out.read_text()
        export_trajectory(tr, fmt, out, approval=failed, unchecked=True)
        first = out.read_text().splitlines()[0]
        assert first.startswith("# WARNING: NOT REHEARSED") and "dry run failed" in first
    # CSV and JSON move nothing: no dry run needed
    export_trajectory(tr, "csv", tmp_path / "t.csv")


def test_ros_joint_trajectory_yaml(planned):
    tr = planned["continuous"]
    doc = yaml.load(trajectory_ros_yaml(tr), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    assert doc["joint_names"] == list(UR_JOINT_NAMES)
    pts = doc["points"]
    assert len(pts) == len(tr)
    np.testing.assert_array_equal(np.array([p["positions"] for p in pts]), tr.q)
    np.testing.assert_array_equal(np.array([p["velocities"] for p in pts]), tr.qd)
    t = np.array([p["time_from_start"]["sec"] + 1e-9 * p["time_from_start"]["nanosec"] for p in pts])
    np.testing.assert_allclose(t, tr.t, atol=1e-9)


def test_cli_plan_and_export(tmp_path, robot, capsys):
    sd = synthetic_demo(np.random.default_rng(23), "waypoints", n_waypoints=3)
    demo = save_demo(sd.demo, tmp_path / "demo.jsonl")
    # a hand-eye file from touch points (exact, no noise)
    rng = np.random.default_rng(0)
    P_base = rng.uniform([0.3, -0.2, 0.1], [0.6, 0.2, 0.4], (8, 3))
    P_cam = transform_points(np.linalg.inv(sd.T_base_cam), P_base)
    he = save_handeye(calibrate_touch_points(P_base, P_cam), tmp_path / "handeye.yaml")
    out = tmp_path / "traj.json"
    # a touch-point calibration does not know the robot's tool: the TCP must be given
    assert main(["plan", str(demo), "--handeye", str(he), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--tcp x,y,z,rx,ry,rz" in err and "not made with the teaching tool" in err
    assert not out.exists()
    code = main(["plan", str(demo), "--robot", "ur5e", "--handeye", str(he), "--mode", "waypoints",
                 "--speed", "0.5", "--tcp", "0,0,0,0,0,0", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "reachability of the waypoints:" in text and "peak joint speed" in text and "waypoints reached" in text
    tr = load_trajectory(out)
    assert tr.mode == "waypoints" and tr.speed == 0.5
    for fmt, name in (("csv", "t.csv"), ("json", "t2.json")):
        assert main(["export", str(out), "--format", fmt, "--out", str(tmp_path / name)]) == 0
        assert (tmp_path / name).stat().st_size > 0
    # URScript and ROS: refused before the dry run, marked with --unchecked, plain after it
    for fmt, name in (("urscript", "t.script"), ("ros", "t.yaml")):
        capsys.readouterr()
        assert main(["export", str(out), "--format", fmt, "--out", str(tmp_path / name)]) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "refusing to export" in err and "no dry run" in err
        assert not (tmp_path / name).exists()
        assert main(["export", str(out), "--format", fmt, "--out", str(tmp_path / name), "--unchecked"]) == 0
        assert (tmp_path / name).read_text().startswith("# WARNING: NOT REHEARSED")
        assert "WARNING" in capsys.readouterr().out
    assert main(["dry-run", str(out)]) == 0
    for fmt, name in (("urscript", "t.script"), ("ros", "t.yaml")):
        assert main(["export", str(out), "--format", fmt, "--out", str(tmp_path / name)]) == 0
        assert "WARNING" not in (tmp_path / name).read_text()
    assert load_trajectory(tmp_path / "t2.json").trajectory_hash == tr.trajectory_hash
    # errors: one line, non-zero exit
    capsys.readouterr()
    assert main(["plan", str(demo), "--robot", "ur5e", "--handeye", str(he), "--speed", "2", "--tcp", "0,0,0,0,0,0",
                 "--out", str(tmp_path / "x.json")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "speed" in err
    far = sd.T_base_cam.copy()
    far[0, 3] += 3.0          # cameras calibrated 3 m off: the demonstration is out of reach
    bad = tmp_path / "far.yaml"
    save_handeye(calibrate_touch_points(P_base + [3.0, 0, 0], P_cam), bad)
    assert main(["plan", str(demo), "--handeye", str(bad), "--tcp", "0,0,0,0,0,0", "--out", str(tmp_path / "y.json")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "reach" in err

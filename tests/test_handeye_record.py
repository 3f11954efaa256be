"""Recording the camera-to-robot calibration's samples and touch points with the robot:
the generated tour on the simulated arm filmed by the synthetic rig, end to end through
the CLI (the recorded samples recover the true T_base_cam); a tour that would collide is
refused before anything moves; a fault mid-tour stops it and keeps the samples; jogged
samples and touch points recover the truth; the file headers are checked."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pbd_robot.cli import main
from pbd_robot.errors import DryRunFailed, InputError
from pbd_robot.geometry import inv_T, make_T, pose_error
from pbd_robot.handeye import calibrate_robot_held, calibrate_touch_points
from pbd_robot.handeye_files import load_handeye, load_pose_pairs, load_touch_points
from pbd_robot.handeye_record import RecordSettings, ToolMeasurement, record_jogged, record_touch, record_tour
from pbd_robot.handeye_tour import TourSettings, plan_tour
from pbd_robot.kinematics import load_robot
from pbd_robot.robot.sim import SimFaults, SimRobot
from pbd_robot.sim.arm import Box, Cell
from pbd_robot.sim.calibration_view import (SimulatedJogger, SimulatedToucher, start_joints, tool_on_arm,
                                            touch_points, touch_start_joints, true_flange_tool)
from pbd_robot.sim.operator import SyntheticCell

T_BASE_CAM = SyntheticCell().T_base_cam


def errors_mm_deg(T, T_true):
    dt, dr = pose_error(T, T_true)
    return dt * 1e3, math.degrees(dr)


@pytest.fixture(scope="module")
def flange():
    return load_robot("ur5e").with_tcp(np.eye(4))


class TruthCamera:
    """Stands in for ToolCamera where the tracker is not under test: the true tool pose of
    the moment with tracker-like noise (0.25 mm, 0.15 deg per axis), or no pose when the
    tool is out of view, as ToolCamera.measure reports them."""

    def __init__(self, pose_now, seed=0, settings=RecordSettings(frames=1, settle_s=0.05)):
        self.pose_now, self.settings = pose_now, settings
        self.rng = np.random.default_rng(seed)
        self.calls = 0

    def measure(self):
        self.calls += 1
        T = self.pose_now()
        if T is None:
            return ToolMeasurement(None, 0, reason="the tool was tracked in 0 of 1 frame pairs")
        dR = Rotation.from_rotvec(self.rng.normal(0, math.radians(0.15), 3)).as_matrix()
        T = make_T(T[:3, :3] @ dR, T[:3, 3] + self.rng.normal(0, 0.25e-3, 3))
        return ToolMeasurement(T, 1, 5, 1e-4, 0.2, 0.0, 0.0)


def test_recorded_on_the_simulated_arm_the_samples_recover_T_base_cam(tmp_path, capsys):
    """calibrate handeye --record --robot sim (synthetic rig, tracker, simulated arm), then
    calibrate handeye --samples: T_base_cam within the robot-held bounds of test_handeye
    (2.5 mm / 0.2 deg; the README's bench median is 0.88 mm)."""
    samples, out = tmp_path / "samples.jsonl", tmp_path / "handeye.yaml"
    assert main(["calibrate", "handeye", "--record", "--robot", "sim", "--out", str(samples), "--poses", "12",
                 "--frames", "1", "--speed-rad-s", "1.0", "--settle-s", "0"]) == 0
    text = capsys.readouterr().out
    assert "12 poses around" in text and "largest joint motion of one move" in text and "PASSED" in text
    lines = samples.read_text().splitlines()
    header = json.loads(lines[0])
    assert header["format"] == "pbd-robot.handeye-samples" and header["robot"] == "sim" and header["mode"] == "generated"
    assert header["source_kind"] == "synthetic"
    assert len(header["stereo"]["sha256"]) == 64 and header["tool"]["file"].endswith("tool.yaml")
    assert len(lines) == 13 and all(json.loads(l)["frames"] == 1 for l in lines[1:])
    assert main(["calibrate", "handeye", "--samples", str(samples), "--out", str(out)]) == 0
    he = load_handeye(out)
    assert he.method == "robot-held-tool" and he.source_kind == "synthetic"     # kept: a UR refuses it
    e_mm, e_deg = errors_mm_deg(he.T_base_cam, T_BASE_CAM)
    assert e_mm < 2.5 and e_deg < 0.2, f"{e_mm:.2f} mm {e_deg:.3f} deg"
    x_mm, x_deg = errors_mm_deg(he.T_flange_tool, true_flange_tool())
    assert x_mm < 1.0 and x_deg < 0.3, f"T_flange_tool {x_mm:.2f} mm {x_deg:.3f} deg"


def test_a_tour_that_would_hit_a_box_is_refused_before_anything_moves(flange, tmp_path):
    q0 = start_joints(flange)
    free = plan_tour(flange, q0, TourSettings(poses=12))
    assert free.rehearsal.passed and free.rehearsal.trajectory_hash
    tips = free.center_m + free.tip_offsets_m
    # a fixture where the arm's wrist would be at the pose farthest from the start: the dry run of the arm finds it
    far = int(np.argmax(np.linalg.norm(free.T_base_flange[:, :3, 3] - flange.fk(q0)[:3, 3], axis=1)))
    wrist = Box("fixture", make_T(np.eye(3), free.T_base_flange[far][:3, 3]), np.array([0.03, 0.03, 0.03]))
    with pytest.raises(DryRunFailed, match=r"on the move to pose \d+: .*fixture.*nothing moved") as err:
        plan_tour(flange, q0, TourSettings(poses=12), cell=Cell(boxes=(wrist,)))
    assert int(str(err.value).split("on the move to pose ")[1].split(":")[0]) <= far
    # one where only the tool it carries would touch it (at the tip of pose 5)
    at_tip = Box("fixture", make_T(np.eye(3), tips[5]), np.array([0.02, 0.02, 0.02]))
    with pytest.raises(DryRunFailed, match=r"(at the start pose|on the move to pose \d+): the teaching tool on the flange (tip|marker [1-5]|"
                                           r"pointer) comes within -?[0-9.]+ mm of box 'fixture'.*nothing moved"):
        plan_tour(flange, q0, TourSettings(poses=12), cell=Cell(boxes=(at_tip,)))
    # and a table raised to just below the lowest tip: the tip (the tool's lowest point when it
    # points down) would touch it
    low = float(tips[:, 2].min())
    with pytest.raises(DryRunFailed, match=r"tool on the flange tip comes within .* of the table"):
        plan_tour(flange, q0, TourSettings(poses=12), cell=Cell(table_z_m=low - 0.002, clearance_m=0.005))
    with SimRobot(flange, q0=q0) as robot:      # record_tour refuses an arm that is not at the tour's start
        robot.move_joint(free.q[0], 1.0, 0.5)
        with pytest.raises(InputError, match="moved since the tour was planned"):
            record_tour(robot, free, TruthCamera(lambda: None), tmp_path / "s.jsonl", {})
    assert not (tmp_path / "s.jsonl").exists()


def test_a_fault_mid_tour_stops_the_arm_and_keeps_the_samples(flange, tmp_path):
    q0 = start_joints(flange)
    tour = plan_tour(flange, q0, TourSettings(poses=12, speed_rad_s=1.0))
    path = tmp_path / "s.jsonl"
    with SimRobot(flange, q0=q0, faults=SimFaults(protective_stop_at_s=8.0)) as robot:
        camera = TruthCamera(tool_on_arm(robot, flange, T_BASE_CAM, true_flange_tool()))
        result = record_tour(robot, tour, camera, path, {"robot": "sim"})
        q_stop = robot.joint_positions()
        robot.idle(0.5)
        assert np.abs(robot.joint_positions() - q_stop).max() < 1e-4      # it stays stopped
    assert "protective stop" in result.stopped
    assert 0 < result.samples < 12
    A, B, labels = load_pose_pairs(path)
    assert len(A) == result.samples and labels[0].endswith("line 2")


def test_jogged_samples_recover_T_base_cam(flange, tmp_path):
    q0 = start_joints(flange)
    tour = plan_tour(flange, q0, TourSettings(poses=12))
    path = tmp_path / "jogged.jsonl"
    with SimRobot(flange, q0=q0) as robot:
        camera = TruthCamera(tool_on_arm(robot, flange, T_BASE_CAM, true_flange_tool()), seed=4)
        said = []
        result = record_jogged(robot, camera, path, {"robot": "sim"}, SimulatedJogger(robot, flange, tour.T_base_flange),
                               on_message=said.append)
    assert result.samples == 12 and not result.stopped
    assert said[0].startswith("sample 1:") and "so far the flange turned 0 deg" in said[0]
    assert f"turned {math.degrees(tour.rotation_range_rad):.0f} deg" in said[-1]     # the operator sees the spread grow
    A, B, labels = load_pose_pairs(path)
    assert np.abs(A - tour.T_base_flange).max() < 1e-4       # the flange where the arm was jogged to
    res = calibrate_robot_held(A, B, labels=labels)
    e_mm, e_deg = errors_mm_deg(res.T_base_cam, T_BASE_CAM)
    assert e_mm < 2.5 and e_deg < 0.2, f"{e_mm:.2f} mm {e_deg:.3f} deg"


def test_jogged_sample_is_refused_while_the_arm_moves(flange, tmp_path):
    import time

    class Drifting:
        """An arm still being jogged: its joints creep at 0.02 rad/s (wall clock)."""
        model = flange

        def __init__(self):
            self.t0, self.q0 = time.monotonic(), start_joints(flange)

        def joint_positions(self):
            return self.q0 + 0.02 * (time.monotonic() - self.t0)

        def state(self):
            from pbd_robot.robot import RobotState
            return RobotState.OK

        def fault(self):
            return ""

    presses = iter([True, False])
    camera = TruthCamera(lambda: None, settings=RecordSettings(frames=1, settle_s=0.05, still_timeout_s=0.2))
    result = record_jogged(Drifting(), camera, tmp_path / "j.jsonl", {}, lambda k: next(presses))
    assert result.samples == 0 and result.skipped[0][1] == "the arm was still moving"
    assert camera.calls == 0
    assert len((tmp_path / "j.jsonl").read_text().splitlines()) == 1       # the header only


def test_touch_points_recover_T_base_cam(tmp_path):
    model = load_robot("ur5e").with_tcp(make_T(np.eye(3), [0.0, 0.0, 0.15]))
    path = tmp_path / "points.jsonl"
    with SimRobot(model, q0=touch_start_joints(model)) as robot:
        toucher = SimulatedToucher(robot, model, touch_points())
        result = record_touch(robot, TruthCamera(toucher.hand_pose, seed=2), path, {"robot": "sim"}, toucher)
    assert result.samples == 8 and not result.stopped, result.summary()
    P_base, P_cam, labels = load_touch_points(path)
    assert np.abs(P_base - touch_points()).max() < 1e-4       # the TCP was on the points
    res = calibrate_touch_points(P_base, P_cam, labels=labels)
    e_mm, e_deg = errors_mm_deg(res.T_base_cam, T_BASE_CAM)
    assert e_mm < 4.0 and e_deg < 0.3, f"{e_mm:.2f} mm {e_deg:.3f} deg"


def test_a_header_of_another_kind_is_refused(tmp_path):
    p = tmp_path / "points.jsonl"
    p.write_text(json.dumps({"format": "pbd-robot.handeye-samples", "version": 1}) + "\n"
                 + json.dumps({"p_base": [0, 0, 0], "p_cam": [0, 0, 1]}) + "\n")
    with pytest.raises(InputError, match=r"line 1: the header names format 'pbd-robot.handeye-samples'"):
        load_touch_points(p)
    p.write_text(json.dumps({"format": "pbd-robot.touch-points", "version": 1}) + "\n"
                 + json.dumps({"p_base": [0, 0, 0], "p_cam": [0, 0, 1]}) + "\n")
    P_base, P_cam, labels = load_touch_points(p)
    assert len(P_base) == 1 and labels == [f"{p} line 2"]


def test_record_options_are_checked(tmp_path, capsys):
    assert main(["calibrate", "handeye", "--record", "--out", str(tmp_path / "s.jsonl")]) == 1
    assert "--record needs --robot sim or --robot ur://HOST" in capsys.readouterr().err
    assert main(["calibrate", "handeye", "--record", "--robot", "sim", "--source", "cameras", "0,1",
                 "--out", str(tmp_path / "s.jsonl")]) == 1
    assert "needs --source sim" in capsys.readouterr().err
    # the synthetic rig with a real arm would record a calibration of the synthetic cell: refused
    assert main(["calibrate", "handeye", "--record", "--robot", "ur://192.168.0.10", "--out", str(tmp_path / "s.jsonl")]) == 1
    assert "give the cameras (--source cameras 0,1)" in capsys.readouterr().err
    assert main(["calibrate", "touch"]) == 1
    assert "needs --points FILE" in capsys.readouterr().err
    assert not (tmp_path / "s.jsonl").exists()


def test_the_read_only_ur_view_reads_joints_tcp_and_stops(flange):
    """URMonitor (jogged poses, touch points): receive interface only; the TCP pose comes from
    UR's rotation vector; a protective stop and a lost link are states, reads after close fail."""
    from pbd_robot.errors import RobotFault
    from pbd_robot.robot import RobotState
    from pbd_robot.robot.ur import URMonitor

    class FakeReceive:
        def __init__(self, host):
            self.host, self.pstop, self.connected, self.closed = host, False, True, False

        def getActualQ(self):
            return [0.1, -1.2, 1.3, -0.4, 1.5, 0.6]

        def getActualTCPPose(self):
            return [0.4, -0.1, 0.3, 0.0, math.pi / 2, 0.0]

        def isEmergencyStopped(self):
            return False

        def isProtectiveStopped(self):
            return self.pstop

        def isConnected(self):
            return self.connected

        def disconnect(self):
            self.closed = True

    made = []
    view = URMonitor("10.0.0.5", flange, connect=lambda h: made.append(FakeReceive(h)) or made[-1])
    assert made[0].host == "10.0.0.5" and view.address == "ur://10.0.0.5" and not view.moves_hardware
    assert np.allclose(view.joint_positions(), [0.1, -1.2, 1.3, -0.4, 1.5, 0.6])
    T = view.tcp_pose()
    assert np.allclose(T[:3, 3], [0.4, -0.1, 0.3]) and np.allclose(T[:3, :3] @ [1, 0, 0], [0, 0, -1], atol=1e-12)
    assert view.state() is RobotState.OK
    made[0].pstop = True
    assert view.state() is RobotState.PROTECTIVE_STOP and view.fault() == "protective stop"
    view.close()
    assert made[0].closed and view.state() is RobotState.DISCONNECTED
    with pytest.raises(RobotFault, match="closed"):
        view.joint_positions()

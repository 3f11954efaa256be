"""Recording the robot-held calibration through the UR controller stand-in: the real
ur_rtde client moves the stand-in's arm through the generated tour (`calibrate handeye
--record --robot ur://HOST`), the synthetic rig films the tool on the arm as the client
reads the arm's joints, and the samples recover the true T_base_cam."""

from __future__ import annotations

import json
import math

import numpy as np

from pbd_robot.cli import main
from pbd_robot.geometry import pose_error
from pbd_robot.handeye_files import load_handeye
from pbd_robot.kinematics import load_robot
from pbd_robot.robot import RobotState, connect_robot
from pbd_robot.robot.ur import URMonitor
from pbd_robot.sim.calibration_view import start_joints, true_flange_tool
from pbd_robot.sim.operator import SyntheticCell
from ur_fixtures import ur_standin  # noqa: F401


def test_record_the_tour_through_the_controller_standin(ur_standin, tmp_path, capsys):
    flange = load_robot("ur5e").with_tcp(np.eye(4))
    q0 = start_joints(flange)
    with connect_robot(f"ur://{ur_standin.host}", flange, flange.period_s) as robot:   # the operator jogs it there
        robot.move_joint(q0, 1.0, 1.0)
        assert np.abs(robot.joint_positions() - q0).max() < 1e-3
    samples, out = tmp_path / "samples.jsonl", tmp_path / "handeye.yaml"
    code = main(["calibrate", "handeye", "--record", "--robot", f"ur://{ur_standin.host}", "--out", str(samples),
                 "--yes", "--poses", "12", "--frames", "1", "--settle-s", "0.1", "--speed-rad-s", "1.0",
                 "--tilt-deg", "15", "--spin-deg", "20", "--spread-mm", "50",
                 "--watchdog-ms", "500"])      # client and stand-in share a loaded machine (pauses of tens of ms)
    text = capsys.readouterr().out
    assert code == 0, text
    assert "rehearsed: dry run" in text and "PASSED" in text
    header = json.loads(samples.read_text().splitlines()[0])
    assert header["robot"] == f"ur://{ur_standin.host}" and header["mode"] == "generated"
    # the arm is back at its start pose, at rest; the read-only view (for jogged poses) reads it there
    assert np.abs(np.array(ur_standin.state()["q"]) - q0).max() < 1e-3
    with URMonitor(ur_standin.host, flange) as view:
        assert view.state() is RobotState.OK
        assert np.abs(view.joint_positions() - q0).max() < 1e-3
        assert pose_error(view.tcp_pose(), flange.fk(q0))[0] < 1e-4       # the stand-in's TCP offset is zero
    assert main(["calibrate", "handeye", "--samples", str(samples), "--out", str(out)]) == 0
    he = load_handeye(out)
    dp, dr = pose_error(he.T_base_cam, SyntheticCell().T_base_cam)
    assert dp < 2.5e-3 and math.degrees(dr) < 0.2, f"{dp * 1e3:.2f} mm {math.degrees(dr):.3f} deg"
    dp, dr = pose_error(he.T_flange_tool, true_flange_tool())
    assert dp < 1e-3 and math.degrees(dr) < 0.3
    print(f"T_base_cam error {pose_error(he.T_base_cam, SyntheticCell().T_base_cam)[0] * 1e3:.2f} mm")

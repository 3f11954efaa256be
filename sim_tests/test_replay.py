"""End-to-end replays on SimRobot, injected faults, and the gate in front of URRobot."""

import json

import numpy as np
import pytest

from pbd_robot.cli import main
from pbd_robot.errors import DryRunFailed
from pbd_robot.export import load_trajectory, save_trajectory
from pbd_robot.robot import RobotState, stream
from pbd_robot.robot.sim import SimFaults, SimRobot
from pbd_robot.sim.arm import Cell

from sim_obstacles import box_on_path


def _assert_stopped(robot, rep, traj, cause_word):
    """The report names sample, time and cause; stop issued within one period of the fault
    being seen; the arm comes to rest; the stream sent nothing after the fault."""
    assert not rep.completed
    assert cause_word in rep.cause
    k = rep.stopped_sample
    assert 0 <= k < len(traj) - 1
    assert rep.stopped_t_s == pytest.approx(traj.t[k])
    assert rep.sample[-1] == k and len(rep.sample) == k + 1
    assert rep.stop_issued_s - rep.fault_seen_s <= robot.period_s + 1e-9
    fault = robot.stops[0]
    assert rep.fault_seen_s - fault.seen_s <= robot.period_s + 1e-9      # seen by the stream in the same period
    assert fault.issued_s - fault.seen_s <= robot.period_s + 1e-9        # the controller stopped at once
    assert robot.state() is not RobotState.OK
    q_stop = robot.joint_positions()
    robot.idle(0.1)                                                       # nothing moves it any more
    assert np.abs(robot.arm.qd()).max() < 1e-3
    assert np.abs(robot.joint_positions() - q_stop).max() < 0.02


def test_valid_replay_tracks_within_1mm(model, short_traj):
    with SimRobot(model, q0=short_traj.q[0] + 0.03) as robot:
        rep = stream(robot, short_traj)
    assert rep.completed and rep.cause == "" and len(rep.sample) == len(short_traj)
    assert rep.approach_rad == pytest.approx(0.03, abs=1e-9)
    assert rep.max_deviation_m <= 1e-3
    assert not robot.arm.connected                                        # disconnected on leaving the block


def test_collision_box_in_path_stops(model, short_traj):
    k_box = len(short_traj) // 2
    robot = SimRobot(model, q0=short_traj.q[0], faults=SimFaults(boxes=(box_on_path(short_traj, k_box),)))
    with robot:
        rep = stream(robot, short_traj)
        _assert_stopped(robot, rep, short_traj, "collision")
        assert "obstacle" in rep.cause
        assert rep.stopped_sample <= k_box
    assert not robot.arm.connected


def test_protective_stop_mid_trajectory(model, short_traj):
    t_fault = 0.8
    with SimRobot(model, q0=short_traj.q[0], faults=SimFaults(protective_stop_at_s=t_fault)) as robot:
        rep = stream(robot, short_traj)
        _assert_stopped(robot, rep, short_traj, "protective stop")
        assert abs(rep.stopped_t_s - t_fault) <= 2 * robot.period_s


def test_stalled_stream_trips_the_watchdog(model, short_traj):
    with SimRobot(model, q0=short_traj.q[0], faults=SimFaults(stall_at_s=0.6, stall_s=0.3), watchdog_s=0.05) as robot:
        rep = stream(robot, short_traj)
        _assert_stopped(robot, rep, short_traj, "stall")
        assert "watchdog" in rep.cause
        assert robot.stops[0].seen_s == pytest.approx(0.6 + 0.05 + robot.period_s, abs=1.5 * robot.period_s)


def test_cli_fault_exit_code_state_file_and_resume(tmp_path, short_traj, capsys):
    path = tmp_path / "t.json"
    save_trajectory(short_traj, path)
    assert main(["replay", str(path), "--robot", "sim", "--sim-fault", "pstop@0.7"]) == 1
    err = capsys.readouterr().err
    assert "stopped at sample" in err and "protective stop" in err and "Traceback" not in err
    state = json.loads((tmp_path / "t.replay.json").read_text())
    assert state["completed"] is False and abs(state["stopped_t_s"] - 0.7) < 0.01
    csv = (tmp_path / "t.executed.csv").read_text().splitlines()
    assert csv[0].startswith("sample,t_s") and len(csv) - 1 == state["stopped_sample"] + 1
    assert main(["replay", str(path), "--robot", "sim", "--resume"]) == 0
    state = json.loads((tmp_path / "t.replay.json").read_text())
    assert state["completed"] is True and state["max_deviation_m"] <= 1e-3


def test_cli_collision_fault_exits_nonzero(tmp_path, short_traj, capsys):
    path = tmp_path / "t.json"
    save_trajectory(short_traj, path)
    p = short_traj.T_base_tcp[len(short_traj) // 2, :3, 3]
    spec = "box@" + ",".join(f"{x:.4f}" for x in p) + ",0.12,0.12,0.12"
    assert main(["replay", str(path), "--robot", "sim", "--sim-fault", spec]) == 1
    assert "collision" in capsys.readouterr().err


# --- nothing that failed or skipped its dry run reaches a URRobot -----------------------------

class _Reached(Exception):
    pass


@pytest.fixture
def ur_spy(monkeypatch):
    calls = []

    def fake_ctor(*args, **kwargs):
        calls.append((args, kwargs))
        raise _Reached("URRobot constructed")
    monkeypatch.setattr("pbd_robot.robot.ur.URRobot", fake_ctor)
    return calls


def _cell_with_box(tmp_path, traj):
    p = traj.T_base_tcp[len(traj) // 2, :3, 3]
    path = tmp_path / "cell.yaml"
    path.write_text("format: pbd-robot.cell\nversion: 1\ntable: {height_m: 0.0}\nboxes:\n"
                    f"  - {{name: post, size_m: [0.12, 0.12, 0.12], xyz_m: [{p[0]}, {p[1]}, {p[2]}]}}\n")
    return path


def test_failed_dry_run_never_reaches_ur(tmp_path, short_traj, ur_spy, capsys):
    path = tmp_path / "t.json"
    save_trajectory(short_traj, path)
    cell = _cell_with_box(tmp_path, short_traj)
    for extra in ([], ["--resume"], ["--speed", "0.5"]):
        if extra == ["--resume"]:
            (tmp_path / "t.replay.json").write_text(json.dumps(
                {"format": "pbd-robot.replay", "version": 1, "trajectory_hash": short_traj.trajectory_hash,
                 "completed": False, "stopped_sample": 100}))
        rc = main(["replay", str(path), "--robot", "ur://127.0.0.1", "--yes", "--cell", str(cell)] + extra)
        assert rc == 1, extra
        assert "dry run failed" in capsys.readouterr().err
    # tracking tolerance too tight to pass: also refused
    assert main(["replay", str(path), "--robot", "ur://127.0.0.1", "--yes", "--tracking-tolerance-mm", "1e-9"]) == 1
    assert ur_spy == []


def test_no_confirmation_never_reaches_ur(tmp_path, short_traj, ur_spy, capsys, monkeypatch):
    path = tmp_path / "t.json"
    save_trajectory(short_traj, path)
    monkeypatch.setattr("sys.stdin.isatty", lambda: False, raising=False)
    assert main(["replay", str(path), "--robot", "ur://127.0.0.1"]) == 1
    assert "confirmation" in capsys.readouterr().err
    assert ur_spy == []
    # the same trajectory with --yes does reach it (so the spy can see a call)
    assert main(["replay", str(path), "--robot", "ur://127.0.0.1", "--yes"]) == 3
    assert len(ur_spy) == 1


def test_stream_refuses_real_arm_without_matching_passing_dry_run(model, short_traj, tmp_path):
    from pbd_robot.dryrun import DryRunSettings, dry_run
    from pbd_robot.robot.retime import slow_down

    class RealArm(SimRobot):
        moves_hardware = True
    ok = dry_run(short_traj, DryRunSettings(tracking=False), model)
    assert ok.passed
    failed = dry_run(short_traj, DryRunSettings(cell=Cell(boxes=(box_on_path(short_traj, 500),)), tracking=False), model)
    assert not failed.passed and failed.first.kind == "cell collision"
    other = slow_down(model, short_traj, 0.9)
    with RealArm(model, q0=short_traj.q[0]) as arm:
        for approval, word in ((None, "no dry run"), (failed, "failed"), (ok, "not of")):
            traj = other if approval is ok else short_traj
            with pytest.raises(DryRunFailed, match=word):
                stream(arm, traj, approval=approval)
        assert arm.servo_calls == 0
        assert stream(arm, short_traj, approval=ok).completed

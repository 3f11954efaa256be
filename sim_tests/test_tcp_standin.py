"""A replay on a UR compares the controller's active TCP (ur_rtde getTCPOffset, served by
the controller stand-in) with the trajectory's before anything moves."""

import subprocess
import sys

import numpy as np
import pytest

from pbd_robot.testing import waypoint_trajectory
from pbd_robot.export import save_trajectory
from pbd_robot.provenance import CalibrationRecord, Provenance
from pbd_robot.tcp import parse_tcp
from pbd_robot.trajectory import Trajectory
from pbd_robot.sim.ur_controller import ControllerProcess, PORTS, free_loopback_host, ports_free

TCP = "0,0,0.15,0,0,0"


def _with_provenance(traj, T_flange_tcp):
    return Trajectory(robot=traj.robot, period_s=traj.period_s, t=traj.t, q=traj.q, qd=traj.qd, qdd=traj.qdd,
                      T_base_tcp=traj.T_base_tcp, limits=traj.limits, speed=traj.speed, mode=traj.mode,
                      demo_hash=traj.demo_hash, knots=traj.knots, segments=traj.segments,
                      provenance=Provenance(T_flange_tcp, f"--tcp {TCP}",
                                            (CalibrationRecord("handeye", "he.yaml", "0" * 64, "touch-points"),)))


@pytest.fixture
def tcp_traj(model):
    T = parse_tcp(TCP)
    return _with_provenance(waypoint_trajectory(model.with_tcp(T), 0.6, seed=4), T)


def _replay(path, host, *extra):
    return subprocess.run([sys.executable, "-m", "pbd_robot", "replay", str(path), "--robot", f"ur://{host}", "--yes",
                           "--stall-limit-ms", "250", "--watchdog-ms", "500", *extra],
                          capture_output=True, text=True, timeout=180)


def test_replay_refused_when_the_active_tcp_differs(ur_standin, tcp_traj, tmp_path):
    """The stand-in's active TCP is the flange (zero); the trajectory's 150 mm out: refused,
    the arm where it was, nothing streamed."""
    path = save_trajectory(tcp_traj, tmp_path / "t.json")
    q0 = np.array(ur_standin.state()["q"])
    p = _replay(path, ur_standin.host)
    assert p.returncode == 1, p.stdout[-2000:] + p.stderr[-2000:]
    err = p.stderr.strip().splitlines()[-1]
    assert "active TCP" in err and "150.00 mm" in err and "not moved" in err, err
    assert np.max(np.abs(np.array(ur_standin.state()["q"]) - q0)) < 1e-9
    assert not (tmp_path / "t.executed.csv").exists()


def test_replay_runs_when_the_active_tcp_matches(tcp_traj, tmp_path):
    host = free_loopback_host()
    ctl = ControllerProcess(robot="ur5e", host=host, unlock_delay_s=0.5, log_path=tmp_path / "standin.log", tcp=TCP)
    ctl.start()
    try:
        path = save_trajectory(tcp_traj, tmp_path / "t.json")
        p = _replay(path, host)
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
        assert "active TCP" not in p.stdout + p.stderr
        assert np.max(np.abs(np.array(ctl.state()["q"]) - tcp_traj.q[-1])) <= 1e-3
    finally:
        ctl.stop()
        assert not ports_free(host, PORTS)

"""The UR controller stand-in, exercised through the real, unmodified ur_rtde client.

The stand-in runs in its own process (fixture ``ur_standin``) on fixed ports: run serially.
Fault tests whose client side could hang (a killed controller, a wrong host) run the
client in a subprocess with a timeout, so a hang fails the test instead of stalling it.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from pbd_robot.errors import InputError
from pbd_robot.geometry import make_T, matrix_from_rotvec, rotvec_from_matrix
from pbd_robot.kinematics import load_robot
from pbd_robot.sim.ur_controller import DASHBOARD_PORT, URController, check_loopback
from pbd_robot.sim.ur_motion import MotionGenerator, movej_path, trapezoid_progress
from ur_fixtures import approved, rehearse, ur_standin  # noqa: F401  (also imported by conftest.py for other test modules)

DT = 0.002


def clients(host: str):
    import rtde_control
    import rtde_receive
    r = rtde_receive.RTDEReceiveInterface(host)
    c = rtde_control.RTDEControlInterface(host)
    return r, c


def close(r, c):
    try:
        c.stopScript()
    finally:
        c.disconnect()
        r.disconnect()


def wait_for(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def dashboard(host: str, line: str) -> str:
    with socket.create_connection((host, DASHBOARD_PORT), timeout=2.0) as s:
        f = s.makefile("rb")
        f.readline()                       # welcome
        s.sendall((line + "\n").encode())
        return f.readline().decode().strip()


# --- no server -----------------------------------------------------------------------------

def test_movej_profile_respects_speed_and_acceleration():
    rng = np.random.default_rng(3)
    for _ in range(20):
        q0, q1 = rng.uniform(-2, 2, 6), rng.uniform(-2, 2, 6)
        v, a = rng.uniform(0.3, 2.0), rng.uniform(0.5, 5.0)
        Q = movej_path(q0, q1, v, a, DT)
        assert np.allclose(Q[-1], q1, atol=1e-12)
        qd = np.diff(np.vstack([q0, Q]), axis=0) / DT
        assert np.max(np.abs(qd)) <= v * (1 + 1e-6) + a * DT
        assert np.max(np.abs(np.diff(qd, axis=0))) / DT <= a * 1.01 + 1e-6
        D = np.max(np.abs(q1 - q0))
        t_expected = (D / v + v / a) if D > v * v / a else 2 * math.sqrt(D / a)
        assert abs(len(Q) * DT - t_expected) <= 2 * DT
    assert np.array_equal(trapezoid_progress(0.0, 1.0, 1.0, DT), [1.0])


def test_servo_lags_a_ramp_by_the_lookahead_time():
    for lookahead, gain in ((0.05, 300.0), (0.1, 300.0), (0.2, 1000.0)):
        m = MotionGenerator(np.zeros(6), np.full(6, 3.14), DT)
        w = 0.2   # [rad/s]
        for k in range(2000):
            m.servo_to(np.full(6, w * k * DT), lookahead, gain)
            m.tick()
        lag_s = (w * 1999 * DT - m.q[0]) / w
        k = min(1.0, gain * DT)
        expected = lookahead + DT * (1 - k) / k
        assert lag_s == pytest.approx(expected, rel=0.02)
        assert np.allclose(m.qd, w, rtol=1e-3)


def test_stop_decelerates_at_the_given_rate():
    m = MotionGenerator(np.zeros(6), np.full(6, 3.14), DT)
    m.speed(np.array([1.0, -0.5, 0, 0, 0, 0.25]), a=100.0)
    for _ in range(50):
        m.tick()
    assert m.qd[0] == pytest.approx(1.0)
    q_before = m.q.copy()
    m.stop(4.0)
    n = 0
    while m.moving:
        m.tick()
        n += 1
    assert n * DT == pytest.approx(1.0 / 4.0, abs=2 * DT)
    # distance while stopping: v^2 / (2 a) for the leading joint, the others scaled
    assert m.q[0] - q_before[0] == pytest.approx(1.0 / 8.0, rel=0.02)
    assert m.q[1] - q_before[1] == pytest.approx(-0.5 / 8.0, rel=0.02)


def test_refuses_non_loopback_addresses(capsys):
    for host in ("10.0.0.1", "192.168.1.20", "0.0.0.0", "8.8.8.8"):
        with pytest.raises(InputError, match="loopback"):
            check_loopback(host)
    assert check_loopback("localhost") == "127.0.0.1"
    assert check_loopback("127.0.0.2") == "127.0.0.2"
    from pbd_robot.cli import main
    assert main(["sim-controller", "--host", "192.168.1.20"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "loopback" in err[0] and "192.168.1.20" in err[0]


def test_tcp_pose_uses_ur_rotation_vectors_and_the_tcp_offset():
    rng = np.random.default_rng(11)
    T_flange_tcp = make_T(matrix_from_rotvec([0.1, -0.2, 0.3]), [0.01, -0.02, 0.15])
    ctl = URController(robot="ur5e", T_flange_tcp=T_flange_tcp, log=lambda s: None)
    try:
        model = load_robot("ur5e")
        for _ in range(5):
            q = rng.uniform(-2.5, 2.5, 6)
            ctl.arm.reset(q)
            ctl.motion.reset(q)
            snap = ctl.snapshot(0.0, time.monotonic())
            pose = np.asarray(snap["actual_TCP_pose"])
            T = make_T(matrix_from_rotvec(pose[3:]), pose[:3])
            T_ref = model.fk(ctl.arm.q()) @ T_flange_tcp
            assert np.allclose(T, T_ref, atol=1e-9)
            assert np.linalg.norm(pose[3:]) <= math.pi + 1e-12        # UR: angle in [0, pi]
            assert np.linalg.norm(pose[:3] - model.fk(q)[:3, 3]) > 0.1  # not the flange
            # the elbow: the origin of the second frame of UR's DH parameters (the end of the upper arm)
            T = np.eye(4)
            for j in range(2):
                a, d, al, th = model.dh.a[j], model.dh.d[j], model.dh.alpha[j], q[j]
                T = T @ np.array([[math.cos(th), -math.sin(th) * math.cos(al), math.sin(th) * math.sin(al), a * math.cos(th)],
                                  [math.sin(th), math.cos(th) * math.cos(al), -math.cos(th) * math.sin(al), a * math.sin(th)],
                                  [0.0, math.sin(al), math.cos(al), d], [0.0, 0.0, 0.0, 1.0]])
            assert np.allclose(snap["elbow_position"], T[:3, 3], atol=1e-9)
            assert 0.0 < snap["actual_execution_time"] < 2.0      # the tick's work so far [ms]
    finally:
        ctl.stop()


# --- through the real client --------------------------------------------------------------

def test_dashboard_answers_what_the_clients_ask(ur_standin):
    import dashboard_client
    d = dashboard_client.DashboardClient(ur_standin.host)
    d.connect()
    try:
        assert d.isConnected()
        assert "5.15" in d.polyscopeVersion()
        assert d.getSerialNumber().isdigit()
        assert d.isInRemoteControl()
    finally:
        d.disconnect()
    assert dashboard(ur_standin.host, "robotmode") == "Robotmode: RUNNING"
    assert dashboard(ur_standin.host, "safetystatus") == "Safetystatus: NORMAL"
    assert dashboard(ur_standin.host, "power on") == "Powering on"
    assert dashboard(ur_standin.host, "brake release") == "Brake releasing"
    assert dashboard(ur_standin.host, "close safety popup") == "closing safety popup"
    assert dashboard(ur_standin.host, "unlock protective stop") == "Protective stop releasing"
    assert dashboard(ur_standin.host, "play") == "Failed to execute: Play"       # nothing loaded or paused
    assert dashboard(ur_standin.host, "stop") == "Stopped"
    assert dashboard(ur_standin.host, "no such command").startswith("could not understand")


def test_movej_movel_and_readback(ur_standin):
    model = load_robot("ur5e")
    r, c = clients(ur_standin.host)
    try:
        assert c.isProgramRunning()
        assert r.getRobotMode() == 7 and r.getSafetyMode() == 1 and not r.isProtectiveStopped()
        q0 = np.array(r.getActualQ())
        target = q0 + np.array([0.4, -0.3, 0.5, 0.2, -0.4, 0.6])
        t0 = time.monotonic()
        assert c.moveJ(target.tolist(), 1.0, 2.0)           # blocking
        took = time.monotonic() - t0
        expected = 0.6 / 1.0 + 1.0 / 2.0
        assert expected - 0.05 <= took <= expected + 0.6
        # the receive interface is a second connection: under load its newest package can be
        # a few periods older than the control interface's "done"; read one stamped later
        stamp = r.getTimestamp()
        deadline = time.monotonic() + 1.0
        while r.getTimestamp() < stamp + 0.01 and time.monotonic() < deadline:
            time.sleep(0.002)
        q = np.array(r.getActualQ())
        assert np.max(np.abs(q - target)) <= 1e-3
        assert np.max(np.abs(r.getActualQd())) <= 1e-2
        pose = np.array(r.getActualTCPPose())
        T_ref = model.fk_tcp(q)
        assert np.allclose(pose[:3], T_ref[:3, 3], atol=1e-6)
        assert np.allclose(matrix_from_rotvec(pose[3:]), T_ref[:3, :3], atol=1e-6)
        assert np.allclose(c.getTCPOffset(), [*model.T_flange_tcp[:3, 3], *rotvec_from_matrix(model.T_flange_tcp[:3, :3])])

        # async moveJ returns at once, reports progress, stopJ stops it short of the goal
        far = q + np.array([1.5, 0, 0, 0, 0, 0])
        t0 = time.monotonic()
        assert c.moveJ(far.tolist(), 0.5, 1.0, True)
        assert time.monotonic() - t0 < 0.3
        time.sleep(0.4)
        assert c.getAsyncOperationProgress() >= 0              # running
        assert abs(r.getActualQd()[0]) > 0.05
        c.stopJ(2.0)                                           # blocks until at rest (returns None)
        assert abs(r.getActualQd()[0]) < 1e-2
        assert q[0] + 0.02 < r.getActualQ()[0] < far[0] - 0.5
        assert c.getAsyncOperationProgress() < 0

        # moveL: the TCP follows a straight line
        start = np.array(r.getActualTCPPose())
        goal = start.copy()
        goal[:3] += [0.05, -0.08, 0.06]
        assert c.moveL(goal.tolist(), 0.1, 0.5, True)
        samples = []
        for _ in range(200):
            samples.append(r.getActualTCPPose())
            time.sleep(0.01)
            if c.getAsyncOperationProgress() < 0 and len(samples) > 20:
                break
        time.sleep(0.2)
        P = np.array(samples)[:, :3]
        d = goal[:3] - start[:3]
        u = d / np.linalg.norm(d)
        off_line = np.linalg.norm((P - start[:3]) - ((P - start[:3]) @ u)[:, None] * u[None, :], axis=1)
        assert off_line.max() < 1e-3
        end = np.array(r.getActualTCPPose())
        assert np.linalg.norm(end[:3] - goal[:3]) < 1e-4
        assert np.allclose(matrix_from_rotvec(end[3:]), matrix_from_rotvec(goal[3:]), atol=1e-4)
        # blocking moveL back: returns once there
        assert c.moveL(start.tolist(), 0.25, 1.0)
        assert np.linalg.norm(np.array(r.getActualTCPPose())[:3] - start[:3]) < 1e-4
        # an unreachable moveL is a runtime error of the script: refused, program stopped
        far_pose = start.copy()
        far_pose[:3] = [2.0, 0.0, 0.5]
        assert not c.moveL(far_pose.tolist(), 0.25, 1.0)
        assert not c.isProgramRunning()
    finally:
        close(r, c)


def _stream(r, c, Q, lookahead=0.1, gain=300.0):
    """servoJ every period; returns (accepted flags, actual q (N, 6))."""
    ok, actual = [], []
    for q in Q:
        t = c.initPeriod()
        ok.append(c.servoJ(list(q), 0.0, 0.0, DT, lookahead, gain))
        actual.append(r.getActualQ())
        c.waitPeriod(t)
    return np.array(ok), np.array(actual)


def test_servoj_streaming_and_speedj(ur_standin):
    r, c = clients(ur_standin.host)
    try:
        q0 = np.array(r.getActualQ())
        n = 1000
        t = np.arange(n) * DT
        amp = np.array([0.2, 0.1, 0.15, 0.2, 0.2, 0.3])
        Q = q0 + amp * np.sin(math.pi * t / t[-1])[:, None] ** 2 * np.sin(2 * math.pi * 0.5 * t)[:, None]
        Q = np.vstack([Q, np.repeat(Q[-1:], 300, axis=0)])       # hold the end for 0.6 s
        ok, actual = _stream(r, c, Q, lookahead=0.1)
        assert ok.all()
        err = np.abs(actual - Q).max(axis=1)
        assert err[-1] <= 1e-3                                    # settled on the last target
        # lag: the actual path matches the command delayed by ~lookahead better than undelayed
        # (medians over the periods: a scheduling stall of this client shifts a few of them)
        lag = 50
        raw = np.median(np.abs(actual[lag:n] - Q[lag:n]).max(axis=1))
        delayed = np.median(np.abs(actual[lag:n] - Q[:n - lag]).max(axis=1))
        assert delayed < 0.5 * raw
        assert c.servoStop(10.0)
        assert np.max(np.abs(np.array(r.getActualQ()) - Q[-1])) <= 1e-3

        # speedJ at 0.2 rad/s on the base joint for ~1 s, then speedStop
        qa = np.array(r.getActualQ())
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            assert c.speedJ([0.2, 0, 0, 0, 0, 0], 1.0, DT)
            time.sleep(DT)
        ran_s = time.monotonic() - t0      # >= 1 s: this process may have been paused
        assert abs(r.getActualQd()[0] - 0.2) < 0.01
        assert c.speedStop(1.0)
        time.sleep(0.1)                    # the receive interface's next state
        moved = r.getActualQ()[0] - qa[0]
        # ramp up 0.2 s (0.02 rad) + (ran_s - 0.2) s at speed + ramp down 0.2 s (0.02)
        assert moved == pytest.approx(0.2 * ran_s, abs=0.03)
        assert np.max(np.abs(np.array(r.getActualQ())[1:] - qa[1:])) <= 1e-3
    finally:
        close(r, c)


def test_protective_stop_mid_stream_and_resume(ur_standin):
    r, c = clients(ur_standin.host)
    try:
        q0 = np.array(r.getActualQ())
        n = 1500
        Q = q0 + np.outer(np.sin(np.linspace(0, math.pi / 2, n)), [0.6, 0, 0, 0, 0, 0])
        t_stop = None
        ok, seen_at, q_seen = [], None, None
        for k, q in enumerate(Q):
            t = c.initPeriod()
            if k == 250:
                assert ur_standin.control("protective_stop") == "ok protective stop"
                t_stop = time.monotonic()
            ok.append(c.servoJ(list(q), 0.0, 0.0, DT, 0.1, 300.0))
            if t_stop is not None and seen_at is None and r.isProtectiveStopped():
                seen_at = time.monotonic() - t_stop
            c.waitPeriod(t)
            if seen_at is not None and not ok[-1]:
                break
        assert seen_at is not None and seen_at < 0.25          # a period or two, plus this VM's stalls
        assert all(ok[:250]) and not ok[-1]                 # the client is refused after the stop
        assert r.getSafetyMode() == 3
        assert r.getSafetyStatusBits() & 4
        assert not c.isProgramRunning()
        time.sleep(0.4)
        assert np.max(np.abs(r.getActualQd())) < 1e-2       # at rest
        q_stopped = np.array(r.getActualQ())
        assert q0[0] + 0.01 < q_stopped[0] < Q[-1][0]       # stopped part-way
        assert dashboard(ur_standin.host, "safetystatus") == "Safetystatus: PROTECTIVE_STOP"
        # resume: unlock (refused until the delay has passed), re-upload, move on
        time.sleep(0.3)
        deadline = time.monotonic() + 3.0
        while dashboard(ur_standin.host, "unlock protective stop") != "Protective stop releasing":
            assert time.monotonic() < deadline
            time.sleep(0.1)
        assert wait_for(lambda: r.getSafetyMode() == 1, 0.5)
        assert c.reuploadScript()                            # does not wait for the program
        assert wait_for(c.isProgramRunning, 2.0)
        assert c.moveJ(Q[-1].tolist(), 1.0, 1.0)
        assert np.max(np.abs(np.array(r.getActualQ()) - Q[-1])) <= 1e-3
    finally:
        close(r, c)


KILL_CLIENT = r"""
import json, sys, time
import rtde_control, rtde_receive
host = sys.argv[1]
r = rtde_receive.RTDEReceiveInterface(host)
c = rtde_control.RTDEControlInterface(host)
q = r.getActualQ()
print("streaming", flush=True)
noticed, how = None, None
t_end = time.monotonic() + 6.0
while time.monotonic() < t_end:
    t = c.initPeriod()
    try:
        ok = c.servoJ(q, 0.0, 0.0, 0.002, 0.1, 300.0)
    except Exception as e:
        noticed, how = time.monotonic(), f"servoJ raised {type(e).__name__}: {e}"
        break
    if not ok:
        noticed, how = time.monotonic(), "servoJ returned False"
        break
    if not r.isConnected() or not c.isConnected():
        noticed, how = time.monotonic(), "isConnected() is False"
        break
    c.waitPeriod(t)
print(json.dumps({"noticed": noticed, "how": how}), flush=True)
import os
os._exit(0)
"""


def test_standin_killed_mid_stream_is_noticed(ur_standin):
    p = subprocess.Popen([sys.executable, "-c", KILL_CLIENT, ur_standin.host], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        assert p.stdout.readline().strip() == "streaming"
        time.sleep(0.5)
        t_kill = time.monotonic()
        ur_standin.kill()
        out, err = p.communicate(timeout=15)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    lines = out.strip().splitlines()
    assert lines and lines[-1].startswith("{"), f"the client ended without a result (exit {p.returncode}): {err[-800:]}"
    res = json.loads(lines[-1])
    assert res["noticed"] is not None, f"client did not notice the dead controller: {err[-500:]}"
    # time.monotonic is system-wide on Linux, so the two processes' readings compare
    assert res["noticed"] - t_kill < 0.5, res
    print(f"client noticed the killed controller after {(res['noticed'] - t_kill) * 1e3:.1f} ms: {res['how']}")


WRONG_HOST_CLIENT = r"""
import json, sys, time
import rtde_control, rtde_receive
out = {}
for name, make in (("receive", lambda: rtde_receive.RTDEReceiveInterface(sys.argv[1])),
                   ("control", lambda: rtde_control.RTDEControlInterface(sys.argv[1]))):
    t0 = time.monotonic()
    try:
        make()
        out[name] = {"error": None, "s": time.monotonic() - t0}
    except Exception as e:
        out[name] = {"error": f"{type(e).__name__}: {e}", "s": time.monotonic() - t0}
print(json.dumps(out))
"""


def test_wrong_host_fails_fast_with_a_clear_error():
    # nothing listens on 127.0.0.9 (the fixture is not used here)
    p = subprocess.run([sys.executable, "-c", WRONG_HOST_CLIENT, "127.0.0.9"], capture_output=True, text=True,
                       timeout=30)
    res = json.loads(p.stdout.strip().splitlines()[-1])
    for name in ("receive", "control"):
        assert res[name]["error"], f"{name} interface constructed against a host with nothing listening"
        assert res[name]["s"] < 5.0
        assert "refused" in res[name]["error"].lower() or "connect" in res[name]["error"].lower()


def test_second_standin_on_the_same_address_is_refused(ur_standin):
    p = subprocess.run([sys.executable, "-m", "pbd_robot", "sim-controller", "--host", ur_standin.host],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 1
    lines = [l for l in p.stderr.strip().splitlines() if l.startswith("pbd-robot")]
    assert len(lines) == 1 and "cannot listen" in lines[0] and "in use" in lines[0].lower()
    assert ur_standin.running                                 # the first one is untouched


def test_ctrl_c_stops_cleanly(ur_standin):
    assert ur_standin.stop() == 0
    assert not ur_standin.running


# --- the URRobot backend against the stand-in --------------------------------------------

# This VM's scheduler stalls a process for up to ~0.1 s now and then (even at real-time
# priority; see bench controller's yardstick), so these replays allow more than URRobot's
# defaults before the stall check and the controller's watchdog stop the arm.
STALL_S, WATCHDOG_S = 0.25, 0.5


def _settings():
    from pbd_robot.robot.ur import URSettings
    return URSettings(watchdog_s=WATCHDOG_S)


def test_replay_through_urrobot_ends_on_the_last_sample(ur_standin, model, short_traj):
    """servoJ lags its target by about the lookahead time: the stream holds the last sample
    until the arm is there, so it ends on it, not ~6 mrad short."""
    from pbd_robot.robot import connect_robot, stream
    approval = approved(short_traj, model)
    settings = _settings()
    with connect_robot(f"ur://{ur_standin.host}", model, short_traj.period_s, settings=settings) as robot:
        rep = stream(robot, short_traj, approval=approval, stall_timeout_s=STALL_S,
                     rehearse=rehearse(model))
        assert rep.completed, rep.summary()
        assert len(rep.sample) == len(short_traj)
        # where the last sample was reached, the arm was still short of it by the lag
        lag_err = float(np.max(np.abs(rep.q[-1] - short_traj.q[-1])))
        time.sleep(0.3)
        q_end = robot.joint_positions()
    assert lag_err > 1e-3                                     # the defect the hold fixes is there
    # every target reaches the servo: the arm lags the last sample by about the lookahead
    # (6 mrad; a watchdog kick after each servoJ overwrote the command register, targets
    # were lost and it lagged 100 mrad, 2-11 mm off the path)
    assert lag_err < 0.03 and rep.max_path_deviation_m < 3e-3, rep.summary()
    assert settings.lookahead_time_s <= rep.settle_s <= settings.lookahead_time_s + settings.settle_timeout_s
    assert rep.settled and rep.final_error_rad <= settings.settle_tolerance_rad + 1e-4
    # the stand-in's arm really is there, at rest after the stop
    q_arm = np.array(ur_standin.state()["q"])
    assert np.allclose(q_arm, q_end, atol=1e-4)
    assert np.max(np.abs(q_arm - short_traj.q[-1])) <= 1e-3
    print(f"lag at the last sample {lag_err * 1e3:.2f} mrad; held {rep.settle_s:.3f} s; "
          f"final error {np.max(np.abs(q_arm - short_traj.q[-1])) * 1e3:.4f} mrad")


@pytest.fixture(scope="module")
def brief_traj(model):
    """A valid ~1.2 s trajectory (ur5e, 500 Hz)."""
    from pbd_robot.testing import waypoint_trajectory
    return waypoint_trajectory(model, 0.6, seed=4)


def test_watchdog_armed_only_while_the_arm_moves(ur_standin, model, brief_traj, tmp_path):
    """Connecting arms no watchdog (a pause before the stream, as replay's progress display
    set-up, is harmless); streaming arms it (a stall of the client stops the program on the
    controller's side); at rest after a stream it is relaxed again."""
    from pbd_robot.robot import RobotState, connect_robot, stream
    approval = approved(brief_traj, model)
    with connect_robot(f"ur://{ur_standin.host}", model, brief_traj.period_s, settings=_settings()) as robot:
        time.sleep(2 * WATCHDOG_S)                     # nothing reaches the controller meanwhile
        assert robot.state() is RobotState.OK, robot.fault()
        rep = stream(robot, brief_traj, approval=approval, stall_timeout_s=STALL_S,
                     rehearse=rehearse(model))
        assert rep.completed, rep.summary()
        time.sleep(2 * WATCHDOG_S)                     # at rest after the stream
        assert robot.state() is RobotState.OK, robot.fault()
        assert ur_standin.state()["runtime_state"] == 2           # still playing

        def stall(k, t, dev):                           # this process stops bringing targets
            if k == 100:
                time.sleep(2 * WATCHDOG_S)
        rep = stream(robot, brief_traj, approval=approval, on_period=stall, stall_timeout_s=STALL_S,
                     rehearse=rehearse(model))
        assert not rep.completed and rep.stopped_sample == 101, rep.summary()
        assert "control script is not running" in rep.cause, rep.summary()
        assert rep.approach_rad > 0.1                   # it approached the start again (move_joint)
    log = ur_standin.log_path.read_text()
    assert log.count("watchdog: input_int_register_0 not updated") == 1, log[-2000:]


def test_closed_robot_destroys_its_interfaces_in_close(ur_standin, model, brief_traj):
    """ur_rtde's destructors sleep ~0.5 s holding the GIL: a closed URRobot still referenced
    while another one streams must not run them then (the stream would stall and trip the
    watchdog), so close() drops both interfaces."""
    from pbd_robot.robot import connect_robot, stream
    approval = approved(brief_traj, model)
    address = f"ur://{ur_standin.host}"
    holder = [connect_robot(address, model, brief_traj.period_s, settings=_settings())]
    holder[0].close()
    dropped = []

    def drop_the_old_one(k, t, dev):
        if k == 100:
            t0 = time.monotonic()
            holder.clear()                              # the last reference to the closed robot
            dropped.append(time.monotonic() - t0)
    with connect_robot(address, model, brief_traj.period_s, settings=_settings()) as robot:
        rep = stream(robot, brief_traj, approval=approval, on_period=drop_the_old_one, stall_timeout_s=STALL_S,
                     rehearse=rehearse(model))
    assert rep.completed, rep.summary()
    assert dropped and dropped[0] < 0.05, dropped


def test_protective_stop_mid_replay_stop_report_resume(ur_standin, model, short_traj):
    import dashboard_client
    from pbd_robot.robot import RobotState, connect_robot, resume_from, stream
    host = ur_standin.host
    approval = approved(short_traj, model)
    k_fault = 400

    def inject(k, t, dev):
        if k == k_fault:
            assert ur_standin.control("protective_stop") == "ok protective stop"

    with connect_robot(f"ur://{host}", model, short_traj.period_s, settings=_settings()) as robot:
        rep = stream(robot, short_traj, approval=approval, on_period=inject, stall_timeout_s=STALL_S,
                     rehearse=rehearse(model))
        assert not rep.completed
        assert "protective stop" in rep.cause, rep.summary()
        # seen within 10 periods as a rule; the stand-in is another process on this shared
        # machine, which may pause it for tens of ms while the stream goes on (50 periods)
        assert k_fault <= rep.stopped_sample <= k_fault + 50, rep.summary()
        assert robot.state() is RobotState.PROTECTIVE_STOP
        time.sleep(0.3)
        q_stopped = robot.joint_positions()
    # (ur_rtde's destructors, which sleep holding the GIL, ran inside close(): the closed
    # robot still bound to `robot` is harmless when the next connection streams)
    st = ur_standin.state()
    assert st["safety_mode"] == 3 and st["motion"] == "idle", st
    assert np.allclose(st["q"], q_stopped, atol=1e-3), (st["q"], q_stopped)   # at rest where the report says
    # resume: unlock on the dashboard (refused until the unlock delay has passed)
    d = dashboard_client.DashboardClient(host)
    d.connect()
    try:
        deadline = time.monotonic() + 3.0
        while True:
            d.unlockProtectiveStop()                        # returns nothing; the status tells
            if dashboard(host, "safetystatus") == "Safetystatus: NORMAL":
                break
            assert time.monotonic() < deadline
            time.sleep(0.1)
    finally:
        d.disconnect()
    res = resume_from(model, short_traj, rep.stopped_sample)
    with connect_robot(f"ur://{host}", model, short_traj.period_s, settings=_settings()) as robot:  # uploads again
        assert robot.state() is RobotState.OK
        rep2 = stream(robot, res.trajectory, approval=approved(res.trajectory, model), stall_timeout_s=STALL_S,
                     rehearse=rehearse(model))
        assert rep2.completed, rep2.summary()


def test_cli_replay_on_the_standin(ur_standin, model, brief_traj, tmp_path):
    """``pbd-robot replay TRAJ --robot ur://HOST --yes`` end to end, in its own process: dry
    run, approach, stream through ur_rtde, hold, stop; the arm ends on the last sample."""
    from pbd_robot.export import save_trajectory
    path = tmp_path / "t.json"
    save_trajectory(brief_traj, path)
    p = subprocess.run([sys.executable, "-m", "pbd_robot", "replay", str(path), "--robot", f"ur://{ur_standin.host}",
                        "--yes", "--stall-limit-ms", str(STALL_S * 1e3), "--watchdog-ms", str(WATCHDOG_S * 1e3)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    assert "dry run" in p.stdout.lower() and "completed" in p.stdout
    # the approach from the stand-in's home pose was rehearsed and shown before it ran
    assert "approach to the first sample: largest joint motion" in p.stdout and "rehearsed: passed" in p.stdout
    state = json.loads((tmp_path / "t.replay.json").read_text())
    assert state["completed"] is True and state["final_error_rad"] <= 1e-3
    q_arm = np.array(ur_standin.state()["q"])
    assert np.max(np.abs(q_arm - brief_traj.q[-1])) <= 1e-3
    csv = (tmp_path / "t.executed.csv").read_text().splitlines()
    assert len(csv) - 1 == len(brief_traj)
    print(f"CLI replay: final joint error {state['final_error_rad'] * 1e3:.4f} mrad (report), "
          f"{np.max(np.abs(q_arm - brief_traj.q[-1])) * 1e3:.4f} mrad (stand-in)")


def test_cli_replay_limits_are_checked(tmp_path, short_traj, capsys):
    from pbd_robot.cli import main
    from pbd_robot.export import save_trajectory
    path = tmp_path / "t.json"
    save_trajectory(short_traj, path)
    for flag in ("--stall-limit-ms", "--watchdog-ms"):
        assert main(["replay", str(path), "--robot", "ur://127.0.0.9", "--yes", flag, "0"]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and flag in err[0] and "positive" in err[0]
    for value in ("-0.1", "nan", "20"):
        assert main(["replay", str(path), "--robot", "ur://127.0.0.9", "--yes", "--package-transit-ms", value]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--package-transit-ms must be within 0..10 ms" in err[0]


def test_bench_controller_writes_its_figures(tmp_path, capsys, short_traj):
    """The stream keeps its absolute schedule through ur_rtde and the stand-in: it takes its
    planned time (a loop that waits a whole period after its work was 7-9 % slower), most
    periods on time; a clock-only loop on the same schedule is measured beside it."""
    from pbd_robot.cli import main
    from pbd_robot.export import save_trajectory
    from pbd_robot.sim.ur_controller import free_loopback_host
    path = save_trajectory(short_traj, tmp_path / "t.json")
    out = tmp_path / "controller.json"
    assert main(["bench", "controller", "--trajectory", str(path), "--host", free_loopback_host(),
                 "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    res = doc["results"]
    assert doc["benchmark"] == "controller" and res["via"] == "urrobot" and res["trajectory"] == str(path)
    assert res["final_error_rad"] <= 1e-3
    assert res["planned_s"] == pytest.approx(short_traj.duration_s)
    dt = short_traj.period_s
    # 0.06 s: the pauses this shared machine makes now and then (up to ~50 ms)
    assert res["streamed_s"] <= res["planned_s"] + 0.06, res
    lat = res["lateness"]
    assert lat["periods"] == len(short_traj) and lat["p50_s"] < 0.25 * dt, lat
    assert res["client"]["periods"] == len(short_traj) - 1 and res["client"]["jitter_p50_s"] < 0.25 * dt
    clock = res["clock_only"]
    assert clock["periods"] == int(short_traj.duration_s / dt) + 1 and clock["p50_s"] < 0.25 * dt, clock
    pauses = res["machine_pauses"]
    assert pauses["duration_s"] == pytest.approx(short_traj.duration_s)
    assert pauses["time_lost_s"] >= pauses["gaps_over_half_period"] * 0.5 * dt
    out = capsys.readouterr().out
    assert "streamed / planned duration" in out and "clock-only loop, same schedule" in out


def test_bench_faults_names_every_protective_stop(tmp_path, capsys):
    """A protective stop mid-stream is reported as one (the control interface may see the
    paused script a period before the receive interface sees the safety status; named
    wrong in 3 of 10 runs before the cause was read again a period later). 3 runs here;
    ``pbd-robot bench faults`` runs 20."""
    from pbd_robot.cli import main
    from pbd_robot.sim.ur_controller import free_loopback_host
    out = tmp_path / "faults.json"
    assert main(["bench", "faults", "--runs", "3", "--host", free_loopback_host(), "--out", str(out)]) == 0
    res = json.loads(out.read_text())["results"]
    assert res["named_right"] == 3 and res["causes"] == ["protective stop"], res
    for r in res["runs_detail"]:
        assert r["injected_at_sample"] <= r["stopped_sample"] <= r["injected_at_sample"] + 50, r
    assert "protective stops named 'protective stop'" in capsys.readouterr().out


def test_packages_carry_the_ticks_place_on_the_schedule_and_their_measured_work(ur_standin):
    """Each RTDE package's ``timestamp`` is its tick's place on the control loop's absolute
    schedule (whole periods apart, whatever the tick's own lateness), and its
    ``actual_execution_time`` the tick's measured work before the package left [ms]: within
    a period, and varying from tick to tick (not a constant)."""
    import rtde_receive
    r = rtde_receive.RTDEReceiveInterface(ur_standin.host)
    try:
        seen = {}
        deadline = time.monotonic() + 5.0
        while len(seen) < 60 and time.monotonic() < deadline:
            ts = r.getTimestamp()
            work = r.getActualExecutionTime()
            if r.getTimestamp() == ts:
                seen[ts] = work
    finally:
        r.disconnect()
    ts = np.array(sorted(seen))
    work = np.array([seen[t] for t in ts])
    steps = np.diff(ts) / 0.002
    assert len(ts) >= 30
    on_grid = np.abs(steps - np.round(steps)) < 1e-6
    assert np.mean(on_grid) >= 0.9, steps            # (a tick far behind resynchronises its schedule)
    assert np.all((work > 0.0) & (work < 2.0)) and np.ptp(work) > 0.0, work

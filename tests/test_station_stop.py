"""The stream's two hooks for the operator's station: ``should_stop`` (the Stop button and
the keep-alive dead-man) stops the arm in the period it is asked, ``speed_scale`` (the
override slider) keeps the arm on the rehearsed path, never faster than rehearsed, within
the trajectory's acceleration limits."""

import numpy as np
import pytest

from pbd_robot.testing import waypoint_trajectory
from pbd_robot.kinematics import load_robot
from pbd_robot.robot import stream
from pbd_robot.robot.sim import SimRobot


class RecordingSim(SimRobot):
    """The PyBullet arm, keeping every servo target it was sent."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.targets = []

    def servo(self, q):
        self.targets.append(np.array(q, dtype=float))
        super().servo(q)


@pytest.fixture(scope="module")
def model():
    return load_robot("ur5e")


@pytest.fixture(scope="module")
def traj(model):
    return waypoint_trajectory(model, 0.6, seed=3)


def _sim(model, traj):
    return RecordingSim(model, period_s=traj.period_s, q0=traj.q[0])


def test_should_stop_stops_in_the_period_it_is_asked(model, traj):
    n_stop = 120
    with _sim(model, traj) as robot:
        asked = []

        def should_stop():
            asked.append(robot.servo_calls)
            return "Stop pressed" if robot.servo_calls >= n_stop else ""

        rep = stream(robot, traj, should_stop=should_stop)
        assert not rep.completed and rep.cause == "Stop pressed"
        assert robot.servo_calls == n_stop          # no target after the one of the stop's period
        assert rep.stopped_sample == n_stop - 1
        # the stop was issued at the robot time of that period, and is the first stop of the stream
        assert rep.stop_issued_s == pytest.approx(n_stop * traj.period_s, abs=1e-9)
        assert robot.stops[0].seen_s == pytest.approx(rep.stop_issued_s, abs=1e-9)
        assert asked[:3] == [0, 1, 2]                # asked before the approach, then once per period
        q_at_stop = robot.joint_positions()
        robot.idle(0.2)
        assert np.abs(robot.joint_positions() - q_at_stop).max() < 1e-3


def test_no_override_sends_exactly_the_samples(model, traj):
    with _sim(model, traj) as robot:
        rep = stream(robot, traj, speed_scale=None, should_stop=lambda: "")
    assert rep.completed
    assert np.array_equal(rep.sample, np.arange(len(traj)))
    assert np.array_equal(np.array(robot.targets), traj.q)


def _target_motion(targets, dt):
    Q = np.array(targets)
    qd = np.diff(Q, axis=0) / dt
    qdd = np.diff(Q, 2, axis=0) / dt ** 2
    return qd, qdd


@pytest.mark.parametrize("profile", ["half", "changing"])
def test_override_stays_on_the_path_within_limits(model, traj, profile):
    dt = traj.period_s
    with _sim(model, traj) as robot:
        if profile == "half":
            scale = lambda: 0.5                                            # noqa: E731
        else:   # full speed, down to 0.3 after 0.2 s, back up to 1 after 0.5 s (robot time)
            scale = lambda: 0.3 if 0.2 <= robot.time_s() < 0.5 else 1.0   # noqa: E731
        rep = stream(robot, traj, speed_scale=scale)
    assert rep.completed and rep.sample[-1] == len(traj) - 1
    n = len(robot.targets)
    if profile == "half":
        assert 1.9 * len(traj) < n < 2.1 * len(traj)
    else:
        assert n > len(traj) + 0.1 / dt       # 0.3 s at 0.3 and the ramps: about 0.15 s longer
    qd, qdd = _target_motion(robot.targets, dt)
    lim = traj.limits
    # never faster than rehearsed, never beyond the trajectory's acceleration limits
    assert (np.abs(qd) <= lim.qd_max * 1.001 + 1e-9).all()
    assert (np.abs(qdd) <= lim.qdd_max * 1.02 + 1e-6).all(), np.abs(qdd).max(axis=0) / lim.qdd_max
    # every target is on the rehearsed joint path: within the Hermite segment of its samples
    Q = traj.q
    for q in robot.targets[::25]:
        d = np.abs(Q - q).max(axis=1)
        i = int(np.argmin(d))
        assert d[i] <= np.abs(np.diff(Q, axis=0)).max() + 1e-9
    assert robot.targets[-1] is not None and np.allclose(robot.targets[-1], traj.q[-1])
    assert rep.max_path_deviation_m < 1e-3


def test_should_stop_is_asked_during_the_approach(model, traj):
    """Stop pressed while the arm approaches the first sample: the approach stops in that
    period, no stream target is sent, and the arm comes to rest short of the first sample."""
    q_start = traj.q[0] + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
    with RecordingSim(model, period_s=traj.period_s, q0=q_start) as robot:
        asked = []

        def should_stop():
            moved = float(np.abs(robot.joint_positions() - q_start).max())
            asked.append(moved)
            return "Stop pressed" if moved >= 0.05 else ""

        rep = stream(robot, traj, should_stop=should_stop)
        assert not rep.completed and rep.cause == "during the approach to the first sample: Stop pressed"
        assert robot.servo_calls == 0 and robot.targets == []
        assert len(asked) > 20                       # once per period of the approach
        moved = float(np.abs(robot.joint_positions() - q_start).max())
        assert 0.05 <= moved < 0.06                  # stopped in the period it was asked
        q_at_stop = robot.joint_positions()
        robot.idle(0.3)
        rest = robot.joint_positions()
        assert np.abs(rest - q_at_stop).max() < 0.02 and np.abs(rest - traj.q[0]).max() > 0.2

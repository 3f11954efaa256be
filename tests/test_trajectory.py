import math
import socket

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pbd_robot.bench.trajectory import CASES, TOPP_RATIO_BOUND, reference_duration
from pbd_robot.demonstration import Demonstration
from pbd_robot.errors import InputError, PlanError
from pbd_robot.geometry import inv_T, pose_error
from pbd_robot.kinematics import load_robot
from pbd_robot.testing import synthetic_demo
from pbd_robot.trajectory import (REL_TOL, FilterSettings, JointLimits, PathSettings, PlanRequest, Trajectory,
                                  WaypointSettings, check_limits, decimate, find_waypoints, plan, reject_outliers, smooth_path,
                                  tcp_poses, time_path, time_ptp, trim_idle)

PERIOD = 0.002


@pytest.fixture(scope="module")
def robot():
    return load_robot("ur5e")


@pytest.fixture(scope="module")
def limits(robot):
    return JointLimits.from_robot(robot.limits)


def assert_within_limits(q, dt, lim: JointLimits):
    """Independent finite-difference check with the stated tolerance (REL_TOL + round-off)."""
    eps = 16 * np.finfo(float).eps * max(1.0, np.abs(q).max())
    assert np.all(q >= lim.q_min - 1e-9) and np.all(q <= lim.q_max + 1e-9)
    v = np.diff(q, axis=0) / dt
    a = np.diff(q, 2, axis=0) / dt**2
    j = np.diff(q, 3, axis=0) / dt**3
    assert np.all(np.abs(v) <= lim.qd_max * (1 + REL_TOL) + eps / dt), np.abs(v).max(0) / lim.qd_max
    assert np.all(np.abs(a) <= lim.qdd_max * (1 + REL_TOL) + eps / dt**2), np.abs(a).max(0) / lim.qdd_max
    assert np.all(np.abs(j) <= lim.qddd_max * (1 + REL_TOL) + eps / dt**3), np.abs(j).max(0) / lim.qddd_max


def _traj(q, lim, period=PERIOD):
    m = len(q)
    return Trajectory("test", period, np.arange(m) * period, q, np.zeros_like(q), np.zeros_like(q),
                      np.repeat(np.eye(4)[None], m, 0), lim, 1.0, "continuous", "", np.array([0, m - 1]), ("path",))


# -- time parameterisation ---------------------------------------------------------------------

@pytest.mark.parametrize("seed", range(6))
def test_time_path_random_joint_paths_respect_every_limit(seed, limits):
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, int(rng.integers(8, 40)))
    c = rng.normal(0, 0.6, (3, 6))
    q = c[0] * s[:, None] + c[1] * np.sin(2 * np.pi * s[:, None] * rng.uniform(0.3, 1.5)) + c[2] * s[:, None] ** 2
    speed = float(rng.choice([1.0, 0.5, 0.2]))
    lim = limits.scaled(speed)
    timed = time_path(q, lim, PERIOD)
    assert_within_limits(timed.q, PERIOD, lim)
    assert check_limits(_traj(timed.q, lim)) == []
    np.testing.assert_allclose(timed.q[0], q[0], atol=1e-12)
    np.testing.assert_allclose(timed.q[-1], q[-1], atol=1e-9)
    np.testing.assert_allclose(timed.qd[[0, -1]], 0.0, atol=1e-9)
    # it passes through every knot: at the knot times the sampled path is within one
    # sample's travel of the knot
    step = np.abs(np.diff(timed.q, axis=0)).max()
    assert np.abs(timed.q[timed.knot] - q).max() <= step + 1e-9


def test_time_ptp_is_rest_to_rest_and_within_limits(limits):
    q0 = np.array([0.0, -1.5, 1.5, -1.5, -1.5, 0.0])
    q1 = q0 + np.array([1.0, -0.3, 0.5, 0.2, -0.8, 2.0])
    timed = time_ptp(q0, q1, limits, PERIOD)
    assert_within_limits(timed.q, PERIOD, limits)
    np.testing.assert_allclose(timed.q[-1], q1, atol=1e-9)
    # duration is at least the velocity/acceleration bound of the slowest joint ...
    d = np.abs(q1 - q0)
    bound = np.max(np.where(d > limits.qd_max**2 / limits.qdd_max, d / limits.qd_max + limits.qd_max / limits.qdd_max,
                            2 * np.sqrt(d / limits.qdd_max)))
    duration = (len(timed.q) - 1) * PERIOD
    assert bound <= duration <= bound + 2 * np.max(limits.qdd_max / limits.qddd_max) + PERIOD


def test_check_limits_names_sample_joint_and_limit(limits):
    q = np.zeros((50, 6))
    q[:, 3] = np.linspace(0, 1.0, 50)   # 1 rad in 0.098 s: ~10 rad/s on joint 3
    v = check_limits(_traj(q, limits))
    assert v and {x.quantity for x in v} >= {"velocity"}
    vel = [x for x in v if x.quantity == "velocity"][0]
    assert vel.joint == 3 and vel.value == pytest.approx(1.0 / 49 / PERIOD) and vel.limit == limits.qd_max[3]
    assert "joint 3 velocity" in str(vel) and "sample" in str(vel)
    q2 = np.zeros((10, 6))
    q2[5:, 2] = 4.0                     # beyond the elbow's +-pi, and a jump
    v2 = check_limits(_traj(q2, limits))
    assert any(x.quantity == "position" and x.joint == 2 for x in v2)
    assert any(x.quantity == "jerk" for x in v2)


def test_limits_scale_as_a_slower_clock(limits):
    s = limits.scaled(0.5)
    np.testing.assert_allclose(s.qd_max, limits.qd_max * 0.5)
    np.testing.assert_allclose(s.qdd_max, limits.qdd_max * 0.25)
    np.testing.assert_allclose(s.qddd_max, limits.qddd_max * 0.125)
    with pytest.raises(InputError):
        limits.scaled(0.0)
    with pytest.raises(InputError):
        limits.scaled(1.5)


# -- path processing ---------------------------------------------------------------------------

def test_outliers_are_found_without_dropping_good_samples():
    for seed in range(3):
        for form in ("continuous", "waypoints"):
            sd = synthetic_demo(np.random.default_rng(seed), form, n_samples=900, n_outliers=8, n_poor=4)
            rep = reject_outliers(sd.demo, tcp_poses(sd.demo, sd.T_base_cam))
            assert np.all(~rep.kept[sd.outliers]), "an injected outlier was kept"
            assert np.sum(~rep.kept & ~sd.outliers) == 0, "a good sample was dropped"
            assert rep.poor_quality == 4 and rep.dropped == sd.outliers.sum()
            assert "dropped" in rep.summary()


def test_smoothing_beats_the_noise_on_position_and_rotation():
    rng = np.random.default_rng(7)
    sd = synthetic_demo(rng, "continuous", n_samples=900, noise_m=0.3e-3, noise_rad=math.radians(0.3))
    T = tcp_poses(sd.demo, sd.T_base_cam)
    S = smooth_path(sd.demo.times, T, 0.6, 3, 1.5)
    raw_pos = np.linalg.norm(T[:, :3, 3] - sd.T_base_tcp_true[:, :3, 3], axis=1)
    pos = np.linalg.norm(S[:, :3, 3] - sd.T_base_tcp_true[:, :3, 3], axis=1)
    rot = np.array([pose_error(a, b)[1] for a, b in zip(S, sd.T_base_tcp_true)])
    raw_rot = np.array([pose_error(a, b)[1] for a, b in zip(T, sd.T_base_tcp_true)])
    assert np.sqrt(np.mean(pos**2)) < 0.35 * np.sqrt(np.mean(raw_pos**2))
    inner = (sd.demo.times > sd.demo.times[0] + 0.3) & (sd.demo.times < sd.demo.times[-1] - 0.3)
    assert pos[inner].max() < 0.4e-3            # one-sided fits at the two ends are noisier
    assert pos.max() < 1.0e-3
    assert np.sqrt(np.mean(rot**2)) < 0.3 * np.sqrt(np.mean(raw_rot**2))
    assert rot[inner].max() < math.radians(0.25)
    assert rot.max() < math.radians(0.5)
    for R in S[:, :3, :3]:
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9)


def test_trim_idle_removes_the_still_ends():
    sd = synthetic_demo(np.random.default_rng(3), "continuous", n_samples=900, idle_s=2.0)
    T = smooth_path(sd.demo.times, tcp_poses(sd.demo, sd.T_base_cam))
    sl = trim_idle(sd.demo.times, T)
    t0, t1 = sd.demo.times[sl.start], sd.demo.times[sl.stop - 1]
    true_moved = np.linalg.norm(sd.T_base_tcp_true[:, :3, 3] - sd.T_base_tcp_true[0, :3, 3], axis=1) > 2e-3
    first_move = sd.demo.times[np.argmax(true_moved)]
    assert 2.0 <= t0 <= first_move + 0.1                # all of the idle time, not the motion
    assert sd.demo.times[-1] - t1 >= 2.0


def test_dwells_become_waypoints_at_the_true_poses():
    for seed in range(3):
        sd = synthetic_demo(np.random.default_rng(seed), "waypoints", n_waypoints=5, n_outliers=4)
        T = tcp_poses(sd.demo, sd.T_base_cam)
        rep = reject_outliers(sd.demo, T)
        t, Tr = sd.demo.times[rep.kept], T[rep.kept]
        wps = find_waypoints(t, smooth_path(t, Tr), Tr, sd.demo.waypoint[rep.kept])
        assert len(wps) == 5
        for w, truth in zip(wps, sd.waypoints_true):
            dp, dr = pose_error(w.T_base_tcp, truth)
            assert dp < 0.15e-3 and dr < math.radians(0.1), (dp, math.degrees(dr))


def test_flagged_sample_is_a_waypoint():
    sd = synthetic_demo(np.random.default_rng(1), "continuous", n_samples=600)
    flags = np.zeros(len(sd.demo), bool)
    flags[300] = True
    d = Demonstration.from_arrays(sd.demo.times, sd.demo.T_cam_tool, waypoint=flags)
    T = tcp_poses(d, sd.T_base_cam)
    S = smooth_path(d.times, T)
    wps = find_waypoints(d.times, S, T, d.waypoint, WaypointSettings(dwell_s=10.0))
    assert [w.kind for w in wps] == ["flag"] and wps[0].first == 300
    assert pose_error(wps[0].T_base_tcp, sd.T_base_tcp_true[300])[0] < 0.4e-3


def test_douglas_peucker_keeps_every_sample_within_tolerance():
    sd = synthetic_demo(np.random.default_rng(2), "continuous", n_samples=900, noise_m=0, sway_m=0, noise_rad=0)
    T = sd.T_base_tcp_true
    tol = 0.2e-3
    k = decimate(T, tol, math.radians(0.5))
    assert k[0] == 0 and k[-1] == len(T) - 1 and len(k) < len(T) / 4
    for a, b in zip(k[:-1], k[1:]):
        P = T[a:b + 1, :3, 3]
        d = P[-1] - P[0]
        tau = np.clip((P - P[0]) @ d / (d @ d), 0, 1)
        assert np.linalg.norm(P[0] + tau[:, None] * d - P, axis=1).max() <= tol * (1 + 1e-9)


# -- planning end to end -----------------------------------------------------------------------

def _distance_to_polyline(X, V, step=2e-5):
    """Distance of points X (n, 3) to the polyline V (m, 3), via a dense resampling."""
    segs = [np.linspace(a, b, max(int(np.ceil(np.linalg.norm(b - a) / step)), 1) + 1) for a, b in zip(V[:-1], V[1:])]
    return cKDTree(np.concatenate(segs)).query(X)[0]


@pytest.mark.parametrize("seed", range(3))
def test_continuous_plan_follows_the_smoothed_path_within_limits(seed, robot):
    sd = synthetic_demo(np.random.default_rng(seed), "continuous", n_samples=700, n_outliers=5, n_poor=3)
    speed = (1.0, 0.5, 0.3)[seed]
    req = PlanRequest(sd.demo, robot, sd.T_base_cam, speed=speed)
    res = plan(req)
    tr = res.trajectory
    lim = JointLimits.from_robot(robot.limits, 0.25).scaled(speed)
    assert_within_limits(tr.q, tr.period_s, lim)
    # TCP pose per sample is the FK of q, the TCP speed within its limit
    for k in range(0, len(tr), 97):
        assert np.allclose(robot.fk_tcp(tr.q[k]), tr.T_base_tcp[k], atol=1e-12)
    tcp_speed = np.linalg.norm(np.diff(tr.T_base_tcp[:, :3, 3], axis=0), axis=1) / tr.period_s
    assert tcp_speed.max() <= 0.25 * speed * (1 + 1e-3)
    # <= 0.5 mm from the smoothed demonstration everywhere (recomputed here from the stages)
    T = tcp_poses(sd.demo, sd.T_base_cam)
    kept = reject_outliers(sd.demo, T).kept
    f = FilterSettings()
    S = smooth_path(sd.demo.times[kept], T[kept], f.smooth_window_s, f.smooth_order, f.smooth_rot_window_s)
    dev = _distance_to_polyline(tr.T_base_tcp[:, :3, 3], S[:, :3, 3])
    assert dev.max() <= 0.5e-3, dev.max()
    assert res.worst_deviation_m <= 0.5e-3
    # and near the true (noise-free) path
    assert _distance_to_polyline(tr.T_base_tcp[:, :3, 3], sd.T_base_tcp_true[:, :3, 3]).max() < 1.0e-3
    # the path is followed from its start to its end
    assert pose_error(tr.T_base_tcp[0], S[trim_idle(sd.demo.times[kept], S).start])[0] < 1e-6
    assert res.duration_s == pytest.approx(tr.t[-1]) and len(res.peak_qd) == 6
    assert "worst path deviation" in res.summary()


@pytest.mark.parametrize("segment", ["joint", "linear"])
def test_waypoint_plan_reaches_every_waypoint(segment, robot):
    for seed in range(2):
        sd = synthetic_demo(np.random.default_rng(10 + seed), "waypoints", n_waypoints=4, n_outliers=3)
        res = plan(PlanRequest(sd.demo, robot, sd.T_base_cam, mode="waypoints", segment=segment, speed=0.6))
        tr = res.trajectory
        assert_within_limits(tr.q, tr.period_s, JointLimits.from_robot(robot.limits).scaled(0.6))
        assert len(tr.knots) == 4 and tr.segments == (segment,) * 3
        # waypoints found independently from the stages
        T = tcp_poses(sd.demo, sd.T_base_cam)
        kept = reject_outliers(sd.demo, T).kept
        t, Tr = sd.demo.times[kept], T[kept]
        f = FilterSettings()
        wps = find_waypoints(t, smooth_path(t, Tr, f.smooth_window_s, f.smooth_order, f.smooth_rot_window_s), Tr,
                             sd.demo.waypoint[kept])
        for k, w in zip(tr.knots, wps):
            dp, dr = pose_error(robot.fk_tcp(tr.q[k]), w.T_base_tcp)
            assert dp <= 0.1e-3 and dr <= math.radians(0.05)
            assert np.abs(tr.qd[k]).max() < 1e-9           # stops there
        assert res.worst_deviation_rad <= math.radians(0.5) + 1e-9 or segment == "joint"
        if segment == "linear":   # straight lines between the waypoints, within 0.5 mm
            for i, (a, b) in enumerate(zip(tr.knots[:-1], tr.knots[1:])):
                A, B = wps[i].T_base_tcp[:3, 3], wps[i + 1].T_base_tcp[:3, 3]
                P = tr.T_base_tcp[a:b + 1, :3, 3]
                tau = np.clip((P - A) @ (B - A) / ((B - A) @ (B - A)), 0, 1)
                assert np.linalg.norm(A + tau[:, None] * (B - A) - P, axis=1).max() <= 0.5e-3


def test_ptp_moves_are_slowed_only_where_the_tcp_is_fast(robot):
    """Joint moves whose TCP would exceed the TCP speed limit keep it at every sample, and
    spend most of the move near it (a move slowed uniformly would average ~60 %)."""
    long_moves = 0
    for seed in range(3):
        sd = synthetic_demo(np.random.default_rng(10 + seed), "waypoints", n_waypoints=4, n_outliers=3)
        tr = plan(PlanRequest(sd.demo, robot, sd.T_base_cam, mode="waypoints", segment="joint",
                             speed=1.0)).trajectory
        v_max = tr.limits.tcp_speed_max
        for a, b in zip(tr.knots[:-1], tr.knots[1:]):
            step = np.linalg.norm(np.diff(tr.T_base_tcp[a:b + 1, :3, 3], axis=0), axis=1)
            assert step.max() / tr.period_s <= v_max * (1 + 1e-4)
            if step.sum() / v_max >= 0.5:               # long enough to cruise at the TCP limit
                long_moves += 1
                assert step.sum() / ((b - a) * tr.period_s) >= 0.75 * v_max
    assert long_moves >= 3


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_duration_is_close_to_time_optimal(case, robot):
    """Planned duration against TOPP-RA on the same joint path and v/a/TCP limits (no jerk
    limit): within the bound, and never below it (which would mean a different path or
    broken limits)."""
    _, gen, plan_kw = case
    sd = synthetic_demo(np.random.default_rng(2), n_samples=900, n_outliers=5, n_poor=3, **gen)
    res = plan(PlanRequest(sd.demo, robot, sd.T_base_cam, speed=1.0, **plan_kw))
    assert "stops at" not in res.summary()     # no dwell in these: the slow start and end are no stops
    tr = res.trajectory
    ratio = tr.duration_s / reference_duration(tr)
    assert 0.99 <= ratio <= TOPP_RATIO_BOUND


def test_keep_timing_is_not_faster_than_the_demonstration(robot):
    sd = synthetic_demo(np.random.default_rng(4), "continuous", n_samples=600)
    fast = plan(PlanRequest(sd.demo, robot, sd.T_base_cam, speed=1.0))
    kept = plan(PlanRequest(sd.demo, robot, sd.T_base_cam, speed=1.0, keep_timing=True))
    motion = sd.demo.duration_s - kept.trimmed_s
    assert kept.duration_s >= motion - 0.05
    assert kept.duration_s > fast.duration_s
    assert not check_limits(kept.trajectory)


def test_planning_opens_no_network_connection(robot, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("planning tried to open a network connection")
    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket.socket, "connect_ex", refuse)
    monkeypatch.setattr(socket.socket, "sendto", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr(socket, "getaddrinfo", refuse)
    with pytest.raises(AssertionError):
        socket.create_connection(("127.0.0.1", 9))
    sd = synthetic_demo(np.random.default_rng(5), "continuous", n_samples=400)
    assert plan(PlanRequest(sd.demo, robot, sd.T_base_cam)).trajectory.duration_s > 0
    sw = synthetic_demo(np.random.default_rng(5), "waypoints", n_waypoints=3)
    for segment in ("joint", "linear"):
        assert plan(PlanRequest(sw.demo, robot, sw.T_base_cam, mode="waypoints", segment=segment)).duration_s > 0


def test_unreachable_part_is_refused_naming_the_samples(robot):
    sd = synthetic_demo(np.random.default_rng(6), "continuous", n_samples=600, noise_m=0, sway_m=0, noise_rad=0)
    # stretch the path away from the robot: the far end runs out of reach (> 0.85 m)
    T = sd.T_base_tcp_true.copy()
    ramp = np.clip((sd.demo.times - 4.0) / 4.0, 0, 1)
    T[:, 0, 3] += 0.8 * ramp
    d = Demonstration.from_arrays(sd.demo.times, inv_T(sd.T_base_cam) @ T)
    with pytest.raises(PlanError, match=r"cannot be reached.*demo sample \d+ \(t = ") as e:
        plan(PlanRequest(d, robot, sd.T_base_cam))
    assert "out of reach" in str(e.value)


def test_bad_requests_are_typed_errors(robot):
    sd = synthetic_demo(np.random.default_rng(8), "continuous", n_samples=300)
    with pytest.raises(InputError, match="speed"):
        plan(PlanRequest(sd.demo, robot, sd.T_base_cam, speed=0.0))
    with pytest.raises(InputError, match="mode"):
        plan(PlanRequest(sd.demo, robot, sd.T_base_cam, mode="spline"))
    with pytest.raises(InputError, match="T_base_cam"):
        plan(PlanRequest(sd.demo, robot, np.ones((4, 4))))
    with pytest.raises(PlanError, match="waypoint"):   # a continuous sweep has no dwell
        plan(PlanRequest(sd.demo, robot, sd.T_base_cam, mode="waypoints", waypoint=WaypointSettings(dwell_s=30.0)))


def test_trajectory_hash_tracks_content(robot):
    sd = synthetic_demo(np.random.default_rng(9), "waypoints", n_waypoints=3)
    tr = plan(PlanRequest(sd.demo, robot, sd.T_base_cam, mode="waypoints")).trajectory
    q = tr.q.copy()
    q[5, 1] += 1e-12
    other = Trajectory(tr.robot, tr.period_s, tr.t, q, tr.qd, tr.qdd, tr.T_base_tcp, tr.limits, tr.speed,
                       tr.mode, tr.demo_hash, tr.knots, tr.segments, provenance=tr.provenance)
    same = Trajectory(tr.robot, tr.period_s, tr.t, tr.q.copy(), tr.qd, tr.qdd, tr.T_base_tcp, tr.limits,
                      tr.speed, tr.mode, tr.demo_hash, tr.knots, tr.segments, provenance=tr.provenance)
    assert other.trajectory_hash != tr.trajectory_hash and same.trajectory_hash == tr.trajectory_hash
    assert len(tr.demo_hash) == 64


def _rests(tr, min_samples: int) -> list[tuple[int, int]]:
    """(first, last) sample ranges where q stays exactly the same for >= min_samples, inner only."""
    still = np.all(np.diff(tr.q, axis=0) == 0.0, axis=1)
    runs, k = [], 0
    while k < len(still):
        if still[k]:
            j = k
            while j + 1 < len(still) and still[j + 1]:
                j += 1
            if j - k + 1 >= min_samples and k > 0 and j + 1 < len(still):
                runs.append((k, j + 1))
            k = j + 1
        else:
            k += 1
    return runs


def test_continuous_path_stops_where_the_operator_held_still(robot):
    """A continuous demonstration with dwells (the waypoint form, planned continuously):
    the robot rests at every inner dwell, at its pose, for the hold time; the dwells at the
    ends are trimmed as idle time. Without stop_at_dwells it passes by without resting."""
    sd = synthetic_demo(np.random.default_rng(3), "waypoints", n_waypoints=4, dwell_s=0.8)
    res = plan(PlanRequest(sd.demo, robot, sd.T_base_cam, mode="continuous"))
    tr = res.trajectory
    hold = PathSettings().hold_s
    rests = _rests(tr, int(round(hold / tr.period_s)))
    assert len(rests) == 2, rests
    for (a, _), T_true in zip(rests, sd.waypoints_true[1:3]):
        dp, dr = pose_error(tr.T_base_tcp[a], T_true)
        assert dp <= 0.2e-3 and dr <= math.radians(0.1)
    assert "stops at 2 dwell(s)" in res.summary()
    assert not check_limits(tr) and res.worst_deviation_m <= 0.5e-3
    # keep_timing: each hold lasts as long as the demonstrated dwell (at speed 1)
    kept = plan(PlanRequest(sd.demo, robot, sd.T_base_cam, mode="continuous", speed=1.0, keep_timing=True)).trajectory
    long_rests = _rests(kept, int(round(0.7 / kept.period_s)))
    assert len(long_rests) == 2, long_rests
    # without stops: no inner rest at all
    through = plan(PlanRequest(sd.demo, robot, sd.T_base_cam, mode="continuous",
                               path=PathSettings(stop_at_dwells=False))).trajectory
    assert _rests(through, 5) == []
    assert through.duration_s < tr.duration_s


def test_clamped_spline_is_scipys():
    """The planner's own clamped cubic spline (no per-call overhead) against scipy's
    CubicSpline(bc_type="clamped"): coefficients, and velocity / acceleration at the knots."""
    from scipy.interpolate import CubicSpline

    from pbd_robot.trajectory.timing import _spline_at_knots, clamped_spline
    rng = np.random.default_rng(2)
    for K in (2, 3, 4, 9, 80):
        t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.01, 0.6, K - 1))])
        q = rng.normal(0, 1, (K, 6))
        ref = CubicSpline(t, q, bc_type="clamped")
        c = clamped_spline(t, q)
        np.testing.assert_allclose(c, ref.c, rtol=1e-9, atol=1e-9 * np.abs(ref.c).max())
        for nu in (1, 2):
            np.testing.assert_allclose(_spline_at_knots(c, np.diff(t), nu), ref(t, nu), atol=1e-8)
        np.testing.assert_allclose(_spline_at_knots(c, np.diff(t), 1)[[0, -1]], 0.0, atol=1e-12)


def test_segment_deviations_are_those_of_each_segment_alone():
    """The batched verification (every segment against its window of the reference at once)
    gives what closest_on_polyline and rotation_deviation give segment by segment, for
    windows short (batched, padded) and long (one by one)."""
    from scipy.spatial.transform import Rotation

    from pbd_robot.geometry import closest_on_polyline
    from pbd_robot.trajectory.deviation import BATCH_MAX_VERTICES, rotation_deviation, segment_deviations
    rng = np.random.default_rng(4)
    n_ref = 400
    s = np.linspace(0.0, 1.0, n_ref)
    ref_P = np.stack([0.3 * s, 0.1 * np.sin(6 * s), 0.05 * np.cos(4 * s)], axis=1)
    ref_R = Rotation.from_rotvec(np.stack([0.4 * s, 0.2 * np.sin(5 * s), -0.3 * s], axis=1))
    knots = np.array([0, 3, 10, 11, 40, 41 + BATCH_MAX_VERTICES + 20, 300, 330, 399])
    # samples: 15 per segment along the reference, pushed off it by up to 0.6 mm / 0.8 deg
    sample_knot = np.arange(len(knots)) * 15
    u = np.concatenate([np.linspace(knots[i], knots[i + 1], 16)[:-1] for i in range(len(knots) - 1)] + [[399.0]])
    P = np.stack([np.interp(u, np.arange(n_ref), ref_P[:, j]) for j in range(3)], axis=1)
    P += rng.normal(0, 0.3e-3, P.shape)
    R = Rotation.from_rotvec(np.stack([np.interp(u, np.arange(n_ref), ref_R.as_rotvec()[:, j]) for j in range(3)], 1))
    R = Rotation.from_rotvec(rng.normal(0, np.radians(0.4), (len(u), 3))) * R
    dev, rot = segment_deviations(P, R, sample_knot, knots, ref_P, ref_R)
    for i in range(len(knots) - 1):
        a, b = sample_knot[i], sample_knot[i + 1]
        lo, hi = max(knots[i] - 1, 0), min(knots[i + 1] + 1, n_ref - 1)
        assert dev[i] == pytest.approx(closest_on_polyline(P[a:b + 1], ref_P[lo:hi + 1])[0].max(), abs=1e-12)
        assert rot[i] == pytest.approx(rotation_deviation(P[a:b + 1], R[a:b + 1], ref_P[lo:hi + 1],
                                                          ref_R[lo:hi + 1]), abs=1e-9)
    assert dev.max() > 0.3e-3 and rot.max() > np.radians(0.5)        # the offsets are seen


def test_decimate_keeps_the_forced_knots():
    rng = np.random.default_rng(0)
    T = np.repeat(np.eye(4)[None], 200, 0)
    T[:, :3, 3] = np.linspace(0, 0.1, 200)[:, None] * np.array([1.0, 0.0, 0.0]) + rng.normal(0, 1e-5, (200, 3))
    plain = decimate(T, 0.3e-3, math.radians(0.5))
    forced = decimate(T, 0.3e-3, math.radians(0.5), keep=[57, 120])
    assert 57 not in plain and {0, 57, 120, 199} <= set(forced)
    assert len(forced) <= len(plain) + 2


def test_check_limits_requires_rest_at_both_ends():
    """A trajectory that starts (or ends) moving is refused by check_limits and the dry run,
    naming the sample and the joint; the same path from rest passes."""
    from pbd_robot.testing import waypoint_trajectory
    from pbd_robot.dryrun import DryRunSettings, dry_run
    from pbd_robot.kinematics import load_robot
    from pbd_robot.trajectory import Trajectory, check_limits
    model = load_robot("ur5e")
    traj = waypoint_trajectory(model, 0.6, seed=4)
    assert not check_limits(traj)
    # cut at its fastest sample: it starts at 0.32 rad/s or more
    k = int(np.argmax(np.abs(traj.qd).max(axis=1)))
    for part, where in ((slice(k, None), "start"), (slice(0, k + 1), "end")):
        t = traj.t[part] - traj.t[part][0]
        cut = Trajectory(robot=traj.robot, period_s=traj.period_s, t=t, q=traj.q[part], qd=traj.qd[part],
                         qdd=traj.qdd[part], T_base_tcp=traj.T_base_tcp[part], limits=traj.limits, speed=traj.speed,
                         mode=traj.mode, demo_hash="cut", knots=np.array([0, len(t) - 1]), segments=("joint",))
        assert np.abs(cut.qd[0 if where == "start" else -1]).max() >= 0.32
        bad = check_limits(cut)
        quantities = {v.quantity for v in bad}
        assert f"speed at the {where}" in quantities and "acceleration" in quantities, bad
        edge = 0 if where == "start" else len(t) - 1
        assert all(abs(v.sample - edge) <= 2 for v in bad)
        assert any(f"speed at the {where}" in str(v) and "rad/s" in str(v) for v in bad)
        rep = dry_run(cut, DryRunSettings(tracking=False), model)
        assert not rep.passed and rep.first.kind == "limit" and abs(rep.first.sample - edge) <= 2, rep.first


def test_smoothing_weights_across_seconds_of_gap_stay_defined():
    """A recording with seconds of gap (a slow tracker taking the newest pair, or the tool
    lost): the samples beside the gap have fewer than order + 1 neighbours of any weight;
    their fit falls to a lower order instead of a singular system. Rows sum to 1, a straight
    line at constant speed is kept (to 1e-6 m), an isolated sample keeps its own value (to 1e-5)."""
    from pbd_robot.trajectory.filtering import local_poly_weights
    # the times of a station recording that failed to plan (tracker at 1.8 pairs/s)
    t = np.concatenate([[0.0], np.cumsum(np.array([6, 1, 4, 2, 1, 1, 3, 1, 1, 32, 2, 56, 1, 2]) / 30.0)])
    idx, w = local_poly_weights(t, 0.6, 3)
    assert np.all(np.isfinite(w)) and np.allclose(w.sum(axis=1), 1.0)
    x = 0.1 * t + 0.02
    assert np.allclose(np.einsum("nk,nk->n", w, x[idx]), x, atol=1e-6)
    y = np.where(np.arange(len(t)) == 11, 1.0, 0.0)         # alone, 1.07 s and 1.87 s from the others
    assert np.einsum("nk,nk->n", w, y[idx])[11] == pytest.approx(1.0, abs=1e-5)

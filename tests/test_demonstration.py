import json
import warnings

import numpy as np
import pytest

from pbd_robot.demonstration import (DemoRecorder, DemoRecoveryWarning, Demonstration, demo_hash, load_demo,
                            read_demo, save_demo)
from pbd_robot.errors import InputError
from pbd_robot.geometry import make_T, pose_error, random_rotation


def _random_demo(rng, n=40):
    times = np.cumsum(rng.uniform(0.02, 0.04, n))
    T = np.stack([make_T(random_rotation(rng), rng.normal(0, 0.3, 3)) for _ in range(n)])
    return Demonstration.from_arrays(
        times, T, markers=rng.integers(3, 6, n), residual_m=rng.uniform(0, 1e-3, n),
        reproj_px=rng.uniform(0, 2, n), waypoint=rng.random(n) < 0.2,
        events=[(times[5], "process_on"), (times[30], "process_off")],
        marker_ids=[tuple(range(k)) for k in rng.integers(3, 6, n)],
        metadata={"operator": "test"})


def test_round_trip_keeps_samples_and_hash(tmp_path, rng):
    demo = _random_demo(rng)
    path = save_demo(demo, tmp_path / "d.jsonl")
    back = read_demo(path)
    assert back.dropped == ()
    d = back.demo
    assert len(d) == len(demo)
    np.testing.assert_array_equal(d.times, demo.times)
    for a, b in zip(d.T_cam_tool, demo.T_cam_tool):
        dt, dr = pose_error(a, b)
        assert dt < 1e-12 and dr < 1e-7
    np.testing.assert_array_equal(d.markers, demo.markers)
    np.testing.assert_array_equal(d.waypoint, demo.waypoint)
    np.testing.assert_allclose(d.residual_m, demo.residual_m)
    assert d.events == demo.events
    assert d.marker_ids == demo.marker_ids
    assert d.metadata == {"operator": "test"}
    assert demo_hash(d) == demo_hash(demo)


def test_hash_changes_with_content(rng):
    demo = _random_demo(rng)
    T = demo.T_cam_tool.copy()
    T[7, 0, 3] += 1e-6  # 1 um
    other = Demonstration.from_arrays(demo.times, T, demo.markers, demo.residual_m, demo.reproj_px,
                                      demo.waypoint, demo.events)
    assert demo_hash(other) != demo_hash(demo)
    flags = demo.waypoint.copy()
    flags[3] = not flags[3]
    other = Demonstration.from_arrays(demo.times, demo.T_cam_tool, demo.markers, demo.residual_m,
                                      demo.reproj_px, flags, demo.events)
    assert demo_hash(other) != demo_hash(demo)


def test_recorder_flushes_every_line(tmp_path, rng):
    path = tmp_path / "rec.jsonl"
    with DemoRecorder(path) as rec:
        for i in range(3):
            rec.add(0.1 * i, make_T(random_rotation(rng), rng.normal(size=3)), markers=5,
                    residual_m=1e-4, reproj_px=0.2)
            # readable while recording: every added sample is already in the file
            assert len(read_demo(path).demo) == i + 1
        rec.event(0.25, "process_on")
    assert read_demo(path).demo.events == ((0.25, "process_on"),)
    with pytest.raises(InputError, match="exists"):
        DemoRecorder(path).__enter__()


def test_recorder_rejects_time_going_back(tmp_path):
    with DemoRecorder(tmp_path / "r.jsonl") as rec:
        rec.add(1.0, np.eye(4), markers=5, residual_m=0, reproj_px=0)
        with pytest.raises(InputError, match="sample 1"):
            rec.add(1.0, np.eye(4), markers=5, residual_m=0, reproj_px=0)


def test_truncated_and_corrupt_lines_are_recovered_and_counted(tmp_path, rng):
    demo = _random_demo(rng, n=50)
    path = save_demo(demo, tmp_path / "d.jsonl")
    lines = path.read_text().split("\n")[:-1]
    # line numbers are 1-based; line 1 is the header, events are lines too
    sample_lines = [k for k, l in enumerate(lines, start=1) if '"p"' in l]
    bad = {sample_lines[3]: "{garbage",                                      # not JSON
           sample_lines[10]: lines[sample_lines[10] - 1].replace('"markers":', '"markerz":'),  # missing field
           sample_lines[20]: lines[sample_lines[20] - 1].replace('"q":[', '"q":[7,'),         # 5-element q
           }
    for k, text in bad.items():
        lines[k - 1] = text
    # a crash in the middle of the last sample: no newline, half a line
    text = "\n".join(lines[:-1]) + "\n" + lines[-1][: len(lines[-1]) // 2]
    path.write_text(text)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        loaded = load_demo(path)
    assert any(issubclass(w.category, DemoRecoveryWarning) for w in caught)
    result = read_demo(path)
    dropped_lines = {d.line for d in result.dropped}
    assert dropped_lines == set(bad) | {len(lines)}
    assert len(result.dropped) == 4
    assert "truncated" in [d.reason for d in result.dropped if d.line == len(lines)][0]
    assert len(loaded) == len(demo) - 4
    assert "dropped 4 of" in result.summary(path)
    # the kept samples are the original ones
    kept = np.isin(demo.times, loaded.times)
    assert kept.sum() == len(demo) - 4


def test_header_missing_or_nothing_left_is_an_error(tmp_path):
    p = tmp_path / "a.jsonl"
    p.write_text('{"t": 0, "p": [0,0,0], "q": [0,0,0,1], "markers": 5, "residual_m": 0, "reproj_px": 0}\n')
    with pytest.raises(InputError, match="format must be 'pbd-robot.demo'"):
        read_demo(p)
    p.write_text('{"format": "pbd-robot.demo", "version": 2}\n')
    with pytest.raises(InputError, match="version 2"):
        read_demo(p)
    p.write_text('{"format": "pbd-robot.demo", "version": 1}\n{bad\n')
    with pytest.raises(InputError, match="no valid sample"):
        read_demo(p)
    with pytest.raises(InputError, match="not found"):
        read_demo(tmp_path / "missing.jsonl")


def test_accepts_4x4_pose_lines(tmp_path, rng):
    T = make_T(random_rotation(rng), [0.1, 0.2, 0.3])
    p = tmp_path / "m.jsonl"
    p.write_text(json.dumps({"format": "pbd-robot.demo", "version": 1}) + "\n" +
                 json.dumps({"t": 0.5, "T": T.tolist(), "markers": 4, "residual_m": 1e-4, "reproj_px": 0.5,
                             "waypoint": True}) + "\n")
    d = read_demo(p).demo
    np.testing.assert_allclose(d.T_cam_tool[0], T)
    assert d.waypoint[0]


# --- the demo's replay: where it was asked to run, or an error ---------------------------------

def _demo_replay_inputs(tmp_path):
    from pbd_robot.testing import waypoint_trajectory
    from pbd_robot.dryrun import DryRunSettings, dry_run
    from pbd_robot.kinematics import load_robot
    model = load_robot("ur5e")
    traj = waypoint_trajectory(model, 0.3, seed=1)
    return traj, model, dry_run(traj, DryRunSettings(tracking=False), model)


def test_demo_replay_through_the_standin_never_falls_back(tmp_path, monkeypatch):
    """The stand-in cannot start, or its replay stops: the demo fails (RobotFault, a non-zero
    exit), saying so; it does not replay on SimRobot instead."""
    from pbd_robot.errors import RobotFault
    from pbd_robot.robot.sim import SimRobot
    from pbd_robot.sim.ur_controller import ControllerProcess
    from pbd_robot.standin_demo import DemoSettings, _replay
    traj, model, ok = _demo_replay_inputs(tmp_path)
    sims = []
    monkeypatch.setattr(SimRobot, "__init__", lambda self, *a, **k: sims.append(1) or (_ for _ in ()).throw(
        AssertionError("replayed on SimRobot")))

    def refuse(self):
        raise OSError("address already in use")
    monkeypatch.setattr(ControllerProcess, "start", refuse)
    with pytest.raises(RobotFault, match="stand-in, which did not start: address already in use.*--replay sim"):
        _replay(traj, model, ok, None, DemoSettings(replay="controller"), tmp_path)
    assert sims == []


def test_demo_replay_that_stops_is_an_error(tmp_path, monkeypatch):
    from pbd_robot.errors import RobotFault
    from pbd_robot.robot import sim as sim_module
    from pbd_robot.robot.sim import SimFaults
    from pbd_robot.standin_demo import DemoSettings, _replay
    traj, model, ok = _demo_replay_inputs(tmp_path)
    real = sim_module.SimRobot
    monkeypatch.setattr(sim_module, "SimRobot",
                        lambda *a, **k: real(*a, **{**k, "faults": SimFaults(protective_stop_at_s=0.1)}))
    with pytest.raises(RobotFault, match=r"replay on SimRobot \(PyBullet\) stopped at sample \d+ .*protective stop"):
        _replay(traj, model, ok, None, DemoSettings(replay="sim"), tmp_path)

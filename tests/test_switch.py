"""The switch sphere: the thumb covers it for process on, lifts off for off. The debounce
rule on plain readings; the detector on rendered pairs against the renderer's truth under
every lighting condition; teach end to end with the synthetic operator's thumb: events at
the truth's times and places, none false, the pose unaffected by the extra sphere."""

import numpy as np
import pytest

from pbd_robot.errors import InputError
from pbd_robot.tool import Tool, load_tool, tool_from_dict
from pbd_robot.vision.switch import SwitchConfig, SwitchDetector, SwitchEvents


def test_debounce_needs_n_readings_in_a_row_and_dates_the_change_midway():
    ev = SwitchEvents(("process_on", "process_off"), debounce_frames=3)
    dt = 1 / 30
    # visible, a 2-frame flicker (no event), visible, then covered for good
    seq = [True] * 5 + [False, False] + [True] * 3 + [False, None, False, False] + [False] * 4 + [True] * 3
    out = [(k, e) for k, r in enumerate(seq) if (e := ev.update(k * dt, r)) is not None]
    assert [e[1] for _, e in out] == ["process_on", "process_off"]
    (k_on, (t_on, _)), (k_off, (t_off, _)) = out
    assert k_on == 13 and t_on == pytest.approx((9 + 10) / 2 * dt)     # between the last visible and first covered
    assert k_off == 20 and t_off == pytest.approx((17 + 18) / 2 * dt)
    # undecided frames neither count nor reset; a reading of the current state resets the run
    ev = SwitchEvents(debounce_frames=3)
    assert [ev.update(k, r) for k, r in enumerate([False, None, None, False, True, False, False])] == [None] * 7
    assert ev.update(7.0, False) == (4.5, "process_on")                  # after the reset at 4: 5, 6, 7
    # covered from the first frame: process on at that frame
    ev = SwitchEvents(debounce_frames=2)
    assert ev.update(0.5, False) is None and ev.update(0.6, False) == (0.5, "process_on")
    with pytest.raises(InputError, match="two names"):
        SwitchEvents(("on",))
    with pytest.raises(InputError, match="hidden_below < visible_above"):
        SwitchConfig(visible_above=0.5, hidden_below=0.6)


def test_tool_file_switch_round_trip_and_checks(tmp_path):
    tool = load_tool()
    assert tool.switch is not None and tool.switch.radius_m == pytest.approx(0.004)
    assert tool.check_design() == []
    assert len(tool.P_tool) == 5                                      # the pose model: markers only
    back = tool_from_dict(tool.to_dict(), "t.yaml")
    assert np.allclose(back.switch.center_m, tool.switch.center_m)
    doc = tool.to_dict()
    doc["switch"] = {"radius_m": 0.004}
    with pytest.raises(InputError, match="switch must be a mapping with radius_m and center_m"):
        tool_from_dict(doc, "t.yaml")
    big = Tool(tool.markers, "big", type(tool.switch)(0.0055, tool.switch.center_m))
    assert any("smaller than" in p for p in big.check_design())
    near = Tool(tool.markers, "near", type(tool.switch)(0.004, tool.markers[0].center_m + [0.0, 0.0, 0.013]))
    assert any("from marker 1" in p for p in near.check_design())
    with pytest.raises(InputError, match="no switch sphere"):
        SwitchDetector(None, Tool(tool.markers, "plain"))


@pytest.fixture(scope="module")
def cell():
    from pbd_robot.sim.operator import hole_task
    from pbd_robot.sim.stereo_rig import default_rig
    return default_rig(), load_tool(), hole_task(holes=3, process_by="switch", seed=2)


def test_detector_matches_truth_under_every_lighting(cell):
    """One moving pose per lighting condition, rendered with sensor noise, the thumb on and
    off: every reading is the truth or undecided (never the other state), at least 12 of
    the 13 conditions decide each way, and the scores are clear of the thresholds."""
    from pbd_robot.sim.stereo_rig import LIGHTING_CONDITIONS, Scene, render_stereo
    from pbd_robot.tracker import ToolPose, Tracker
    rig, tool, task = cell
    tracker, det = Tracker(rig, tool), SwitchDetector(rig, tool)
    t_on, t_off = task.thumb[0]
    rng = np.random.default_rng(4)
    decided = {True: 0, False: 0}
    wrong, lows, highs = [], [], []
    for i, (name, light) in enumerate(LIGHTING_CONDITIONS.items()):
        t = t_on + (0.1 + 0.8 * i / len(LIGHTING_CONDITIONS)) * (t_off - t_on)
        T = task.T_cam_tool([t])[0]
        for thumb in (False, True):
            left, right = render_stereo(rig, Scene(T, tool=tool, lighting=light, thumb=thumb), rng, supersample=1)
            pose = tracker.track(left, right, ToolPose(T))
            assert pose.valid, (name, thumb, pose.reason)
            assert np.linalg.norm(pose.T_cam_tool[:3, 3] - T[:3, 3]) < 1.5e-3     # the switch does not disturb the pose
            r = det.read(left, right, pose.T_cam_tool, tracker.last_details)
            if r.visible is None:
                continue
            decided[not thumb] += 1
            if r.visible == thumb:
                wrong.append((name, thumb, r.scores))
            (highs if thumb else lows).append(max(r.scores) if thumb else min(r.scores))
    assert not wrong, wrong
    assert decided[True] >= 12 and decided[False] >= 12, decided
    print(f"switch scores: visible >= {min(lows):.2f}, covered <= {max(highs):.2f}; decided {decided}")
    assert min(lows) >= 0.88 and max(highs) <= 0.68


def test_teach_records_the_thumb_as_process_events_at_their_time_and_place(cell, tmp_path):
    """The synthetic operator covers the switch with the thumb while the tool descends into
    the first hole and lifts it off while the tool comes out again (the first 2.4 s of the
    hole task, kept short for the suite): teach records process_on / process_off within
    half a frame interval of the truth (the tool moving), nothing else, and every pose as
    accurate as without the switch."""
    from dataclasses import replace
    from pbd_robot.demonstration import load_demo
    from pbd_robot.sim.source import SimSource
    from pbd_robot.teach import TeachSettings, teach
    from pbd_robot.tracker import Tracker
    from pbd_robot.vision.switch import SwitchWatch
    rig, tool, task = cell
    assert task.thumb and not task.events            # hole_task(process_by="switch"): the thumb, no pedal
    approach, lift = task.segments[1], task.segments[3]
    assert (approach.kind, lift.kind) == ("move", "move")
    task = replace(task, thumb=((0.55 * (approach.t0_s + approach.t1_s), 0.5 * (lift.t0_s + lift.t1_s)),))
    fps = 15.0
    errors = []
    src = SimSource(task, rig=rig, tool=tool, fps=fps, seed=2, supersample=1, workers=2, duration_s=lift.t1_s + 0.25)
    with src:
        res = teach(src, Tracker(rig, tool), tmp_path / "demo.jsonl", TeachSettings(trigger="none"),
                    switch=SwitchWatch(rig, tool),
                    on_pose=lambda pair, pose: errors.append(np.linalg.norm(pose.T_cam_tool[:3, 3] - pair.truth[:3, 3]))
                    if pose.valid and pair.truth is not None else None)
    assert res.samples >= 0.95 * res.frames
    assert max(errors) < 1.5e-3
    demo = load_demo(res.path)
    assert demo.metadata["switch_events"] == ["process_on", "process_off"]
    assert [n for _, n in demo.events] == ["process_on", "process_off"]          # no false event
    truth = task.thumb[0]
    dt = np.array([t for t, _ in demo.events]) - np.array(truth)
    tip = task.tip_base(np.array([t for t, _ in demo.events])) - task.tip_base(np.array(truth))
    dist = np.linalg.norm(tip, axis=1)
    print(f"switch events vs the thumb: {np.round(dt * 1e3, 1).tolist()} ms, {np.round(dist * 1e3, 2).tolist()} mm "
          f"along the path ({fps:g} fps)")
    assert np.abs(dt).max() <= 0.5 / fps + 1e-6
    assert dist.max() < 3e-3

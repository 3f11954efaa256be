"""``pbd-robot bench switch``: the switch sphere read while teaching, against the truth.

The synthetic operator does the hole task (``holes`` holes; 3 = the first row) and covers
the tool's switch sphere with the thumb from halfway out of the row's first hole to
halfway into its last (:func:`~pbd_robot.sim.operator.hole_task` ``process_by="switch"``),
filmed by the synthetic rig's free-running webcams at ``fps`` under each lighting
condition asked for. ``teach`` records it with :class:`~pbd_robot.vision.switch.SwitchWatch`.
Per condition: the events found against the thumb's truth (time error [ms], and how far
along the drawn path the tool was between the two times [mm]), false events (any other
than one process_on then one process_off), and the frames whose reading was the wrong
state (undecided ones counted apart).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from . import format_table, write_results


def run_one(lighting: str, fps: float, holes: int, seed: int, workers: int = 2) -> dict:
    from ..demonstration import load_demo
    from ..sim.filming import WEBCAMS
    from ..sim.operator import hole_task
    from ..sim.source import SimSource
    from ..sim.stereo_rig import LIGHTING_CONDITIONS, default_rig
    from ..teach import TeachSettings, teach
    from ..tool import load_tool
    from ..tracker import Tracker
    from ..vision.switch import SwitchWatch
    rig, tool = default_rig(), load_tool()
    task = hole_task(holes=holes, process_by="switch", seed=seed)
    watch = SwitchWatch(rig, tool)
    wrong = undecided = 0

    readings = []

    def on_status(status):
        readings.append((status.t_s, None if watch.last is None else watch.last.visible))

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "demo.jsonl"
        with SimSource(task, fps=fps, seed=seed, filming=WEBCAMS, workers=workers,
                       lighting=LIGHTING_CONDITIONS[lighting]) as src:
            res = teach(src, Tracker(rig, tool), out, TeachSettings(trigger="none"), switch=watch, on_status=on_status)
        demo = load_demo(out)
    for t, visible in readings:
        if visible is None:
            undecided += 1
        elif visible == bool(task.thumb_on([t])[0]):
            wrong += 1
    truth = [(task.thumb[0][0], "process_on"), (task.thumb[0][1], "process_off")]
    found = list(demo.events)
    # each true event matched by the nearest found one of its name within 0.5 s; the rest are false
    matched, dt, dist = set(), [], []
    for t_true, name in truth:
        cands = [i for i, (t, n) in enumerate(found) if n == name and abs(t - t_true) <= 0.5 and i not in matched]
        if not cands:
            continue
        i = min(cands, key=lambda i: abs(found[i][0] - t_true))
        matched.add(i)
        dt.append(found[i][0] - t_true)
        dist.append(float(np.linalg.norm(task.tip_base([found[i][0]])[0] - task.tip_base([t_true])[0])))
    return {"lighting": lighting, "frames": res.frames, "samples": res.samples, "events": [list(e) for e in found],
            "truth": [list(e) for e in truth], "events_right": len(matched) == len(truth),
            "false_events": len(found) - len(matched), "time_error_s": dt, "path_error_m": dist,
            "wrong_readings": wrong, "undecided_readings": undecided}


def run(lighting=("office",), fps: float = 30.0, holes: int = 3, seed: int = 0, output=None) -> int:
    from ..errors import InputError
    from ..sim.stereo_rig import LIGHTING_CONDITIONS
    names = list(LIGHTING_CONDITIONS) if list(lighting) == ["all"] else list(lighting)
    unknown = [n for n in names if n not in LIGHTING_CONDITIONS]
    if unknown:
        raise InputError(f"--lighting: unknown condition(s) {', '.join(unknown)} (known: all, "
                         f"{', '.join(LIGHTING_CONDITIONS)})")
    if not 3 <= holes <= 6:
        raise InputError(f"--holes must be in 3..6 (the thumb switches along the first row), got {holes}")
    runs = [run_one(n, fps, holes, seed) for n in names]
    rows = []
    for r in runs:
        dt = ", ".join(f"{x * 1e3:+.1f}" for x in r["time_error_s"]) or "-"
        dd = ", ".join(f"{x * 1e3:.2f}" for x in r["path_error_m"]) or "-"
        rows.append([r["lighting"], f"{r['samples']} / {r['frames']}", "yes" if r["events_right"] else "NO",
                     dt, dd, str(r["false_events"]), f"{r['wrong_readings']} ({r['undecided_readings']})"])
    load = os.getloadavg()[0]
    print(format_table(f"switch sphere while teaching: hole task ({holes} holes), thumb on / off along the first row, "
                       f"{fps:g} fps webcams; load {load:.2f}",
                       ["lighting", "poses / frames", "on, off found", "time error on, off [ms]",
                        "along the path [mm]", "false events", "wrong readings (undecided)"], rows))
    all_dt = [abs(x) for r in runs for x in r["time_error_s"]]
    all_dd = [x for r in runs for x in r["path_error_m"]]
    doc = {"fps": fps, "holes": holes, "seed": seed, "runs": runs, "load_1min": load,
           "max_time_error_s": max(all_dt, default=float("nan")), "max_path_error_m": max(all_dd, default=float("nan")),
           "false_events": sum(r["false_events"] for r in runs),
           "all_right": all(r["events_right"] for r in runs)}
    path = write_results("switch", doc, output)
    print(f"wrote {path}")
    return 0

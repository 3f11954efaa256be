"""Teaching on the station: a recording on the synthetic rig (the CLI's ``teach --source
sim``) with the live view, Mark (the CLI's key trigger) and process on/off (demonstration
events), and the rig's render processes."""

from __future__ import annotations

import threading
import time
from concurrent.futures.process import BrokenProcessPool

from ..errors import InputError, PbdError
from .jobs import Job
from .storage import sha256_file

PROCESS_EVENTS = {True: "process_on", False: "process_off"}
#: pairs the rig renders ahead of the tracker: with every pair tracked, a buffer; when the
#: tracker takes the newest pair, at most one skipped between two it takes, so the
#: recording keeps at least every other pair (15 Hz at the rig's 30 fps: at 7.5 Hz the
#: scripted operator's turns at the holes left the planner's 0.4 mm path tolerance) and the
#: view shows up to twice the tracker's rate
AHEAD = {True: 4, False: 2}
#: the live view's image: each camera at a quarter of its size (1920x1080 -> 480x270; both
#: side by side 960 px wide, more than the page shows them): a quarter of the pixels of half
#: size to draw, encode, send, decode and composite in the page
LIVE_SCALE = 1 / 4


class _Marks:
    """The teach loop's key-trigger interface (``poll()``), fired from the page."""

    def __init__(self):
        self._n = 0
        self._events: list[str] = []
        self._lock = threading.Lock()

    def fire(self) -> None:
        with self._lock:
            self._n += 1

    def poll(self) -> bool:
        with self._lock:
            fired, self._n = self._n > 0, 0
        return fired

    def add_event(self, name: str) -> None:
        with self._lock:
            self._events.append(name)

    def pending_events(self) -> list[str]:
        with self._lock:
            out, self._events = self._events, []
        return out


class Teaching:
    """The teach job of :class:`~pbd_robot.station.service.Station` (a part of it)."""

    def start_teach(self, *, program: str | None = None, mode: str = "continuous", trigger: str = "none",
                    fps: float = 30.0, seed: int = 0, max_duration_s: float | None = None,
                    holes: int | None = None, supersample: int = 2, every_pair: bool = True) -> Job:
        from ..teach import TeachSettings
        settings = TeachSettings(mode=mode, trigger=trigger, max_duration_s=max_duration_s)
        if not fps > 0:
            raise InputError(f"fps must be positive, got {fps}")
        if holes is not None and not 1 <= holes <= 8:
            raise InputError(f"the synthetic operator's task has 1..8 holes, got {holes}")
        if supersample not in (1, 2):
            raise InputError(f"supersample must be 1 or 2, got {supersample}")
        marks = _Marks()
        job = self._start("teach", self._teach, program, settings, float(fps), int(seed), holes, int(supersample),
                          bool(every_pair), marks)
        self._marks = marks      # marks and process switches count from the moment the job exists
        return job

    def mark(self) -> None:
        m = self._marks
        if m is None:
            raise InputError("not teaching: nothing to mark")
        m.fire()

    def process(self, on: bool) -> str:
        m = self._marks
        if m is None:
            raise InputError("not teaching: no process to switch")
        name = PROCESS_EVENTS[bool(on)]
        m.add_event(name)
        return name

    def _teach(self, job: Job, program, settings, fps: float, seed: int, holes: int | None, supersample: int,
               every_pair: bool, marks: _Marks) -> dict:
        from ..handeye_files import load_handeye
        from ..kinematics import load_robot
        from ..sim.operator import hole_task
        from ..preview import PreviewWriter
        from ..teach import teach
        from ..tool import load_tool
        from ..vision.camera import load_stereo
        from ..sim.source import SimSource
        from .live import LiveFeed, LiveView, ReachLight

        rig = load_stereo(self.cell_file("stereo"))
        tool = load_tool(self.cell_file("tool"))
        he = load_handeye(self.cell_file("handeye"))
        model = load_robot("ur5e")
        if he.T_flange_tool is not None:
            model = model.with_tcp(he.T_flange_tool)
        light = ReachLight(model, he.T_base_cam)
        pid = self.new_program(program)
        folder = self.program_folder(pid)
        path = self.store.next_name(folder, "demo", ".jsonl")
        did = self.store.execute("INSERT INTO demonstrations (program_id, path, state, created_s) "
                                 "VALUES (?, ?, 'recording', ?)", (pid, self.store.rel(path), time.time()))
        job.result = {"program_id": pid, "demonstration_id": did}
        drawer = PreviewWriter(self.store.path("programs", str(pid)), rig, tool, scale=LIVE_SCALE)
        live = LiveView(drawer.render)
        self.live = live
        self._teach_path = []
        tracker = self.tracker()
        source = LiveFeed(SimSource(hole_task(seed=seed, holes=holes), fps=fps, seed=seed, workers=self.sim_workers,
                                    executor=self.render_pool(), supersample=supersample, fast_noise=True), live,
                          self._stop, every_pair=every_pair, ahead=AHEAD[every_pair])
        seen: dict = {}
        path_batch: list[list[float]] = []

        def on_pose(pair, pose):
            seen["pair"], seen["pose"] = pair, pose

        def on_status(s):
            pose = seen.get("pose")
            valid = pose is not None and pose.valid
            reach = light(s.t_s, pose.T_cam_tool if valid else None)
            tip = None
            if valid:
                tip = (he.T_base_cam @ pose.T_cam_tool)[:3, 3]
                drawer.add_tip(pose.T_cam_tool[:3, 3])
                path_batch.append([round(float(x), 5) for x in tip])
                self._teach_path.append(path_batch[-1])
            meta = {"t_s": s.t_s, "index": s.index, "fps": s.fps, "valid": s.valid, "markers": s.markers,
                    "residual_mm": s.residual_m * 1e3, "reproj_px": s.reproj_px, "reason": s.reason,
                    "samples": s.samples, "events": s.events, "waypoints": s.waypoints, "lost_s": s.lost_s,
                    "tip_base_mm": None if tip is None else [float(x * 1e3) for x in tip],
                    "reach": reach.state, "reach_reason": reach.reason, "read_unix_s": source.read_unix_s,
                    "skipped_pairs": source.overruns}
            live.publish_track(seen["pair"], pose, tracker.last_details, s.line(), meta)
            if len(path_batch) >= 3 or not valid:
                self.hub.publish({"type": "teach", "status": meta, "path_add": list(path_batch)})
                path_batch.clear()

        try:
            with source:
                result = teach(source, tracker, path, settings, metadata={"station_program": pid},
                               key_trigger=marks, named_events=marks.pending_events, on_pose=on_pose,
                               on_status=on_status, on_message=lambda t: self.hub.publish({"type": "message",
                                                                                          "text": t}))
        except BaseException as e:
            self.store.execute("UPDATE demonstrations SET state = 'interrupted' WHERE id = ?", (did,))
            if isinstance(e, BrokenProcessPool):       # a render process died: fresh ones next time
                self._close_render_pool()
            raise
        finally:
            self._marks = None
            live.close()
        stopped = self._stop.is_set()
        stopped_by = "stopped on the station" if stopped and result.stopped_by == "end of source" else result.stopped_by
        state = "complete" if result.samples else "interrupted"
        sha = sha256_file(path) if path.is_file() else None
        self.store.execute("UPDATE demonstrations SET state = ?, samples = ?, sha256 = ? WHERE id = ?",
                           (state, result.samples, sha, did))
        if result.samples == 0:
            raise InputError("no pose was recorded (the tool was never tracked)")
        return {"program_id": pid, "demonstration_id": did, "file": path.name, "samples": result.samples,
                "frames": result.frames, "skipped_frames": result.late_frames, "events": result.events,
                "waypoints": result.waypoints,
                "duration_s": result.duration_s, "stopped_by": stopped_by, "summary": result.summary()}

    def tracker(self):
        """The cell's :class:`~pbd_robot.tracker.Tracker`, made once per version of its
        stereo and tool files and kept (its ray lookups take seconds to build; its only
        state, ``last_details``, is renewed by every pair it tracks)."""
        from ..tool import load_tool
        from ..tracker import Tracker
        from ..vision.camera import load_stereo
        key = (self.cell_file("stereo"), self.cell_file("tool"))
        with self._tracker_lock:
            if self._tracker is None or self._tracker[0] != key:
                self._tracker = (key, Tracker(load_stereo(key[0]), load_tool(key[1])))
            return self._tracker[1]

    def warm_up(self) -> None:
        """Start what the first recording needs, so that it does not wait: the render
        processes, and the tracker in a thread of its own (a calibration that does not
        read fails the recording later, with its message). :meth:`close` waits for it:
        OpenCV aborts the process when it exits under a thread still working in it."""
        self.render_pool()

        def make():
            try:
                self.tracker()
            except PbdError:
                pass
        self._warming = threading.Thread(target=make, name="station-warm-up")
        self._warming.start()

    def render_pool(self):
        """The synthetic rig's render processes, started once (``pbd-robot serve`` starts
        them with the station, else the first recording does) and kept for the next
        recordings; None with ``sim_workers=0``. Each imports the renderer at once, so the
        first recording does not wait for a fresh interpreter's imports.

        Fresh interpreters, not forks: a forked worker inherits every socket the station
        has open at that moment, the page's idle keep-alive connections among them. When the
        server then closes such a connection (after 5 s idle) the worker still holds it
        open, so the browser sees no close, sends its next request on it, and nobody reads
        it: the page's requests hung until the recording ended and the workers with it."""
        from ..sim.source import process_pool, warm_up
        with self._lock:
            if self._render_pool is None:
                self._render_pool = process_pool(self.sim_workers, inherit=False)
                for _ in range(self.sim_workers):
                    self._render_pool.submit(warm_up)
            return self._render_pool

    def _close_render_pool(self) -> None:
        with self._lock:
            pool, self._render_pool = self._render_pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    def teach_path(self) -> list:
        return list(self._teach_path)

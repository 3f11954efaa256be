"""The station: one state machine over the library's stages, with jobs, storage and live
streams. The web layer (:mod:`pbd_robot.station.app`) converts requests and calls this;
this calls the same library functions as the CLI's commands:

- teach: :func:`pbd_robot.teach.teach` on the synthetic rig (the CLI's ``--source sim``)
  with :class:`~pbd_robot.tracker.Tracker`; Stop ends the recording, Mark is the CLI's
  key trigger, process on/off are demonstration events (``process_on`` / ``process_off``);
- plan: :func:`pbd_robot.planning.plan_demonstration` with :class:`PlanOptions` (the
  options and defaults of ``pbd-robot plan``);
- dry run: :func:`pbd_robot.dryrun.dry_run`;
- replay: :func:`pbd_robot.replay.prepare_replay` and :func:`~pbd_robot.replay.run_replay`
  (``pbd-robot replay``), with the stream's stop and speed-override hooks.

States: ``idle`` -> ``teaching`` -> ``idle`` ... ``planning``, ``rehearsing``,
``replaying``: one job at a time; each job has an id, progress events and a result.
A replay on a real arm (``ur://``) needs a confirmation that names the robot, the
trajectory's hash and the approach, and keep-alives: the page (or script) must send one
at least every :data:`KEEPALIVE_S`, or the arm is stopped.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import threading
import time
import traceback
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np

from ..errors import InputError, PbdError
from .storage import Store, safe_name, settings_json, sha256_file

KEEPALIVE_S = 0.2
CELL_KINDS = {"stereo": "stereo.yaml", "tool": "tool.yaml", "handeye": "handeye.yaml", "cell": "cell.yaml"}
UPLOAD_LIMITS = {"stereo": 1 << 20, "tool": 1 << 20, "handeye": 1 << 20, "cell": 1 << 20,
                 "demonstration": 64 << 20}
PROCESS_EVENTS = {True: "process_on", False: "process_off"}
PATH_POINTS_MAX = 4000          # points of a path sent to the page


class Busy(PbdError):
    """Another job is running."""


class EventHub:
    """Fan-out of JSON-able messages from any thread to asyncio subscribers (WebSockets)."""

    def __init__(self):
        self._subs: list[tuple[object, object]] = []      # (loop, asyncio.Queue)
        self._lock = threading.Lock()

    def subscribe(self, loop, queue) -> None:
        with self._lock:
            self._subs.append((loop, queue))

    def unsubscribe(self, queue) -> None:
        with self._lock:
            self._subs = [s for s in self._subs if s[1] is not queue]

    def publish(self, msg: dict) -> None:
        with self._lock:
            subs = list(self._subs)
        for loop, q in subs:
            try:
                loop.call_soon_threadsafe(_put_drop_oldest, q, msg)
            except RuntimeError:        # loop closed
                self.unsubscribe(q)


def _put_drop_oldest(q, msg) -> None:
    import asyncio
    try:
        q.put_nowait(msg)
    except asyncio.QueueFull:
        try:
            q.get_nowait()
        except asyncio.QueueEmpty:
            pass
        q.put_nowait(msg)


@dataclasses.dataclass
class Job:
    id: int
    kind: str
    state: str = "running"          # running | done | failed | stopped
    result: dict = dataclasses.field(default_factory=dict)
    error: str = ""
    started_unix_s: float = dataclasses.field(default_factory=time.time)
    ended_unix_s: float | None = None
    done: threading.Event = dataclasses.field(default_factory=threading.Event)

    def view(self) -> dict:
        return {"id": self.id, "kind": self.kind, "state": self.state, "result": self.result, "error": self.error,
                "started_unix_s": self.started_unix_s, "ended_unix_s": self.ended_unix_s}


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


class _Watched:
    """A connected Robot, paced on the wall clock if it is simulated (its servo returns
    when the period's wall time is over, as a real controller's does), whose ``stop``
    calls are timed (monotonic [s]) for the stop-latency figures."""

    def __init__(self, robot, pace: bool):
        self._robot = robot
        self._pace = pace
        self._next = None
        self.servos = 0                            # servo calls (control periods streamed) so far
        self.move_ended_s = 0.0                    # when the last move_joint (the approach) ended (monotonic)
        self.stop_calls: list[tuple[float, int]] = []   # (monotonic [s], servo calls before it)

    def __getattr__(self, name):
        return getattr(self._robot, name)

    def servo(self, q) -> None:
        self._robot.servo(q)
        self.servos += 1
        if self._pace:
            now = time.monotonic()
            self._next = now + self._robot.period_s if self._next is None else self._next + self._robot.period_s
            if self._next > now:
                time.sleep(self._next - now)
            elif now - self._next > 0.1:       # far behind (machine paused): restart the schedule
                self._next = now

    def move_joint(self, q, speed: float, acceleration: float, should_stop=None) -> str:
        """The approach; a stop ``should_stop`` asks for stops the arm inside the move, in
        that period: it is timed here."""
        def asked() -> str:
            why = should_stop() if should_stop is not None else ""
            if why:
                self.stop_calls.append((time.monotonic(), self.servos))
            return why
        self._next = None
        try:
            return self._robot.move_joint(q, speed, acceleration, should_stop=asked)
        finally:
            self.move_ended_s = time.monotonic()

    def stop(self) -> None:
        self.stop_calls.append((time.monotonic(), self.servos))
        self._robot.stop()


class Station:
    """The operator's station over the files and database in ``store``.

    cell : the cell whose calibration files are used (created from the shipped defaults
    when missing); sim_workers : render processes of the synthetic rig
    """

    def __init__(self, store: Store, cell: str = "default", sim_workers: int = 2):
        self.store = store
        self.cell = safe_name(cell, "cell name")
        self.sim_workers = int(sim_workers)
        self.hub = EventHub()
        self._lock = threading.RLock()
        self._jobs: dict[int, Job] = {}
        self._job: Job | None = None
        self._next_job = 1
        self._stop = threading.Event()
        self._stop_reason = ""
        self._stop_requested_s: float | None = None
        self._stop_requested_servos: int | None = None
        self._watched: _Watched | None = None     # the robot of the running replay
        self._marks: _Marks | None = None
        self._override = 1.0
        self._keepalive_s = time.monotonic()
        self._deadman = False
        self._teach_path: list[list[float]] = []
        self.live = None
        self.progress: dict | None = None      # the newest replay progress message
        self._render_pool = None               # the synthetic rig's render processes (made at the first teach)
        self._seed_cell()

    # ------------------------------------------------------------------ cell files
    def _seed_cell(self) -> None:
        from ..resources import default_file
        for kind, fname in CELL_KINDS.items():
            if self.store.cell_file(self.cell, kind) is None:
                folder = self.store.path("cells", self.cell)
                folder.mkdir(parents=True, exist_ok=True)
                dst = self.store.next_name(folder, kind, ".yaml")
                shutil.copyfile(default_file("calib", fname), dst)
                self.store.add_cell_file(self.cell, kind, dst)

    def cell_file(self, kind: str) -> str:
        row = self.store.cell_file(self.cell, kind)
        if row is None:
            raise InputError(f"cell {self.cell!r} has no {kind} file")
        return row["file"]

    def upload_cell_file(self, kind: str, data: bytes) -> dict:
        """Store a new version of the cell's ``kind`` file after reading it with the CLI's reader."""
        if kind not in CELL_KINDS:
            raise InputError(f"cell file kind must be one of {', '.join(CELL_KINDS)}, got {kind!r}")
        folder = self.store.path("cells", self.cell)
        final = self.store.next_name(folder, kind, ".yaml")
        self._validated_write(data, final, kind)
        return self.store.add_cell_file(self.cell, kind, final)

    def _validated_write(self, data: bytes, final: Path, kind: str) -> None:
        limit = UPLOAD_LIMITS[kind]
        if len(data) > limit:
            raise InputError(f"{kind} file of {len(data)} bytes is over the limit of {limit} bytes")
        tmp = final.with_name(f".upload-{final.name}")
        tmp.write_bytes(data)
        try:
            _READERS[kind](tmp)
        except PbdError as e:
            tmp.unlink(missing_ok=True)
            raise InputError(str(e).replace(str(tmp), f"uploaded {kind} file")) from None
        except Exception as e:                # a reader's own parse error
            tmp.unlink(missing_ok=True)
            raise InputError(f"uploaded {kind} file: cannot be read ({type(e).__name__}: {e})") from None
        tmp.replace(final)

    # ------------------------------------------------------------------ programs
    def new_program(self, name: str | None = None) -> int:
        n = self.store.one("SELECT COUNT(*) AS n FROM programs")["n"] + 1
        name = safe_name(name, "program name") if name else f"program-{n}"
        pid = self.store.execute("INSERT INTO programs (name, cell, created_s) VALUES (?, ?, ?)",
                                 (name, self.cell, time.time()))
        self.store.path("programs", str(pid)).mkdir(parents=True, exist_ok=True)
        return pid

    def program_folder(self, pid: int) -> Path:
        if self.store.one("SELECT id FROM programs WHERE id = ?", (int(pid),)) is None:
            raise InputError(f"no program {pid}")
        return self.store.path("programs", str(int(pid)))

    def upload_demonstration(self, pid: int, data: bytes) -> dict:
        from ..demonstration import read_demo
        folder = self.program_folder(pid)
        final = self.store.next_name(folder, "demo", ".jsonl")
        self._validated_write(data, final, "demonstration")
        n = len(read_demo(final).demo)
        did = self.store.execute("INSERT INTO demonstrations (program_id, path, sha256, state, samples, created_s) "
                                 "VALUES (?, ?, ?, 'complete', ?, ?)",
                                 (pid, self.store.rel(final), sha256_file(final), n, time.time()))
        return self.demonstration(did)

    def file_of(self, pid: int, name: str) -> Path:
        """A file of program ``pid`` by its name (never outside the program's folder)."""
        folder = self.program_folder(pid)
        p = self.store.path("programs", str(int(pid)), safe_name(name, "file name"))
        if p.parent != folder or not p.is_file():
            raise InputError(f"program {pid} has no file {name!r}")
        return p

    def demonstration(self, did: int) -> dict:
        row = self.store.one("SELECT * FROM demonstrations WHERE id = ?", (int(did),))
        if row is None:
            raise InputError(f"no demonstration {did}")
        return row

    def trajectory_row(self, tid: int) -> dict:
        row = self.store.one("SELECT * FROM trajectories WHERE id = ?", (int(tid),))
        if row is None:
            raise InputError(f"no trajectory {tid}")
        return row

    def dry_run_row(self, rid: int) -> dict:
        row = self.store.one("SELECT * FROM dry_runs WHERE id = ?", (int(rid),))
        if row is None:
            raise InputError(f"no dry run {rid}")
        return row

    def run_row(self, rid: int) -> dict:
        row = self.store.one("SELECT * FROM runs WHERE id = ?", (int(rid),))
        if row is None:
            raise InputError(f"no run {rid}")
        return row

    # ------------------------------------------------------------------ jobs
    def _start(self, kind: str, work, *args) -> Job:
        with self._lock:
            if self._job is not None and self._job.state == "running":
                raise Busy(f"the station is busy ({self._job.kind}, job {self._job.id}); stop it or wait")
            job = Job(self._next_job, kind)
            self._next_job += 1
            self._jobs[job.id] = job
            self._job = job
            self._stop.clear()
            self._stop_reason = ""
            self._stop_requested_s = None
            self._stop_requested_servos = None
        self.hub.publish({"type": "job", "job": job.view()})
        threading.Thread(target=self._run_job, args=(job, work, args), name=f"station-{kind}-{job.id}",
                         daemon=True).start()
        return job

    def _run_job(self, job: Job, work, args) -> None:
        try:
            job.result = work(job, *args) or {}
            job.state = "stopped" if job.result.get("stopped") else "done"
        except PbdError as e:
            job.state, job.error = "failed", str(e)
        except Exception as e:          # a bug: the operator still gets one line
            job.state, job.error = "failed", f"internal error: {type(e).__name__}: {e}"
            traceback.print_exc()
        finally:
            job.ended_unix_s = time.time()
            job.done.set()
            self.hub.publish({"type": "job", "job": job.view()})
            self.hub.publish({"type": "status", "status": self.status()})

    def job(self, jid: int) -> Job:
        j = self._jobs.get(int(jid))
        if j is None:
            raise InputError(f"no job {jid}")
        return j

    def status(self) -> dict:
        j = self._job
        last = lambda table: self.store.one(f"SELECT * FROM {table} ORDER BY id DESC LIMIT 1")  # noqa: E731
        return {"state": j.kind if (j is not None and j.state == "running") else "idle",
                "job": None if j is None else j.view(), "cell": self.cell, "override": self._override,
                "progress": self.progress,
                "last": {"demonstration": last("demonstrations"), "trajectory": last("trajectories"),
                         "dry_run": last("dry_runs"), "run": last("runs")}}

    def stop(self, reason: str = "Stop pressed on the station") -> dict:
        """Stop whatever runs: the recording ends, the arm stops within one control period."""
        t = time.monotonic()
        w = self._watched
        with self._lock:
            if not self._stop.is_set():
                self._stop_requested_s = t
                self._stop_requested_servos = None if w is None else w.servos
                self._stop_reason = reason
                self._stop.set()
            j = self._job
        return {"stopping": None if j is None or j.state != "running" else j.view()}

    def keepalive(self) -> None:
        self._keepalive_s = time.monotonic()

    def connection_lost(self) -> None:
        """The page's event connection closed: during a replay on a real arm that is a stop."""
        if self._deadman:
            self.stop("the page's connection was lost during a replay on a real arm")

    def set_override(self, value: float) -> float:
        if not (0.05 <= float(value) <= 1.0):
            raise InputError(f"speed override must be within 0.05..1, got {value}")
        self._override = float(value)
        self.hub.publish({"type": "override", "value": self._override})
        return self._override

    # ------------------------------------------------------------------ teach
    def start_teach(self, *, program: str | None = None, mode: str = "continuous", trigger: str = "none",
                    fps: float = 30.0, seed: int = 0, max_duration_s: float | None = None,
                    holes: int | None = None, supersample: int = 2) -> Job:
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
                          marks)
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
               marks: _Marks) -> dict:
        from ..handeye_files import load_handeye
        from ..kinematics import load_robot
        from ..sim.operator import hole_task
        from ..teach import PreviewWriter, teach
        from ..tool import load_tool
        from ..tracker import Tracker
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
        drawer = PreviewWriter(self.store.path("programs", str(pid)), rig, tool)
        live = LiveView(drawer.render)
        self.live = live
        self._teach_path = []
        tracker = Tracker(rig, tool)
        source = LiveFeed(SimSource(hole_task(seed=seed, holes=holes), fps=fps, seed=seed, workers=self.sim_workers,
                                    executor=self.render_pool(), supersample=supersample), live, self._stop,
                          every_pair=True)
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
                    "reach": reach.state, "reach_reason": reach.reason, "read_unix_s": source.read_unix_s}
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

    def render_pool(self):
        """The synthetic rig's render processes, started at the first recording and kept for
        the next ones; None with ``sim_workers=0``.

        Fresh interpreters, not forks: a forked worker inherits every socket the station
        has open at that moment, the page's idle keep-alive connections among them. When the
        server then closes such a connection (after 5 s idle) the worker still holds it
        open, so the browser sees no close, sends its next request on it, and nobody reads
        it: the page's requests hung until the recording ended and the workers with it."""
        from ..sim.source import process_pool
        with self._lock:
            if self._render_pool is None:
                self._render_pool = process_pool(self.sim_workers, inherit=False)
            return self._render_pool

    def _close_render_pool(self) -> None:
        with self._lock:
            pool, self._render_pool = self._render_pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    def teach_path(self) -> list:
        return list(self._teach_path)

    # ------------------------------------------------------------------ plan
    def start_plan(self, demonstration_id: int, options) -> Job:
        self.demonstration(demonstration_id)
        return self._start("plan", self._plan, int(demonstration_id), options)

    def _plan(self, job: Job, did: int, options) -> dict:
        from ..demonstration import read_demo
        from ..export import save_trajectory
        from ..planning import plan_demonstration
        row = self.demonstration(did)
        read = read_demo(self.store.root / row["path"])
        notes: list[str] = []
        result = plan_demonstration(read.demo, options, self.cell_file("handeye"), self.cell_file("cell"),
                                    where=row["path"], on_message=notes.append)
        folder = self.program_folder(row["program_id"])
        path = self.store.next_name(folder, "traj", ".json")
        traj = result.trajectory
        save_trajectory(traj, path)
        tid = self.store.execute(
            "INSERT INTO trajectories (program_id, demonstration_id, path, trajectory_hash, settings, duration_s, "
            "created_s) VALUES (?, ?, ?, ?, ?, ?, ?)",
            (row["program_id"], did, self.store.rel(path), traj.trajectory_hash,
             settings_json(dataclasses.asdict(options)), traj.duration_s, time.time()))
        return {"trajectory_id": tid, "file": path.name, "trajectory_hash": traj.trajectory_hash,
                "duration_s": traj.duration_s, "samples": len(traj), "summary": result.summary(),
                "reachability": result.reachability.summary(), "dropped_lines": len(read.dropped), "notes": notes}

    # ------------------------------------------------------------------ dry run
    def dry_run_settings(self, tracking_tolerance_mm: float = 1.0, tcp_speed_mm_s: float | None = None):
        from ..dryrun import DryRunSettings, load_cell_or_default
        if not tracking_tolerance_mm > 0:
            raise InputError(f"tracking tolerance must be positive, got {tracking_tolerance_mm} mm")
        if tcp_speed_mm_s is not None and not tcp_speed_mm_s > 0:
            raise InputError(f"TCP speed limit must be positive, got {tcp_speed_mm_s} mm/s")
        return DryRunSettings(cell=load_cell_or_default(self.cell_file("cell")),
                              tracking_tolerance_m=tracking_tolerance_mm * 1e-3,
                              tcp_speed_max_m_s=None if tcp_speed_mm_s is None else tcp_speed_mm_s * 1e-3)

    def start_dry_run(self, trajectory_id: int, **settings) -> Job:
        self.trajectory_row(trajectory_id)
        return self._start("dry_run", self._dry_run, int(trajectory_id), self.dry_run_settings(**settings))

    def _dry_run(self, job: Job, tid: int, settings) -> dict:
        from ..dryrun import dry_run, report_path, save_report
        from ..export import load_trajectory
        row = self.trajectory_row(tid)
        path = self.store.root / row["path"]
        traj = load_trajectory(path)
        report = dry_run(traj, settings)
        rpath = save_report(report, report_path(path))
        rid = self._record_dry_run(tid, report, rpath)
        return {"dry_run_id": rid, "passed": report.passed, "summary": report.summary(),
                "trajectory_id": tid, "file": Path(rpath).name}

    def _record_dry_run(self, tid: int, report, rpath) -> int:
        return self.store.execute(
            "INSERT INTO dry_runs (trajectory_id, trajectory_hash, passed, report_path, summary, created_s) "
            "VALUES (?, ?, ?, ?, ?, ?)", (tid, report.trajectory_hash, int(report.passed), self.store.rel(Path(rpath)),
                                          report.summary(), time.time()))

    # ------------------------------------------------------------------ replay
    def replay_confirmation(self, trajectory_id: int, robot: str, speed: float = 1.0) -> dict:
        """What the operator must confirm before a replay on a real arm."""
        from ..export import load_trajectory
        from ..robot import parse_address
        from ..robot.approach import APPROACH_SPEED_RAD_S
        parse_address(robot)
        row = self.trajectory_row(trajectory_id)
        traj = load_trajectory(self.store.root / row["path"])
        return {"robot": robot, "trajectory_id": int(trajectory_id), "trajectory_hash": traj.trajectory_hash,
                "duration_s": traj.duration_s / speed, "speed": speed,
                "approach": {"to_q_rad": [float(x) for x in traj.q[0]], "speed_rad_s": APPROACH_SPEED_RAD_S,
                             "text": f"the arm first moves from where it is to the first sample at "
                                     f"{APPROACH_SPEED_RAD_S} rad/s (joint move)"}}

    def start_replay(self, trajectory_id: int, robot: str = "sim", speed: float = 1.0, confirm: dict | None = None,
                     stall_limit_ms: float | None = None, watchdog_ms: float = 100.0, **settings) -> Job:
        from ..robot import parse_address
        kind, _ = parse_address(robot)
        if not (0 < speed <= 1):
            raise InputError(f"speed must be in (0, 1], got {speed}")
        if stall_limit_ms is not None and not stall_limit_ms > 0:
            raise InputError(f"stall limit must be positive, got {stall_limit_ms} ms")
        from ..robot.ur import URSettings
        if not watchdog_ms > 0:
            raise InputError(f"watchdog must be positive, got {watchdog_ms} ms")
        ur_settings = URSettings(watchdog_s=watchdog_ms * 1e-3)
        row = self.trajectory_row(trajectory_id)
        if kind != "sim":
            need = self.replay_confirmation(trajectory_id, robot, speed)
            if not confirm or confirm.get("robot") != robot or confirm.get("trajectory_hash") != row["trajectory_hash"] \
                    or not confirm.get("approach"):
                raise InputError(f"a replay on {robot} needs the operator's confirmation naming the robot, the "
                                 f"trajectory {row['trajectory_hash'][:12]} and the approach "
                                 f"(confirm: {{robot, trajectory_hash, approach: true}}); {need['approach']['text']}")
        self.progress = None
        return self._start("replay", self._replay, int(trajectory_id), robot, float(speed),
                           None if stall_limit_ms is None else stall_limit_ms * 1e-3, ur_settings,
                           self.dry_run_settings(**settings))

    def _replay(self, job: Job, tid: int, address: str, speed: float, stall_s, ur_settings, settings) -> dict:
        from ..dryrun import dry_run, save_report
        from ..export import load_trajectory
        from ..replay import prepare_replay, run_replay
        from ..robot import parse_address, save_execution
        kind, _ = parse_address(address)
        row = self.trajectory_row(tid)
        tpath = self.store.root / row["path"]
        traj = load_trajectory(tpath)
        self.hub.publish({"type": "replay", "phase": "rehearsing", "trajectory_id": tid})
        prep = prepare_replay(traj, settings, address=address, where=row["path"], speed=speed)
        for note in prep.notes:
            self.hub.publish({"type": "message", "text": note})
        folder = tpath.parent
        run_path = self.store.next_name(folder, "run", ".executed.csv")
        stem = run_path.name[:-len(".executed.csv")]
        if prep.streamed is traj:
            from ..dryrun import report_path
            rpath = save_report(prep.report, report_path(tpath))
        else:
            rpath = save_report(prep.report, folder / f"{stem}.dryrun.json")
        dry_id = self._record_dry_run(tid, prep.report, rpath)
        if not prep.report.passed:
            raise InputError(f"dry run failed ({prep.report.first}); the arm was not moved")
        rid = self.store.execute(
            "INSERT INTO runs (trajectory_id, trajectory_hash, robot, speed, started_s, state, dry_run_id) "
            "VALUES (?, ?, ?, ?, ?, 'running', ?)", (tid, prep.streamed.trajectory_hash, address, speed, time.time(),
                                                     dry_id))
        job.result = {"run_id": rid, "trajectory_id": tid}
        streamed = prep.streamed
        n = len(streamed)
        every = max(1, int(round(0.02 / streamed.period_s)))
        watched: dict = {}
        self._deadman = kind != "sim"
        self._keepalive_s = time.monotonic()
        self.progress = None
        self._override = 1.0

        def on_period(k, t, dev):
            if k % every == 0 or k == n - 1:
                robot = watched["robot"]
                q = robot.joint_positions()
                self.progress = {"type": "replay", "phase": "streaming", "run_id": rid, "sample": k, "samples": n,
                                 "t_s": t, "duration_s": streamed.duration_s, "deviation_mm": dev * 1e3,
                                 "q_rad": [float(x) for x in q], "override": self._override,
                                 "links_m": link_points(prep.model, q),
                                 "tcp_m": [round(float(x), 5) for x in robot.tcp_pose()[:3, 3]]}
                self.hub.publish(self.progress)

        armed: list[float] = []           # [since when the dead-man counts, when it was last asked]

        def should_stop() -> str:
            if self._stop.is_set():
                return self._stop_reason or "stopped on the station"
            now = time.monotonic()
            if not armed or now - armed[1] > 0.05:
                # the first question, or this process itself was held up (connecting, a ur_rtde call
                # holding the GIL, the machine pausing us): the page's keep-alives may be waiting
                # unread, so its silence is counted from now on
                armed[:] = [now, now]
            armed[1] = now
            # nor is the approach: move_joint blocks (and ur_rtde holds the GIL), the page's
            # keep-alives wait unread; the dead-man counts again from its end
            w = watched.get("robot")
            since = max(self._keepalive_s, armed[0], w.move_ended_s if w is not None else 0.0)
            if self._deadman and now - since > KEEPALIVE_S:
                self.stop(f"no keep-alive from the page for over {KEEPALIVE_S * 1e3:.0f} ms (page closed or "
                          f"connection lost)")
                return self._stop_reason
            return ""

        def wrap(robot):
            watched["robot"] = self._watched = w = _Watched(robot, pace=kind == "sim")
            return w

        self.hub.publish({"type": "replay", "phase": "streaming", "run_id": rid, "sample": 0, "samples": n,
                          "t_s": 0.0, "duration_s": streamed.duration_s})
        from ..process import load_process_map
        safe = {o.name: v for o, v in load_process_map(self.cell_file("cell")).safe.items()}
        try:
            out = run_replay(prep, address, cell=settings.cell, ur_settings=ur_settings, stall_timeout_s=stall_s,
                             on_period=on_period, safe_outputs=safe,
                             rehearse=lambda approach: dry_run(approach, settings, prep.model),
                             should_stop=should_stop, speed_scale=lambda: self._override, wrap=wrap,
                             on_message=lambda t: self.hub.publish({"type": "message", "text": t}))
        except BaseException as e:
            self.store.execute("UPDATE runs SET state = 'fault', ended_s = ?, cause = ? WHERE id = ?",
                               (time.time(), f"{type(e).__name__}: {e}", rid))
            raise
        finally:
            self._deadman = False
            self._watched = None
        res = out.execution
        save_execution(res, streamed, run_path)
        stop_latency = stop_periods = None
        w = watched.get("robot")
        if self._stop_requested_s is not None and w is not None and w.stop_calls:
            after = [(t, n) for t, n in w.stop_calls if t >= self._stop_requested_s]
            if after:
                stop_latency = after[0][0] - self._stop_requested_s
                if self._stop_requested_servos is not None:
                    stop_periods = after[0][1] - self._stop_requested_servos
        if res.completed:
            state = "completed"
        elif self._stop.is_set():
            state = "stopped"
        else:
            state = "fault"
        self.store.execute("UPDATE runs SET state = ?, ended_s = ?, cause = ?, executed_path = ?, summary = ? "
                           "WHERE id = ?", (state, time.time(), res.cause, self.store.rel(run_path), res.summary(),
                                            rid))
        return {"run_id": rid, "state": state, "completed": res.completed, "cause": res.cause,
                "stopped_at": out.stopped_at, "summary": res.summary(), "file": run_path.name,
                "stop_latency_ms": None if stop_latency is None else stop_latency * 1e3,
                "stop_periods": stop_periods,
                # on this computer's monotonic clock [s], for tests and benches in other processes
                "stop_requested_monotonic_s": self._stop_requested_s,
                "stop_called_monotonic_s": w.stop_calls[0][0] if w is not None and w.stop_calls else None,
                "last_keepalive_monotonic_s": self._keepalive_s,
                "period_ms": streamed.period_s * 1e3, "stopped": state == "stopped"}

    # ------------------------------------------------------------------ data for the page
    def trajectory_view(self, tid: int) -> dict:
        """Planned path, joints and speeds (decimated) and the taught path, in the base frame."""
        from ..demonstration import read_demo
        from ..export import load_trajectory
        from ..handeye_files import load_handeye
        row = self.trajectory_row(tid)
        traj = load_trajectory(self.store.root / row["path"])
        step = max(1, len(traj) // 1500)
        idx = np.r_[np.arange(0, len(traj), step), len(traj) - 1]
        P = traj.T_base_tcp[:, :3, 3]
        v = np.r_[0.0, np.linalg.norm(np.diff(P, axis=0), axis=1) / traj.period_s]
        taught = []
        if row["demonstration_id"] is not None:
            d = self.demonstration(row["demonstration_id"])
            demo = read_demo(self.store.root / d["path"]).demo
            T_base_cam = load_handeye(self.cell_file("handeye")).T_base_cam
            Pd = np.einsum("ij,njk->nik", T_base_cam, demo.T_cam_tool)[:, :3, 3]
            taught = _decimate(Pd, PATH_POINTS_MAX)
        return {"trajectory_id": tid, "trajectory_hash": traj.trajectory_hash, "robot": traj.robot,
                "duration_s": traj.duration_s, "period_s": traj.period_s, "samples": len(traj),
                "t_s": traj.t[idx].tolist(), "q_rad": traj.q[idx].tolist(), "qd_rad_s": traj.qd[idx].tolist(),
                "qd_max_rad_s": traj.limits.qd_max.tolist(), "tcp_speed_m_s": v[idx].tolist(),
                "tcp_m": np.round(P[idx], 5).tolist(),
                "planned_m": _decimate(P, PATH_POINTS_MAX), "taught_m": taught}

    def animation(self, tid: int, fps: float = 25.0) -> dict:
        """Link frames of the arm along the trajectory's joint samples (what the dry run
        rehearses), ``fps`` frames per second of trajectory time."""
        from ..export import load_trajectory
        from ..replay import replay_model
        row = self.trajectory_row(tid)
        traj = load_trajectory(self.store.root / row["path"])
        model = replay_model(traj)
        step = max(1, int(round(1.0 / (fps * traj.period_s))))
        idx = np.r_[np.arange(0, len(traj), step), len(traj) - 1]
        frames = [link_points(model, traj.q[k]) for k in idx]
        return {"trajectory_id": tid, "t_s": traj.t[idx].tolist(), "sample": idx.tolist(), "links_m": frames}

    def dry_run_view(self, rid: int) -> dict:
        from ..dryrun import load_report
        row = self.dry_run_row(rid)
        rep = load_report(self.store.root / row["report_path"])
        f = rep.figures
        worst = None
        if rep.first is not None:
            worst = {"sample": rep.first.sample, "t_s": rep.first.t_s, "what": str(rep.first)}
        elif int(f.get("min_clearance_sample", -1)) >= 0:
            k = int(f["min_clearance_sample"])
            worst = {"sample": k, "what": f"closest approach {f['min_clearance_m'] * 1e3:.1f} mm "
                                          f"({f['min_clearance_pair']})"}
        elif int(f.get("max_tracking_error_sample", -1)) >= 0:
            k = int(f["max_tracking_error_sample"])
            worst = {"sample": k, "what": f"largest simulated tracking error {f['max_tracking_error_m'] * 1e3:.4f} mm "
                                          f"(nothing of the cell within {f['min_clearance_m'] * 1e3:.0f} mm)"}
        return {"dry_run_id": rid, "trajectory_id": row["trajectory_id"], "passed": rep.passed,
                "summary": rep.summary(), "findings": [dataclasses.asdict(x) for x in rep.findings],
                "figures": json.loads(json.dumps(f, default=float)), "worst": worst}

    def run_view(self, rid: int) -> dict:
        """Executed against planned (from the run's CSV)."""
        import csv
        row = self.run_row(rid)
        out = dict(row)
        if row["executed_path"]:
            with open(self.store.root / row["executed_path"], newline="") as f:
                rows = list(csv.DictReader(f))
            step = max(1, len(rows) // 1500)
            rows = rows[::step]
            out["t_s"] = [float(r["t_s"]) for r in rows]
            out["q_rad"] = [[float(r[f"q{j}_rad"]) for j in range(1, 7)] for r in rows]
            out["q_plan_rad"] = [[float(r[f"q{j}_plan_rad"]) for j in range(1, 7)] for r in rows]
            out["executed_m"] = [[float(r[c]) for c in ("x_m", "y_m", "z_m")] for r in rows]
            out["deviation_mm"] = [float(r["path_deviation_m"]) * 1e3 for r in rows]
        return out

    def cell_view(self) -> dict:
        """Table and boxes (base frame) and the arm at rest, for the 3-D view."""
        from ..dryrun import load_cell_or_default
        from ..kinematics import load_robot
        cell = load_cell_or_default(self.cell_file("cell"))
        model = load_robot("ur5e")
        return {"cell": self.cell, "table_z_m": cell.table_z_m,
                "boxes": [{"name": b.name, "T_base_box": np.asarray(b.T_base_box).tolist(),
                           "size_m": np.asarray(b.size_m).tolist()} for b in cell.boxes],
                "arm_links_m": link_points(model, np.array([0.0, -1.9, 1.9, -1.57, -1.57, 0.0])),
                "files": {k: self.store.cell_file(self.cell, k) for k in CELL_KINDS}}

    def close(self) -> None:
        """Stop any motion and recording, wait for the job to end."""
        self.stop("the station is shutting down")
        j = self._job
        if j is not None:
            j.done.wait(10.0)
        self._close_render_pool()


def link_points(model, q) -> list:
    """Positions (8, 3) [m]: base, the six joint origins, the TCP, for joints q (6,) [rad]."""
    import pinocchio as pin
    pin.forwardKinematics(model.model, model.data, np.asarray(q, dtype=float))
    P = [[0.0, 0.0, 0.0]] + [model.data.oMi[i].translation.tolist() for i in range(1, model.model.njoints)]
    P.append(model.fk_tcp(q)[:3, 3].tolist())
    return [[round(x, 5) for x in p] for p in P]


def _decimate(P: np.ndarray, n_max: int) -> list:
    step = max(1, int(np.ceil(len(P) / n_max)))
    idx = np.r_[np.arange(0, len(P), step), len(P) - 1] if len(P) else np.arange(0)
    return np.round(P[idx], 5).tolist()


def _read_stereo(p):
    from ..vision.camera import load_stereo
    return load_stereo(p)


def _read_tool(p):
    from ..tool import load_tool
    return load_tool(p)


def _read_handeye(p):
    from ..handeye_files import load_handeye
    return load_handeye(p)


def _read_cell(p):
    from ..sim.arm import load_cell
    return load_cell(p)


def _read_demo(p):
    from ..demonstration import read_demo
    return read_demo(p)


_READERS = {"stereo": _read_stereo, "tool": _read_tool, "handeye": _read_handeye, "cell": _read_cell,
            "demonstration": _read_demo}

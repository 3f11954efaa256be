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

:class:`Station` is made of parts, one concept each: the jobs and the message fan-out
(:mod:`.jobs`), the teach job (:mod:`.teaching`), the replay job with the dead-man
(:mod:`.replaying`) and the page's data (:mod:`.views`); cell files, programs, plan,
dry run and Stop are here.
"""

from __future__ import annotations

import dataclasses
import shutil
import threading
import time
import traceback
from pathlib import Path

from ..errors import InputError, PbdError
from .jobs import Busy, EventHub, Job
from .replaying import KEEPALIVE_S, Replaying, _Watched
from .storage import CELL_KINDS, Store, safe_name, settings_json, sha256_file
from .teaching import PROCESS_EVENTS, Teaching, _Marks
from .views import PageViews

__all__ = ["Station", "Busy", "KEEPALIVE_S", "CELL_KINDS", "UPLOAD_LIMITS", "PROCESS_EVENTS"]


UPLOAD_LIMITS = {"stereo": 1 << 20, "tool": 1 << 20, "handeye": 1 << 20, "cell": 1 << 20,
                 "demonstration": 64 << 20}


class Station(Teaching, Replaying, PageViews):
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
        self._render_pool = None               # the synthetic rig's render processes (Teaching.render_pool)
        self._tracker = None                   # (cell files, Tracker) (Teaching.tracker)
        self._tracker_lock = threading.Lock()
        self._warming: threading.Thread | None = None     # Teaching.warm_up's thread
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

    def _row(self, table: str, what: str, rid: int) -> dict:
        """The row ``rid`` of one of the station's own tables; InputError naming ``what``."""
        row = self.store.one(f"SELECT * FROM {table} WHERE id = ?", (int(rid),))
        if row is None:
            raise InputError(f"no {what} {rid}")
        return row

    def demonstration(self, did: int) -> dict:
        return self._row("demonstrations", "demonstration", did)

    def trajectory_row(self, tid: int) -> dict:
        return self._row("trajectories", "trajectory", tid)

    def dry_run_row(self, rid: int) -> dict:
        return self._row("dry_runs", "dry run", rid)

    def run_row(self, rid: int) -> dict:
        return self._row("runs", "run", rid)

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

    def close(self) -> None:
        """Stop any motion and recording, wait for the job to end."""
        self.stop("the station is shutting down")
        j = self._job
        if j is not None:
            j.done.wait(10.0)
        if self._warming is not None:
            self._warming.join(120.0)
        self._close_render_pool()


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

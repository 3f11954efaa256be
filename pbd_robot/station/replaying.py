"""Replaying on the station: the replay job (:func:`pbd_robot.replay.prepare_replay` and
:func:`~pbd_robot.replay.run_replay`, as ``pbd-robot replay``) with the stream's stop and
speed-override hooks, the operator's confirmation for a real arm and the keep-alive
dead-man: on a real arm (``ur://``) the page (or script) must send a keep-alive at least
every :data:`KEEPALIVE_S`, or the arm is stopped."""

from __future__ import annotations

import time

from ..errors import InputError
from .jobs import Job
from .views import link_points

KEEPALIVE_S = 0.2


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


class Replaying:
    """The replay job of :class:`~pbd_robot.station.service.Station` (a part of it)."""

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

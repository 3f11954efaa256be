"""Streaming a trajectory to a Robot, one sample per control period, with the checks
that keep the arm safe; plus the two trajectory transformations replay needs (uniform
slow-down, resumption after a stop).

:func:`stream` (shared by every backend):

1. refuses a trajectory for another robot or period, one that violates its limits
   (``trajectory.check_limits``) and, for an arm that ``moves_hardware``, one without a
   passing dry run of exactly this trajectory (its hash);
2. when the arm is elsewhere, plans the approach to the first sample (:func:`approach_move`:
   the straight joint line ``move_joint`` follows, at low speed, from rest to rest), has it
   rehearsed (``rehearse``: its dry run, required for an arm that ``moves_hardware``) and
   refuses before anything moves unless that passes; then asks ``confirm`` (which sees the
   approach) and approaches softly with ``move_joint`` (never a jump);
3. sends the samples with ``servo`` on an absolute schedule, one per period: period n
   starts at t0 + n * period on the robot's clock (``wait_until``), its target is sent at
   once, and everything else of that period - reading the robot's state, the measured
   joints (with the controller's timestamp and speeds) and TCP, the tracking error, the
   ``on_period`` callback - happens inside it. A late period does not push the rest back:
   the next one starts on its own time (at once, when that has passed). How late each
   target was sent is recorded. A fault (robot state not OK, a stalled stream, Ctrl-C, an
   exception) makes it call ``stop`` in that same period;
4. for a backend whose servo lags its target (it has a ``settle`` attribute, a
   :class:`~.base.Settle`; URRobot: servoJ's lookahead), holds the last sample - sends it every
   period, on the same schedule and with the same checks - until the arm has caught up;
5. always ends with ``stop`` (servo stop), and returns an :class:`ExecutionReport` that
   names the sample, the time and the cause where it stopped.

Process outputs (a trajectory with ``events``; the robot has ``set_output``): each event's
output is set in the period that sends its ``sample`` (with a speed override: the period
whose target is within half a period's travel of the event's place less its lead, the lead
counted in real time at the current progress rate); on a backend whose servo lags its
target (``servo_lag_s``; URRobot: servoJ's lookahead), that much later, so that the output
takes effect when the arm itself, not the stream, reaches the place. The stream always ends with every
process output in its safe state (``safe_outputs``; default off): on a fault, in the period
the fault is seen, before the arm is stopped (each output is one short write; a valve must
not keep dispensing while the arm decelerates); the report says when and where.

Two hooks let a caller in another thread steer a running stream (the operator's station):
``should_stop()`` is asked once per period, after the period's checks; a non-empty answer
is a cause, and the arm is stopped in that same period. ``speed_scale()`` is an override
in (0, 1] read once per period: the arm stays on the rehearsed path (targets interpolated
between its samples) and never goes faster than rehearsed; the progress rate follows the
override smoothly (:data:`OVERRIDE_RATE_PER_S`) and changes only as fast as the
trajectory's joint acceleration limits allow where it is.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np
from scipy.interpolate import CubicHermiteSpline

from ..errors import DryRunFailed, InputError, PlanError
from ..files import atomic_write_text
from ..geometry import closest_on_polyline, rotvec_from_matrix
from ..trajectory.events import retime_events
from ..trajectory.model import Trajectory, check_limits
from ..trajectory.timing import time_joint_line
from .base import MOVE_JERK_PER_ACCELERATION, Robot, RobotState

APPROACH_SPEED_RAD_S = 0.3        # leading joint speed of the soft approach
APPROACH_ACCELERATION_RAD_S2 = 0.6
APPROACH_TOLERANCE_RAD = 2e-3     # closer than this to the first sample: no approach move
OVERRIDE_RATE_PER_S = 2.0         # the speed override's progress rate changes at most this fast [1/s]
OVERRIDE_RATE_ACCEL_PER_S2 = 8.0  # ... and its change itself at most this fast [1/s^2]
OVERRIDE_MIN = 0.05               # the smallest override a speed_scale() answer is raised to


@dataclass(frozen=True, eq=False)
class Approach:
    """The move from where the arm is to a trajectory's first sample, as it is rehearsed and
    as ``move_joint`` runs it: the straight joint line, from rest to rest.

    q_from : (6,) the arm's joints [rad]; trajectory : the move as a Trajectory (its own
    hash, the trajectory's limits; what ``rehearse`` dry-runs)
    largest_rad, joint : the largest joint motion [rad] and its joint (0..5)
    speed_rad_s, acceleration_rad_s2 : the leading joint's speed and acceleration (the
        speed lowered where the TCP would exceed the trajectory's TCP speed limit)
    """
    q_from: np.ndarray
    trajectory: Trajectory
    largest_rad: float
    joint: int
    speed_rad_s: float
    acceleration_rad_s2: float

    @property
    def duration_s(self) -> float:
        return self.trajectory.duration_s

    def summary(self) -> str:
        return (f"approach to the first sample: largest joint motion {self.largest_rad:.3f} rad "
                f"({math.degrees(self.largest_rad):.1f} deg, joint {self.joint + 1}) in {self.duration_s:.1f} s, "
                f"leading joint at most {self.speed_rad_s:.2f} rad/s")


def approach_move(model, q_from, traj: Trajectory, speed: float = APPROACH_SPEED_RAD_S,
                  acceleration: float = APPROACH_ACCELERATION_RAD_S2) -> Approach | None:
    """The approach from joints ``q_from`` (6,) [rad] to ``traj.q[0]`` with ``model`` (the
    RobotModel with the trajectory's TCP), or None when the arm is within
    APPROACH_TOLERANCE_RAD of it. The leading joint moves at most ``speed`` [rad/s] and
    ``acceleration`` [rad/s^2] (jerk MOVE_JERK_PER_ACCELERATION times that), slower where
    the TCP would exceed the trajectory's TCP speed limit."""
    q_from = np.asarray(q_from, dtype=float).reshape(6)
    d = traj.q[0] - q_from
    largest = float(np.abs(d).max())
    if largest <= APPROACH_TOLERANCE_RAD:
        return None
    vmax = traj.limits.tcp_speed_max
    if math.isfinite(vmax):
        # TCP path length per radian of the leading joint, worst along the line
        line = q_from + np.linspace(0.0, 1.0, 65)[:, None] * d
        P = np.stack([model.fk_tcp(q)[:3, 3] for q in line])
        per_rad = float(np.linalg.norm(np.diff(P, axis=0), axis=1).max()) / (largest / 64)
        if per_rad > 0:
            speed = min(speed, 0.9 * vmax / per_rad)
    move = time_joint_line(q_from, traj.q[0], speed, acceleration, MOVE_JERK_PER_ACCELERATION * acceleration,
                           traj.period_s)
    n = len(move.q)
    T = np.stack([model.fk_tcp(q) for q in move.q])
    t = Trajectory(robot=traj.robot, period_s=traj.period_s, t=np.arange(n) * traj.period_s, q=move.q, qd=move.qd,
                   qdd=move.qdd, T_base_tcp=T, limits=traj.limits, speed=traj.speed, mode="waypoints",
                   demo_hash=f"approach to {traj.trajectory_hash} from {np.round(q_from, 6).tolist()}",
                   knots=np.array([0, n - 1]), segments=("joint",))
    return Approach(q_from, t, largest, int(np.argmax(np.abs(d))), float(speed), float(acceleration))


@dataclass(frozen=True, eq=False)
class ExecutionReport:
    """What happened while streaming.

    sample : (K,) trajectory sample index sent in each executed period
    t_s : (K,) its planned time [s]
    sent_s : (K,) when its target was sent, on the robot's clock from the stream's first
        target [s] (on schedule: t_s - t_s[0])
    lateness_s : (K,) how late it was sent against the stream's absolute schedule [s]
    measured_s : (K,) when the measurement of that period was taken, on the controller's
        clock [s] (UR: the RTDE ``timestamp``)
    q : (K, 6) measured joints in that period [rad]; qd : (K, 6) measured joint speeds [rad/s]
    T_base_tcp : (K, 4, 4) measured TCP [m]
    deviation_m : (K,) distance of the measured TCP from the planned TCP of that sample [m]
        (a servo that lags its targets shows here as its lag times the speed)
    path_deviation_m : (K,) distance of the measured TCP from the planned TCP path (the
        polyline through the planned samples up to the last one sent), whenever it got
        there: how well the path itself is followed [m]
    period_s : the control period [s]
    stopped_sample, stopped_t_s : the last sample sent and its planned time when the
        stream did not complete (None if it did)
    cause : why it stopped ('' if completed); state : the robot state at the end
    fault_seen_s, stop_issued_s : on the robot's clock [s], when the fault was seen and
        when ``stop`` was called (None if completed)
    settle_s : how long the last sample was held after the stream [s] (0: no hold)
    settled : False if the hold ended at its time limit, not within its tolerance
    final_error_rad : largest joint distance of the arm from the last sample after the
        final stop [rad] (None if the stream did not complete)
    stream_start_s : the robot clock when the first target was sent [s] (the schedule's t0)
    output_lag_s : how much later than planned the outputs were commanded: the servo's lag [s]
    outputs : every process output set, in order (:class:`OutputSwitch`), the safe state last
    safe_state_s : robot clock when the outputs were put in their safe state [s] (None: the
        trajectory has no process outputs); safe_state_error : why that failed ('' if it did not)
    safe_state_xyz_m : (3,) the measured TCP then, base frame [m] (None if never measured)
    """
    trajectory_hash: str
    address: str
    completed: bool
    n_samples: int
    sample: np.ndarray
    t_s: np.ndarray
    sent_s: np.ndarray
    lateness_s: np.ndarray
    measured_s: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    T_base_tcp: np.ndarray
    deviation_m: np.ndarray
    path_deviation_m: np.ndarray
    period_s: float
    stopped_sample: int | None
    stopped_t_s: float | None
    cause: str
    state: str
    fault_seen_s: float | None = None
    stop_issued_s: float | None = None
    approach_rad: float = 0.0
    settle_s: float = 0.0
    settled: bool = True
    final_error_rad: float | None = None
    stream_start_s: float | None = None
    output_lag_s: float = 0.0
    outputs: tuple = ()
    safe_state_s: float | None = None
    safe_state_error: str = ""
    safe_state_xyz_m: tuple | None = None

    @property
    def max_deviation_m(self) -> float:
        return float(self.deviation_m.max(initial=0.0))

    @property
    def max_path_deviation_m(self) -> float:
        return float(self.path_deviation_m.max(initial=0.0))

    @property
    def streamed_s(self) -> float:
        """From the first target sent to the last [s]."""
        return float(self.sent_s[-1] - self.sent_s[0]) if len(self.sent_s) else 0.0

    @property
    def planned_s(self) -> float:
        """The planned time between the first and the last sample sent [s]."""
        return float(self.t_s[-1] - self.t_s[0]) if len(self.t_s) else 0.0

    def lateness(self) -> dict:
        """Lateness per period [s]: p50, p99, max, and how many periods were late by more
        than half a period."""
        x = np.asarray(self.lateness_s, dtype=float)
        if not len(x):
            return {"p50_s": 0.0, "p99_s": 0.0, "max_s": 0.0, "late_periods": 0, "periods": 0}
        return {"p50_s": float(np.percentile(x, 50)), "p99_s": float(np.percentile(x, 99)), "max_s": float(x.max()),
                "late_periods": int(np.sum(x > 0.5 * self.period_s)), "periods": int(len(x))}

    def summary(self) -> str:
        head = (f"replay on {self.address}: {len(self.sample)} of {self.n_samples} samples, "
                f"worst TCP deviation from the planned path {self.max_path_deviation_m * 1e3:.3f} mm "
                f"(from the sample planned for that moment {self.max_deviation_m * 1e3:.3f} mm)")
        if self.planned_s > 0:
            lat = self.lateness()
            head += (f"; streamed in {self.streamed_s:.3f} s of {self.planned_s:.3f} s planned "
                     f"(x{self.streamed_s / self.planned_s:.4f}), lateness per period p50 {lat['p50_s'] * 1e3:.3f} / "
                     f"p99 {lat['p99_s'] * 1e3:.3f} / max {lat['max_s'] * 1e3:.1f} ms, "
                     f"{lat['late_periods']} of {lat['periods']} periods late by over half a period")
        if self.completed:
            tail = " - completed"
            if self.final_error_rad is not None:
                tail += f"; final joint error {self.final_error_rad * 1e3:.3f} mrad"
            if self.settle_s > 0:
                tail += f" after holding the last sample {self.settle_s:.2f} s"
                if not self.settled:
                    tail += " (did not settle within its time limit)"
            return head + tail + self._outputs_text()
        return (head + f"; STOPPED at sample {self.stopped_sample} (t = {self.stopped_t_s:.3f} s): {self.cause}"
                f" (robot state: {self.state})" + self._outputs_text())

    def _outputs_text(self) -> str:
        if self.safe_state_s is None:
            return ""
        switched = sum(1 for o in self.outputs if not o.why.startswith("safe state"))
        safe = ", ".join(f"{o.output} {_value_text(o.value)}" for o in self.outputs if o.why.startswith("safe state"))
        where = ("" if self.safe_state_xyz_m is None else
                 " with the TCP at (" + ", ".join(f"{x * 1e3:.1f}" for x in self.safe_state_xyz_m) + ") mm")
        if self.safe_state_error:
            return (f"; {switched} process output switch(es); SAFE STATE NOT CONFIRMED: {self.safe_state_error}: "
                    "check the process outputs on the controller")
        after = ""
        if self.fault_seen_s is not None:
            after = f" {(self.safe_state_s - self.fault_seen_s) * 1e3:.2f} ms after the fault was seen,"
        return f"; {switched} process output switch(es); outputs in their safe state ({safe}){after}{where}"


def stream(robot: Robot, traj: Trajectory, *, approval=None, stall_timeout_s: float | None = None,
           approach_speed: float = APPROACH_SPEED_RAD_S, approach_acceleration: float = APPROACH_ACCELERATION_RAD_S2,
           on_period: Callable[[int, float, float], None] | None = None,
           rehearse: Callable[[Trajectory], object] | None = None,
           confirm: Callable[[Approach | None], None] | None = None,
           should_stop: Callable[[], str] | None = None,
           speed_scale: Callable[[], float] | None = None,
           safe_outputs: Mapping[str, float | bool] | None = None) -> ExecutionReport:
    """Stream ``traj`` to ``robot`` (see the module docstring).

    approval : the passing DryRunReport of this trajectory (required if robot.moves_hardware)
    rehearse : the dry run of the approach, (Trajectory) -> DryRunReport (required if
        robot.moves_hardware and the arm is not at the first sample); a failed one is
        refused before anything moves
    confirm : called with the Approach (None: the arm is at the first sample) once it
        passed its rehearsal, before anything moves; it raises to refuse
    stall_timeout_s : a gap between two targets longer than one period plus this [s] stops
        the stream (default 10 periods); the first target has no gap before it
    on_period : called in every period, after its target was sent and the arm measured, with
        (sample index, planned time [s], TCP deviation [m]); its time counts to the period
    should_stop : asked once per period (before the approach, and in each period of the
        approach move too); a non-empty string stops the arm in that period and is the
        report's cause
    speed_scale : the speed override in (0, 1], read once per period (None: the trajectory's
        own timing, one sample per period)
    safe_outputs : output name -> its safe state (the cell's ``ProcessMap.safe``); default off
        for every output the trajectory's events use
    Raises PlanError / DryRunFailed / InputError before anything moves; faults while moving
    are reported in the ExecutionReport, never raised.
    """
    _check_streamable(robot, traj, approval)
    move = _rehearsed_approach(robot, traj, rehearse, approach_speed, approach_acceleration)
    if confirm is not None:
        confirm(move)
    outputs = _ProcessOutputs(robot, traj, safe_outputs)
    period = robot.period_s
    stall = 10 * period if stall_timeout_s is None else float(stall_timeout_s)
    M = len(traj)
    samples, sent, late, meas_t, qs, qds, Ts, devs = [], [], [], [], [], [], [], []
    cause, seen, issued = "", None, None
    last = -1
    approach = 0.0
    settle = getattr(robot, "settle", None)
    settle_s, settled, final_err = 0.0, True, None
    t0 = None               # the schedule: period n starts at t0 + n * period (robot clock)
    n = 0                   # periods on the schedule so far

    robot_said = ""         # the cause as the robot named it (named again one period later)

    def fault_now() -> str:
        nonlocal robot_said
        st = robot.state()
        if st is RobotState.OK:
            return (should_stop() or "") if should_stop is not None else ""
        robot_said = robot.fault() or st.value
        return robot_said

    def send(q, due=None) -> tuple[float, float]:
        """Period n: wait for its start, set the outputs due (``due(now)``), send q;
        (sent time, lateness) [s]."""
        nonlocal n
        start = t0 + n * period
        robot.wait_until(start)
        now = robot.time_s()
        if due is not None:
            due(now - t0)
        robot.servo(q)
        n += 1
        return now, now - start

    def stalled(gap_s: float) -> str:
        if gap_s > period + stall:
            return f"stream stalled: {gap_s - period:.3f} s without a new target (limit {stall:.3f} s)"
        return ""

    try:
        cause = fault_now()
        if not cause and move is not None:
            approach = move.largest_rad
            if float(np.abs(robot.joint_positions() - move.q_from).max()) > APPROACH_TOLERANCE_RAD:
                cause = "the arm moved after its approach was rehearsed"
            else:
                cause = robot.move_joint(traj.q[0], move.speed_rad_s, move.acceleration_rad_s2,
                                         should_stop=should_stop) or fault_now()
                if not cause:
                    left = float(np.abs(robot.joint_positions() - traj.q[0]).max())
                    if left > APPROACH_TOLERANCE_RAD:
                        cause = f"approach to the first sample ended {left:.4f} rad short"
                if cause:
                    cause = "during the approach to the first sample: " + cause
        progress = _Progress(traj, period, speed_scale)
        t0 = robot.time_s()
        t_prev = t0
        while not cause and not progress.done:
            k, q_target, p_plan = progress.next()
            now, lateness = send(q_target, lambda sent_s: outputs.due(progress.sent_s, progress.sent_r, sent_s))
            first = last < 0
            last = k
            cause = fault_now()
            if not cause and not first:
                cause = stalled(now - t_prev)
            t_prev = now
            m = robot.measure()
            T = robot.tcp_pose()
            d = float(np.linalg.norm(T[:3, 3] - p_plan))
            samples.append(k); sent.append(now - t0); late.append(lateness); meas_t.append(m.timestamp_s)
            qs.append(m.q); qds.append(m.qd); Ts.append(T); devs.append(d)
            if on_period is not None:
                on_period(k, float(traj.t[k]), d)
        if not cause and last == M - 1 and settle is not None:
            # servo lags its target: hold the last sample until the arm has caught up
            # (held time counted in periods: each lasts one)
            n_held = 0
            while True:
                now, _ = send(traj.q[-1])
                n_held += 1
                cause = fault_now() or stalled(now - t_prev)
                t_prev = now
                settle_s = n_held * period
                if cause:
                    cause = "while holding the last sample: " + cause
                    break
                err = float(np.abs(robot.joint_positions() - traj.q[-1]).max())
                if settle_s >= settle.min_s - 1e-9 and err <= settle.tolerance_rad:
                    break
                if settle_s >= settle.max_s - 1e-9:
                    settled = False
                    break
    except KeyboardInterrupt:
        cause = "interrupted by the operator (Ctrl-C)"
    except Exception as e:  # a bug or a lost link in the backend: stop first, then report
        cause = f"{type(e).__name__}: {e}"
    finally:
        if cause:
            seen = robot.time_s()
        outputs.safe(cause or "end of the trajectory", samples[-1] if samples else 0,
                     None if t0 is None else robot.time_s() - t0, Ts[-1][:3, 3] if Ts else None)
        if cause:
            issued = robot.time_s()   # the first thing done once the fault is seen, after the outputs
        try:
            robot.stop()
        except Exception as e:
            cause = cause or f"stop failed: {e}"
        if robot_said and robot_said in cause:
            cause = cause.replace(robot_said, _named_again(robot, robot_said))
    completed = not cause and last == M - 1
    if completed:
        try:
            final_err = float(np.abs(robot.joint_positions() - traj.q[-1]).max())
        except Exception as e:
            completed, cause = False, f"cannot read the joints after the stop: {e}"
    stopped = None if completed else max(last, 0)
    K = len(samples)
    P_measured = np.asarray(Ts).reshape(-1, 4, 4)[:, :3, 3]
    path_dev = closest_on_polyline(P_measured, traj.T_base_tcp[:max(last, 0) + 1, :3, 3])[0]
    idx = np.asarray(samples, dtype=int)
    return ExecutionReport(
        trajectory_hash=traj.trajectory_hash, address=robot.address, completed=completed, n_samples=M,
        sample=idx, t_s=np.asarray(traj.t)[idx], sent_s=np.asarray(sent, dtype=float),
        lateness_s=np.asarray(late, dtype=float), measured_s=np.asarray(meas_t, dtype=float),
        q=np.asarray(qs, dtype=float).reshape(K, 6), qd=np.asarray(qds, dtype=float).reshape(K, 6),
        T_base_tcp=np.asarray(Ts).reshape(-1, 4, 4), deviation_m=np.asarray(devs, dtype=float),
        path_deviation_m=path_dev, period_s=period, stopped_sample=stopped,
        stopped_t_s=None if completed else float(traj.t[stopped]), cause=cause,
        state=_state_text(robot), fault_seen_s=seen, stop_issued_s=issued, approach_rad=approach,
        settle_s=settle_s, settled=settled, final_error_rad=final_err, stream_start_s=t0, output_lag_s=outputs.lag_s,
        outputs=tuple(outputs.log), safe_state_s=outputs.safe_s, safe_state_error=outputs.safe_error,
        safe_state_xyz_m=outputs.safe_xyz)


@dataclass(frozen=True)
class OutputSwitch:
    """A process output set during a stream: in the period that sent ``sample``, ``sent_s``
    after the stream's first target [s] (robot clock), ``output`` to ``value``; ``why``: the
    event's name, or ``safe state: CAUSE``."""
    sample: int
    sent_s: float | None
    output: str
    value: float | bool
    why: str


def _value_text(v) -> str:
    return ("on" if v else "off") if isinstance(v, bool) else f"{float(v):g}"


class _ProcessOutputs:
    """The process outputs of one stream: the events still to come, what was set, the safe state."""

    def __init__(self, robot, traj: Trajectory, safe_outputs):
        from ..process import Output
        self.robot, self.period = robot, float(traj.period_s)
        # a servo that lags its target (servoJ: by its lookahead) brings the arm to a place
        # that much after the stream: its outputs are commanded that much later too
        self.lag_s = float(getattr(robot, "servo_lag_s", 0.0))
        self.lag_samples = int(round(self.lag_s / self.period))
        self.pending = sorted(traj.events, key=lambda e: (e.sample, e.t))
        used = {e.output for e in traj.events}
        safe = {} if safe_outputs is None else {Output.parse(k).name: v for k, v in dict(safe_outputs).items()}
        self.safe_values = {o: safe.get(o, Output.parse(o).off) for o in sorted(used | set(safe))}
        self.log: list[OutputSwitch] = []
        self.safe_s, self.safe_error, self.safe_xyz = None, "", None
        if self.safe_values and not hasattr(robot, "set_output"):
            raise InputError(f"the trajectory switches process outputs ({', '.join(sorted(used))}) but the robot at "
                             f"{robot.address} cannot set outputs")
        if self.safe_values and hasattr(robot, "prepare_outputs"):
            robot.prepare_outputs()

    def due(self, s_samples: float, rate: float, sent_s: float) -> None:
        """Set the outputs of the events due in the period whose target is at progress
        ``s_samples`` (fractional sample) moving ``rate`` samples per period."""
        while self.pending:
            e = self.pending[0]
            if rate >= 1.0 - 1e-12:
                if e.sample + self.lag_samples > round(s_samples):
                    return
            elif (e.t + rate * (self.lag_s - e.lead_s)) / self.period > s_samples + 0.5 * rate:
                return
            self.pending.pop(0)
            self.robot.set_output(e.output, e.value)
            self.log.append(OutputSwitch(int(round(s_samples)), sent_s, e.output, e.value, e.name))

    def safe(self, why: str, sample: int, sent_s: float | None, xyz) -> None:
        """Every process output to its safe state (never raises: a failure is reported)."""
        if not self.safe_values:
            return
        self.safe_xyz = None if xyz is None else tuple(float(x) for x in xyz)
        for o, v in self.safe_values.items():
            try:
                self.robot.set_output(o, v)
                self.log.append(OutputSwitch(int(sample), sent_s, o, v, f"safe state: {why}"))
            except Exception as e:
                self.safe_error = self.safe_error or f"{o}: {e}"
        self.safe_s = self.robot.time_s()


class _Progress:
    """The target of each period: sample k in period k, or, with a speed override, the
    point ``s`` (in samples, fractional) that advances by the progress rate ``r`` per period.

    ``r`` follows the override with |dr/dt| <= OVERRIDE_RATE_PER_S and |d2r/dt2| <=
    OVERRIDE_RATE_ACCEL_PER_S2, and dr/dt is further held where the joint acceleration of
    the target, r^2 qdd(s) + dr/dt qd(s), would leave the trajectory's acceleration limits.
    Targets between samples are cubic Hermite in position and velocity."""

    def __init__(self, traj: Trajectory, period_s: float, speed_scale):
        self.traj, self.dt, self.scale = traj, float(period_s), speed_scale   # period_s: traj.period_s
        self.M = len(traj)
        self.k = 0
        self.s = 0.0
        self.r = 1.0 if speed_scale is None else self._wanted()
        self.r_d = 0.0
        self.done = self.M == 0

    def _wanted(self) -> float:
        x = float(self.scale())
        if not math.isfinite(x):
            return 1.0
        return min(max(x, OVERRIDE_MIN), 1.0)

    def next(self) -> tuple[int, np.ndarray, np.ndarray]:
        """(sample index, target q (6,) [rad], planned TCP position (3,) [m]) of this period."""
        tr = self.traj
        if self.scale is None:
            k = self.k
            self.k += 1
            self.done = self.k >= self.M
            self.sent_s, self.sent_r = float(k), 1.0
            return k, tr.q[k], tr.T_base_tcp[k, :3, 3]
        s = min(self.s, self.M - 1.0)
        i = min(int(s), self.M - 2) if self.M > 1 else 0
        u = s - i
        if self.M == 1 or u <= 1e-12:
            q, p, qd, qdd = tr.q[i], tr.T_base_tcp[i, :3, 3], tr.qd[i], tr.qdd[i]
        else:
            dt = float(tr.t[i + 1] - tr.t[i])
            h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
            q = h00 * tr.q[i] + h10 * dt * tr.qd[i] + h01 * tr.q[i + 1] + h11 * dt * tr.qd[i + 1]
            p = (1 - u) * tr.T_base_tcp[i, :3, 3] + u * tr.T_base_tcp[i + 1, :3, 3]
            qd = (1 - u) * tr.qd[i] + u * tr.qd[i + 1]
            qdd = (1 - u) * tr.qdd[i] + u * tr.qdd[i + 1]
        k = int(round(s))
        self.sent_s, self.sent_r = s, self.r
        if s >= self.M - 1 - 1e-9:
            self.done = True
            self.sent_s = self.M - 1.0
            return self.M - 1, tr.q[-1], tr.T_base_tcp[-1, :3, 3]
        self._advance(qd, qdd)
        return k, q, p

    def _advance(self, qd: np.ndarray, qdd: np.ndarray) -> None:
        dt, r = self.dt, self.r
        want = self._wanted()
        # the rate change that brings r to the override, limited in speed and in its own change
        r_d_goal = float(np.clip((want - r) / dt, -OVERRIDE_RATE_PER_S, OVERRIDE_RATE_PER_S))
        # braking distance of the rate change: do not overshoot the override
        if abs(want - r) < self.r_d ** 2 / (2 * OVERRIDE_RATE_ACCEL_PER_S2) and np.sign(self.r_d) == np.sign(want - r):
            r_d_goal = 0.0
        step = OVERRIDE_RATE_ACCEL_PER_S2 * dt
        r_d = float(np.clip(r_d_goal, self.r_d - step, self.r_d + step))
        # joint acceleration of the target: r^2 qdd + r_d qd within the trajectory's limits
        a_max = self.traj.limits.qdd_max
        lo, hi = -math.inf, math.inf
        for j in range(len(qd)):
            if abs(qd[j]) < 1e-9:
                continue
            a, b = (-a_max[j] - r * r * qdd[j]) / qd[j], (a_max[j] - r * r * qdd[j]) / qd[j]
            lo, hi = max(lo, min(a, b)), min(hi, max(a, b))
        if lo <= hi:
            r_d = float(np.clip(r_d, lo, hi))
        else:
            r_d = 0.0
        r += r_d * dt
        if not OVERRIDE_MIN < r < 1.0:
            r, r_d = min(max(r, OVERRIDE_MIN), 1.0), 0.0
        self.r, self.r_d = r, r_d
        self.s += r        # samples per period: the robot streams at the trajectory's period


def _named_again(robot, said: str) -> str:
    """The fault's cause read once more, one period after it was seen (the arm is stopped by
    then): a controller's connections may each see a state change a period apart (a
    protective stop pauses the control script, and its stop may be seen before the safety
    status), so the later reading names it."""
    try:
        robot.wait_until(robot.time_s() + robot.period_s)
        st = robot.state()
        return (robot.fault() or st.value) if st is not RobotState.OK else said
    except Exception:
        return said


def _rehearsed_approach(robot, traj: Trajectory, rehearse, speed: float, acceleration: float) -> Approach | None:
    """The approach from the arm's joints, rehearsed (DryRunFailed before anything moves
    unless it passes; an arm in a fault state is left to the stream, which reports it)."""
    if robot.state() is not RobotState.OK:
        return None
    move = approach_move(robot.model, robot.joint_positions(), traj, speed, acceleration)
    if move is None:
        return None
    if rehearse is None:
        if robot.moves_hardware:
            raise DryRunFailed(f"refusing to move {robot.address}: the approach to the first sample "
                               f"({move.largest_rad:.3f} rad) was not rehearsed")
        return move
    report = rehearse(move.trajectory)
    if not getattr(report, "passed", False):
        raise DryRunFailed(f"refusing to move {robot.address}: the approach from the arm's joints "
                           f"{np.round(move.q_from, 3).tolist()} to the first sample fails its dry run: "
                           f"{getattr(report, 'first', '')}; nothing was moved")
    return move


def _state_text(robot) -> str:
    try:
        return robot.state().value
    except Exception:
        return RobotState.DISCONNECTED.value


def _check_streamable(robot, traj: Trajectory, approval) -> None:
    if traj.robot != robot.name:
        raise InputError(f"the trajectory was planned for {traj.robot}, the robot at {robot.address} is {robot.name}")
    if not math.isclose(traj.period_s, robot.period_s, rel_tol=1e-9):
        raise InputError(f"the trajectory's period is {traj.period_s * 1e3:g} ms, the robot streams at "
                         f"{robot.period_s * 1e3:g} ms")
    if len(traj) < 1:
        raise InputError("the trajectory has no samples")
    bad = check_limits(traj)
    if bad:
        raise PlanError(f"refusing to stream: the trajectory violates {len(bad)} limit(s): "
                        + "; ".join(map(str, bad[:3])))
    if robot.moves_hardware:
        if approval is None:
            raise DryRunFailed(f"refusing to move {robot.address}: no dry run of trajectory "
                               f"{traj.trajectory_hash[:12]}")
        if getattr(approval, "trajectory_hash", None) != traj.trajectory_hash:
            raise DryRunFailed(f"refusing to move {robot.address}: the dry run was of trajectory "
                               f"{str(getattr(approval, 'trajectory_hash', ''))[:12]}, not of "
                               f"{traj.trajectory_hash[:12]}")
        if not getattr(approval, "passed", False):
            raise DryRunFailed(f"refusing to move {robot.address}: the dry run of trajectory "
                               f"{traj.trajectory_hash[:12]} failed")


# --- executed samples as CSV ---------------------------------------------------------------

def execution_csv(report: ExecutionReport, traj: Trajectory) -> str:
    """CSV text, one row per executed period: the sample, its planned time ``t_s`` [s],
    when its target was sent ``sent_s`` (robot clock from the first target) and how late
    ``lateness_s`` [s], when the measurement of that period was taken ``measured_s`` (the
    controller's clock) [s]; planned and measured joints [rad] and joint speeds [rad/s];
    planned and measured TCP (x y z [m], rx ry rz UR rotation vector [rad]) and the TCP
    deviations [m] (from the sample's planned TCP, and from the planned path)."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(["sample", "t_s", "sent_s", "lateness_s", "measured_s"]
               + [f"q{j}_plan_rad" for j in range(1, 7)] + [f"q{j}_rad" for j in range(1, 7)]
               + [f"qd{j}_plan_rad_s" for j in range(1, 7)] + [f"qd{j}_rad_s" for j in range(1, 7)]
               + [f"{c}_plan" for c in ("x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad")]
               + [c for c in ("x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad")] + ["deviation_m", "path_deviation_m"])
    for i, k in enumerate(report.sample):
        Tp, Tm = traj.T_base_tcp[k], report.T_base_tcp[i]
        row = [int(k), f"{traj.t[k]:.6f}", f"{report.sent_s[i]:.6f}", f"{report.lateness_s[i]:.6f}",
               f"{report.measured_s[i]:.6f}"]
        row += [f"{x:.9f}" for x in traj.q[k]] + [f"{x:.9f}" for x in report.q[i]]
        row += [f"{x:.9f}" for x in traj.qd[k]] + [f"{x:.9f}" for x in report.qd[i]]
        row += [f"{x:.9f}" for x in np.r_[Tp[:3, 3], rotvec_from_matrix(Tp[:3, :3])]]
        row += [f"{x:.9f}" for x in np.r_[Tm[:3, 3], rotvec_from_matrix(Tm[:3, :3])]]
        row += [f"{report.deviation_m[i]:.9f}", f"{report.path_deviation_m[i]:.9f}"]
        w.writerow(row)
    return out.getvalue()


def save_execution(report: ExecutionReport, traj: Trajectory, path) -> None:
    """Write :func:`execution_csv` atomically to ``path``."""
    atomic_write_text(path, execution_csv(report, traj))


# --- trajectory transformations for replay ---------------------------------------------------

def _resample(robot_model, traj: Trajectory, sigma: np.ndarray, sigma_d: np.ndarray, sigma_dd: np.ndarray,
              speed: float, tag: str) -> Trajectory:
    """The trajectory's path at source times sigma (M,) [s] with d sigma / dt and d2 sigma / dt2:
    cubic Hermite through the samples (positions and velocities)."""
    spl = CubicHermiteSpline(traj.t, traj.q, traj.qd, axis=0)
    q = spl(sigma)
    qd = spl(sigma, 1) * sigma_d[:, None]
    qdd = spl(sigma, 2) * (sigma_d ** 2)[:, None] + spl(sigma, 1) * sigma_dd[:, None]
    q[-1] = traj.q[-1] if sigma[-1] >= traj.t[-1] else q[-1]
    T = np.stack([robot_model.fk_tcp(x) for x in q])
    n = len(q)
    kt = np.interp(np.asarray(traj.t)[traj.knots], sigma, np.arange(n))
    knots = np.unique(np.clip(np.round(kt).astype(int), 0, n - 1))
    if len(knots) < 2:
        knots = np.array([0, n - 1])
    segs = tuple(traj.segments[:len(knots) - 1]) if len(traj.segments) >= len(knots) - 1 else ("path",) * (len(knots) - 1)
    return Trajectory(robot=traj.robot, period_s=traj.period_s, t=np.arange(n) * traj.period_s, q=q, qd=qd, qdd=qdd,
                      T_base_tcp=T, limits=traj.limits, speed=speed, mode=traj.mode,
                      demo_hash=f"{traj.demo_hash}|{tag}", knots=knots, segments=segs,
                      events=retime_events(traj.events, sigma, T[:, :3, 3], traj.period_s),
                      provenance=traj.provenance)


def slow_down(robot_model, traj: Trajectory, factor: float) -> Trajectory:
    """The same path ``factor`` (0 < factor <= 1) times as fast: t' = t / factor, sampled at
    the same period. Velocities scale by factor, accelerations by factor^2, so the
    trajectory's limits hold with margin. The result has its own hash (dry-run it)."""
    if not (0.0 < factor <= 1.0):
        raise InputError(f"speed factor must be in (0, 1], got {factor}")
    if factor == 1.0:
        return traj
    dur = traj.duration_s / factor
    n = int(math.ceil(dur / traj.period_s - 1e-9)) + 1
    sigma = np.minimum(np.arange(n) * traj.period_s * factor, traj.duration_s)
    one = np.full(n, factor)
    return _resample(robot_model, traj, sigma, one, np.zeros(n), traj.speed * factor, f"slowed x{factor:g}")


@dataclass(frozen=True, eq=False)
class Resumption:
    """The rest of a trajectory from ``from_sample`` on, starting at rest.

    trajectory : the resumed trajectory (its own hash, to be dry-run)
    source_t_s : (M,) time in the original trajectory of each sample [s]
    speed : the fraction of the original timing the rest runs at
    ramp_s : how long the ramp-up from standstill takes [s]
    """
    trajectory: Trajectory
    source_t_s: np.ndarray
    from_sample: int
    ramp_s: float
    speed: float


def resume_from(robot_model, traj: Trajectory, from_sample: int, speed: float = 0.7,
                ramp_s: float | None = None) -> Resumption:
    """The path of ``traj`` from sample ``from_sample`` to its end, starting at rest.

    The samples stay on the rehearsed path; only the progress along it is re-timed: its
    rate ramps from standstill to ``speed`` (0 < speed < 1) times the original over
    ``ramp_s`` (quintic smooth step) and stays there. Running the rest slower leaves room
    (1 - speed^2 of each acceleration limit) for the ramp's own acceleration, so the
    trajectory's limits hold even where the original was time-optimal. ``ramp_s``
    default: the shortest of 0.2 s * 2^k that passes ``check_limits``."""
    if not (0 <= from_sample < len(traj)):
        raise InputError(f"cannot resume from sample {from_sample}: the trajectory has {len(traj)} samples")
    if not (0.0 < speed < 1.0):
        raise InputError(f"resume speed must be in (0, 1), got {speed}")
    t0 = float(traj.t[from_sample])
    rest = traj.duration_s - t0
    dt = traj.period_s
    tries = [ramp_s] if ramp_s is not None else [0.2 * 2 ** k for k in range(7)]
    last_err = ""
    for T_r in tries:
        n_ramp = max(int(math.ceil(T_r / dt)), 1)
        T_r = n_ramp * dt
        # progress rate f * smoothstep(tau / T_r); distance covered in the ramp: f T_r / 2
        total = T_r + max(rest - speed * T_r / 2, 0.0) / speed
        n = int(math.ceil(total / dt - 1e-9)) + 1
        tau = np.arange(n) * dt
        x = np.clip(tau / T_r, 0.0, 1.0)
        in_ramp = tau < T_r
        s_d = speed * x ** 3 * (10 - 15 * x + 6 * x ** 2)
        s_dd = np.where(in_ramp, speed * 30 * x ** 2 * (1 - x) ** 2 / T_r, 0.0)
        s = np.where(in_ramp, speed * T_r * x ** 4 * (2.5 - 3 * x + x ** 2), speed * (T_r / 2 + (tau - T_r)))
        sigma = np.minimum(t0 + s, traj.duration_s)
        done = sigma >= traj.duration_s
        s_d, s_dd = np.where(done, 0.0, s_d), np.where(done, 0.0, s_dd)
        out = _resample(robot_model, traj, sigma, s_d, s_dd, traj.speed * speed, f"resumed from sample {from_sample}")
        out = _restore_outputs(out, traj, t0)
        bad = check_limits(out)
        if not bad:
            return Resumption(out, sigma, from_sample, T_r, speed)
        last_err = str(bad[0])
    raise PlanError(f"cannot ramp up from standstill at sample {from_sample} within the limits ({last_err})")


def _restore_outputs(resumed: Trajectory, traj: Trajectory, t0: float) -> Trajectory:
    """A resumed trajectory starts with the process outputs as the original had set them by
    its source time t0 [s] (a stop put them in their safe state): an event at sample 0 for
    each output that was switched on (true or above 0)."""
    from dataclasses import replace
    from ..trajectory.events import TrajectoryEvent, output_states
    p0 = tuple(float(x) for x in resumed.T_base_tcp[0, :3, 3])
    last = {e.output: e for e in traj.events if e.t < t0}
    restore = [TrajectoryEvent(f"{last[o].name} (restored)", 0.0, 0, o, v, 0.0, 0.0, p0)
               for o, v in sorted(output_states(traj.events, t0).items()) if v]
    if not restore:
        return resumed
    return replace(resumed, events=tuple(restore) + tuple(resumed.events), trajectory_hash="")

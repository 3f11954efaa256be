"""What a stream did: the :class:`ExecutionReport` (every period's sample, timing, measured
joints and TCP, deviations, the stop and its cause, the process outputs set) and the
executed samples as CSV (:func:`execution_csv`, :func:`save_execution`)."""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass

import numpy as np

from ..files import atomic_write_text
from ..geometry import rotvec_from_matrix
from ..trajectory.model import Trajectory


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


@dataclass(frozen=True)
class OutputSwitch:
    """A process output set during a stream: in the period that sent ``sample``, ``sent_s``
    after the stream's first target [s] (robot clock), ``output`` to ``value``; ``why``: the
    event's name, or ``safe state: CAUSE``; ``due_s``: when it was to be sent (timed to a
    control tick, see ``output_send_time``; None: at its period) [s, from the first target]."""
    sample: int
    sent_s: float | None
    output: str
    value: float | bool
    why: str
    due_s: float | None = None


def _value_text(v) -> str:
    return ("on" if v else "off") if isinstance(v, bool) else f"{float(v):g}"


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

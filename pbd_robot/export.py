"""Trajectory files: the trajectory file itself (JSON) and exports for other tools.

- JSON, ``format: pbd-robot.trajectory``, ``version: 1``: robot, period, limits, speed
  factor, mode, knots and segment kinds, arrays ``t`` (M,), ``q``, ``qd``, ``qdd`` (M, 6),
  ``T_base_tcp`` (M, 4, 4), the source demonstration's hash and the trajectory's own hash,
  ``events``: the process events ``{name, t, sample, output, value, lead_s, path_s,
  taught_xyz_m}`` (:class:`~pbd_robot.trajectory.events.TrajectoryEvent`), and
  ``T_flange_tcp`` (4, 4), ``tcp_source`` and ``calibrations`` (see :mod:`.provenance`)
  when the planner recorded them.
  Floats are written with Python's shortest round-trip repr, so reading gives the same
  trajectory bit for bit; :func:`load_trajectory` checks every shape and the hash.
- CSV: a header ``t,q0,...,q5`` then one sample a line (seconds, radians).
- URScript: a program for the pendant: a ``movej`` to the first sample at replay's slow
  approach speed, then every sample as ``servoj`` at the trajectory's period (waypoint
  trajectories too: their joint moves were timed with a jerk limit and rehearsed that way;
  a ``movej`` between the waypoints would run another profile), the last sample held for
  the lookahead time, ``stopj``.
- ROS 2: a ``trajectory_msgs/JointTrajectory`` as YAML (UR joint names).
- Process events: URScript output calls inline at their samples; beside a CSV export
  ``<stem>.events.csv`` (:func:`events_csv`), beside a ROS export ``<stem>.io.json``, the
  ``ur_msgs/srv/SetIO`` calls with their times (:func:`ros_io_calls`).

Both move an arm without pbd-robot in the loop, so :func:`export_trajectory` writes them
only for a trajectory with a passing dry run of that very trajectory (its hash), as
``replay`` streams one; ``unchecked=True`` (``export --unchecked``) writes them anyway,
with a warning at the top of the file.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from .errors import DryRunFailed, InputError
from .files import as_array, as_float, atomic_write_text, check_format, field, load_document, read_text
from .robot.servo import SERVOJ_GAIN, SERVOJ_LOOKAHEAD_S
from .robot.approach import APPROACH_ACCELERATION_RAD_S2, APPROACH_SPEED_RAD_S
from .trajectory.events import TrajectoryEvent
from .trajectory.model import DOF, MODES, JointLimits, Trajectory

FORMAT = "pbd-robot.trajectory"
VERSION = 1
EXPORT_FORMATS = ("csv", "json", "urscript", "ros")
GATED_FORMATS = ("urscript", "ros")     # programs that move an arm: only after a passing dry run
UR_JOINT_NAMES = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
                  "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")


# -- the trajectory file ------------------------------------------------------------------

def trajectory_to_dict(traj: Trajectory) -> dict:
    return {
        "format": FORMAT, "version": VERSION,
        "robot": traj.robot, "period_s": traj.period_s, "speed": traj.speed, "mode": traj.mode,
        "demo_hash": traj.demo_hash, "trajectory_hash": traj.trajectory_hash,
        "duration_s": traj.duration_s, "samples": len(traj),
        "limits": traj.limits.to_dict(),
        "knots": [int(k) for k in traj.knots], "segments": list(traj.segments),
        "joint_names": list(UR_JOINT_NAMES),
        "t": traj.t.tolist(), "q": traj.q.tolist(), "qd": traj.qd.tolist(), "qdd": traj.qdd.tolist(),
        "T_base_tcp": traj.T_base_tcp.tolist(),
        **({} if traj.provenance is None else traj.provenance.to_dict()),
        "events": [e.to_dict() for e in traj.events],
    }


def save_trajectory(traj: Trajectory, path: str | os.PathLike) -> Path:
    """Write the trajectory file (JSON) atomically."""
    return atomic_write_text(path, json.dumps(trajectory_to_dict(traj), separators=(",", ":")) + "\n")


def _limits_from(doc: dict, path) -> JointLimits:
    lim = field(doc, "limits", path)
    if not isinstance(lim, dict):
        raise InputError(f"{path}: limits must be a mapping")
    arrays = [as_array(field(lim, k, path, "limits: "), (DOF,), path, f"limits.{k}")
              for k in ("q_min_rad", "q_max_rad", "qd_max_rad_s", "qdd_max_rad_s2", "qddd_max_rad_s3")]
    tcp = lim.get("tcp_speed_max_m_s")
    tcp = math.inf if tcp is None else as_float(tcp, path, "limits.tcp_speed_max_m_s", positive=True)
    for k, a in zip(("qd_max_rad_s", "qdd_max_rad_s2", "qddd_max_rad_s3"), arrays[2:]):
        if np.any(a <= 0):
            raise InputError(f"{path}: limits.{k} must be positive")
    return JointLimits(*arrays, tcp_speed_max=tcp)


def _provenance_from(doc: dict, path):
    """The Provenance of a trajectory file (None when it records none: an older file)."""
    from .geometry import is_rigid
    from .provenance import CalibrationRecord, Provenance
    if "T_flange_tcp" not in doc:
        return None
    T = as_array(doc["T_flange_tcp"], (4, 4), path, "T_flange_tcp")
    if not is_rigid(T, 1e-6):
        raise InputError(f"{path}: T_flange_tcp must be a 4x4 rigid transform")
    source = field(doc, "tcp_source", path)
    records = doc.get("calibrations", [])
    if not isinstance(source, str) or not isinstance(records, list):
        raise InputError(f"{path}: tcp_source must be a string and calibrations a list")
    return Provenance(T, source, tuple(CalibrationRecord.from_dict(r, f"{path}: calibrations[{i}]")
                                       for i, r in enumerate(records)))


def load_trajectory(path: str | os.PathLike) -> Trajectory:
    """Read a trajectory file, checking format, version, every field's shape and the
    trajectory hash (a file edited by hand is refused: its hash no longer matches)."""
    doc = load_document(path, "trajectory file")
    check_format(doc, path, FORMAT, (VERSION,))
    robot = field(doc, "robot", path)
    mode = field(doc, "mode", path)
    if not isinstance(robot, str) or not robot:
        raise InputError(f"{path}: robot must be a name")
    if mode not in MODES:
        raise InputError(f"{path}: mode must be one of {', '.join(MODES)}, got {mode!r}")
    period = as_float(field(doc, "period_s", path), path, "period_s", positive=True)
    speed = as_float(field(doc, "speed", path), path, "speed", positive=True)
    t = as_array(field(doc, "t", path), (None,), path, "t")
    m = len(t)
    if m < 1:
        raise InputError(f"{path}: t must hold at least one sample")
    q = as_array(field(doc, "q", path), (m, DOF), path, "q")
    qd = as_array(field(doc, "qd", path), (m, DOF), path, "qd")
    qdd = as_array(field(doc, "qdd", path), (m, DOF), path, "qdd")
    T = as_array(field(doc, "T_base_tcp", path), (m, 4, 4), path, "T_base_tcp")
    if np.any(np.diff(t) <= 0):
        raise InputError(f"{path}: t must increase")
    R = T[:, :3, :3]
    ortho = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((ortho > 1e-6) | (np.abs(np.linalg.det(R) - 1) > 1e-6)
                         | (np.abs(T[:, 3] - [0, 0, 0, 1]).max(axis=1) > 1e-9))
    if len(bad):
        raise InputError(f"{path}: T_base_tcp[{bad[0]}] is not a rigid 4x4 pose")
    knots = field(doc, "knots", path)
    segments = field(doc, "segments", path)
    if (not isinstance(knots, list) or not all(isinstance(k, int) and 0 <= k < m for k in knots)
            or knots != sorted(knots)):
        raise InputError(f"{path}: knots must be increasing sample indices in [0, {m})")
    if not isinstance(segments, list) or not all(isinstance(s, str) for s in segments):
        raise InputError(f"{path}: segments must be a list of names")
    if len(segments) != max(len(knots) - 1, 0):
        raise InputError(f"{path}: {len(knots)} knots need {max(len(knots) - 1, 0)} segments, got {len(segments)}")
    events_doc = doc.get("events", [])
    if not isinstance(events_doc, list):
        raise InputError(f"{path}: events must be a list")
    events = tuple(TrajectoryEvent.from_dict(e, f"{path}: events[{i}]", m) for i, e in enumerate(events_doc))
    stored = field(doc, "trajectory_hash", path)
    traj = Trajectory(provenance=_provenance_from(doc, path), robot=robot, period_s=period, t=t, q=q, qd=qd, qdd=qdd, T_base_tcp=T,
                      limits=_limits_from(doc, path), speed=speed, mode=mode,
                      demo_hash=str(field(doc, "demo_hash", path)), knots=np.asarray(knots, dtype=int),
                      segments=tuple(segments), events=events)
    if stored != traj.trajectory_hash:
        raise InputError(f"{path}: trajectory_hash does not match the content (the file was changed after "
                         f"planning; plan it again)")
    return traj


# -- CSV ----------------------------------------------------------------------------------

CSV_HEADER = "t," + ",".join(f"q{j}" for j in range(DOF))


def trajectory_csv(traj: Trajectory) -> str:
    """CSV text: header ``t,q0..q5``, then t [s] and q [rad] per sample (round-trip floats)."""
    rows = [CSV_HEADER]
    rows += [",".join(repr(float(x)) for x in (t, *q)) for t, q in zip(traj.t, traj.q)]
    return "\n".join(rows) + "\n"


def read_csv(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a CSV written by :func:`trajectory_csv`: (t (M,) [s], q (M, 6) [rad])."""
    text = read_text(path, "trajectory CSV")
    lines = [l for l in text.splitlines() if l.strip()]
    if not lines or lines[0].strip().replace(" ", "") != CSV_HEADER:
        raise InputError(f"{path}: the first line must be the header {CSV_HEADER!r}")
    data = []
    for k, line in enumerate(lines[1:], start=2):
        parts = line.split(",")
        if len(parts) != DOF + 1:
            raise InputError(f"{path}: line {k}: expected {DOF + 1} values, got {len(parts)}")
        try:
            data.append([float(x) for x in parts])
        except ValueError:
            raise InputError(f"{path}: line {k}: not a number") from None
    arr = np.asarray(data, dtype=np.float64).reshape(-1, DOF + 1)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{path}: NaN or infinite values")
    return arr[:, 0].copy(), arr[:, 1:].copy()


# -- URScript -----------------------------------------------------------------------------

def _vec(v) -> str:
    return "[" + ", ".join(f"{float(x):.6f}" for x in v) + "]"


def trajectory_urscript(traj: Trajectory, program: str = "pbd_program",
                        servo_lookahead_s: float = SERVOJ_LOOKAHEAD_S, servo_gain: float = SERVOJ_GAIN) -> str:
    """A URScript program for the trajectory (see the module docstring).

    servo_lookahead_s, servo_gain : servoj smoothing (UR ranges 0.03-0.2 s and 100-2000).

    Process events: the output call (:func:`urscript_io_call`) comes right before the
    ``servoj`` of the sample that commands it.
    """
    if not (0.03 <= servo_lookahead_s <= 0.2) or not (100 <= servo_gain <= 2000):
        raise InputError("servoj lookahead must be in [0.03, 0.2] s and gain in [100, 2000]")
    lim = traj.limits
    tcp = f"{lim.tcp_speed_max * 1e3:.1f} mm/s" if np.isfinite(lim.tcp_speed_max) else "none"
    hold = max(int(round(servo_lookahead_s / traj.period_s)), 1)
    servo = f"t={traj.period_s:g}, lookahead_time={servo_lookahead_s:g}, gain={servo_gain:g}"
    out = [f"def {program}():",
           f"  # generated by pbd-robot for {traj.robot}: {traj.mode} trajectory, {traj.duration_s:.3f} s,",
           f"  # speed factor {traj.speed:g}, trajectory {traj.trajectory_hash[:16]}, demonstration {traj.demo_hash[:16]}",
           f"  # joint limits used [rad/s, rad/s^2]: v {_vec(lim.qd_max)}, a {_vec(lim.qdd_max)}",
           f"  # TCP speed limit {tcp}",
           "  # the controller's TCP must be the one the trajectory was planned for",
           f"  movej({_vec(traj.q[0])}, a={APPROACH_ACCELERATION_RAD_S2:g}, v={APPROACH_SPEED_RAD_S:g}, r=0)"
           f"  # to the start, at replay's approach speed",
           f"  # {len(traj)} set points, one per {traj.period_s * 1e3:g} ms control cycle, as rehearsed"]
    calls = {}
    for e in traj.events:
        calls.setdefault(e.sample, []).append(f"  {urscript_io_call(e)}  # {e.name} at sample {e.sample}")
    out += calls.get(0, [])
    for k, q in enumerate(traj.q[1:], start=1):
        out += calls.get(k, [])
        out.append(f"  servoj({_vec(q)}, a=0, v=0, {servo})")
    out.append(f"  # hold the last sample {hold * traj.period_s:g} s: servoj lags its target by the lookahead time")
    out.append(f"  i = 0\n  while i < {hold}:\n    servoj({_vec(traj.q[-1])}, a=0, v=0, {servo})\n    i = i + 1\n  end")
    out.append("  stopj(2.0)")
    out += ["end", f"{program}()"]
    return "\n".join(out) + "\n"


# -- ROS 2 --------------------------------------------------------------------------------

def _yaml_float(x: float) -> str:
    s = repr(float(x))
    if "e" in s and "." not in s:      # YAML 1.1 (PyYAML) reads 1e-05 as a string
        m, e = s.split("e")
        s = f"{m}.0e{e}"
    return s


def _yaml_list(v) -> str:
    return "[" + ", ".join(_yaml_float(x) for x in v) + "]"


def trajectory_ros_yaml(traj: Trajectory, frame_id: str = "base") -> str:
    """A ``trajectory_msgs/JointTrajectory`` (ROS 2) as YAML: joint names, one point per sample
    with positions [rad], velocities [rad/s], accelerations [rad/s^2], time_from_start."""
    out = ["# trajectory_msgs/msg/JointTrajectory, generated by pbd-robot",
           f"# robot {traj.robot}, trajectory {traj.trajectory_hash}",
           "header:", "  stamp: {sec: 0, nanosec: 0}", f"  frame_id: {frame_id}",
           "joint_names: [" + ", ".join(UR_JOINT_NAMES) + "]", "points:"]
    for t, q, qd, qdd in zip(traj.t, traj.q, traj.qd, traj.qdd):
        ns = int(round(float(t) * 1e9))
        out.append(f"- positions: {_yaml_list(q)}")
        out.append(f"  velocities: {_yaml_list(qd)}")
        out.append(f"  accelerations: {_yaml_list(qdd)}")
        out.append("  effort: []")
        out.append(f"  time_from_start: {{sec: {ns // 1_000_000_000}, nanosec: {ns % 1_000_000_000}}}")
    return "\n".join(out) + "\n"


def export_trajectory(traj: Trajectory, fmt: str, path: str | os.PathLike, *, approval=None, unchecked: bool = False,
                      **options) -> Path:
    """Write ``traj`` as ``fmt`` (csv, json, urscript, ros) to ``path`` atomically.

    urscript and ros need ``approval``, the passing dry-run report of this trajectory
    (DryRunFailed otherwise, nothing written), unless ``unchecked``: then the file starts
    with a warning that it was not rehearsed."""
    if fmt not in EXPORT_FORMATS:
        raise InputError(f"export format must be one of {', '.join(EXPORT_FORMATS)}, got {fmt!r}")
    if fmt == "json":
        return save_trajectory(traj, path)
    warning = ""
    if fmt in GATED_FORMATS:
        why = approval_problem(traj, approval)
        if why and not unchecked:
            raise DryRunFailed(f"refusing to export trajectory {traj.trajectory_hash[:12]} as {fmt}: {why} "
                               f"(dry-run it first; --unchecked exports it anyway, marked as not rehearsed)")
        if why:
            warning = (f"# WARNING: NOT REHEARSED. Exported with --unchecked: {why}. Nothing has checked that this\n"
                       f"# motion is within the limits and clear of the cell. Dry-run trajectory "
                       f"{traj.trajectory_hash[:16]} before running it.\n")
    text = {"csv": trajectory_csv, "urscript": trajectory_urscript, "ros": trajectory_ros_yaml}[fmt](traj, **options)
    out = atomic_write_text(path, warning + text)
    for side, side_text in event_sidecars(traj, fmt, out).items():
        atomic_write_text(side, side_text)
    return out


def approval_problem(traj: Trajectory, approval) -> str:
    """Why ``approval`` (a dry-run report, or None) does not clear ``traj`` ('' if it does)."""
    if approval is None:
        return "it has no dry run"
    if getattr(approval, "trajectory_hash", None) != traj.trajectory_hash:
        return f"its dry run is of another trajectory ({str(getattr(approval, 'trajectory_hash', ''))[:12]})"
    if not getattr(approval, "passed", False):
        return f"its dry run failed ({getattr(approval, 'first', '')})"
    return ""


# -- process events beside the exports -------------------------------------------------------

def urscript_io_call(e) -> str:
    """The URScript call that sets an event's output (``set_standard_digital_out(0, True)``)."""
    from .process import Output
    o = Output.parse(e.output)
    fn = {"digital_out": "set_standard_digital_out", "tool_digital_out": "set_tool_digital_out",
          "analog_out": "set_standard_analog_out"}[o.kind]
    value = ("True" if e.value else "False") if o.digital else f"{float(e.value):.6g}"
    return f"{fn}({o.index}, {value})"


# ur_msgs/srv/SetIO as the UR ROS 2 driver's io_and_status_controller serves it: ``fun`` is
# one of the request's constants FUN_SET_DIGITAL_OUT = 1, FUN_SET_FLAG = 2,
# FUN_SET_ANALOG_OUT = 3, FUN_SET_TOOL_VOLTAGE = 4. Digital ``pin`` 0-17 is the controller's
# digital output bit: 0-7 standard, 8-15 configurable, 16-17 tool; analog ``pin`` 0-1 the
# standard analog outputs, ``state`` a fraction 0..1 of the range (as the driver's RTDE
# writer takes it); a digital ``state`` is 0.0 / 1.0 (STATE_OFF / STATE_ON).
ROS_SET_IO_SERVICE = "/io_and_status_controller/set_io"
ROS_FUN_SET_DIGITAL_OUT = 1
ROS_FUN_SET_ANALOG_OUT = 3
_ROS_FUN = {"digital_out": ROS_FUN_SET_DIGITAL_OUT, "tool_digital_out": ROS_FUN_SET_DIGITAL_OUT,
            "analog_out": ROS_FUN_SET_ANALOG_OUT}
_ROS_PIN_OFFSET = {"digital_out": 0, "tool_digital_out": 16, "analog_out": 0}

EVENTS_CSV_HEADER = ("event,output,value,sample,command_t_s,t_s,lead_s,path_s_m,x_m,y_m,z_m")


def events_csv(traj: Trajectory) -> str:
    """CSV text, one process event a line: name, output, value (1/0 or a fraction), the sample
    that commands it and its time [s], when the TCP reaches the place [s], the lead [s], the
    place along the path [m] and its taught position (base frame) [m]."""
    rows = [EVENTS_CSV_HEADER]
    for e in traj.events:
        value = (1 if e.value else 0) if isinstance(e.value, bool) else repr(float(e.value))
        rows.append(",".join(str(x) for x in (e.name, e.output, value, e.sample, repr(e.sample * traj.period_s),
                                               repr(e.t), repr(e.lead_s), repr(e.path_s), *map(repr, e.taught_xyz_m))))
    return "\n".join(rows) + "\n"


def ros_io_calls(traj: Trajectory) -> dict:
    """The ROS sidecar: every process event as a ``ur_msgs/srv/SetIO`` call with the time
    from the trajectory's start at which to make it (the commanding sample's time)."""
    from .process import Output
    calls = []
    for e in traj.events:
        o = Output.parse(e.output)
        ns = int(round(e.sample * traj.period_s * 1e9))
        state = (1.0 if e.value else 0.0) if o.digital else float(e.value)
        calls.append({"time_from_start": {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000},
                      "t_s": e.sample * traj.period_s, "sample": e.sample, "event": e.name, "output": e.output,
                      "fun": _ROS_FUN[o.kind], "pin": _ROS_PIN_OFFSET[o.kind] + o.index, "state": state})
    return {"format": "pbd-robot.ros-io", "version": 1, "trajectory_hash": traj.trajectory_hash,
            "service": ROS_SET_IO_SERVICE, "type": "ur_msgs/srv/SetIO", "calls": calls}


def event_sidecars(traj: Trajectory, fmt: str, path: Path) -> dict[Path, str]:
    """Files written beside an export when the trajectory has process events: CSV ->
    ``<stem>.events.csv``, ROS -> ``<stem>.io.json`` (URScript carries its calls inline)."""
    if not traj.events:
        return {}
    path = Path(path)
    if fmt == "csv":
        return {path.with_name(path.stem + ".events.csv"): events_csv(traj)}
    if fmt == "ros":
        return {path.with_name(path.stem + ".io.json"): json.dumps(ros_io_calls(traj), indent=1) + "\n"}
    return {}

"""Planning a demonstration file with the user's options: what ``pbd-robot plan``,
``pbd-robot replay DEMO`` and the operator's station all call.

:class:`PlanOptions` holds the options in the units the user gives them (``--speed``,
``--tcp-speed-mm-s``, ``--tcp``, ...), with the command's defaults; :func:`plan_demonstration`
reads the calibrations and chooses the robot's TCP (:func:`pbd_robot.provenance.plan_inputs`),
reads the cell, builds the :class:`~pbd_robot.trajectory.PlanRequest` and plans it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .errors import InputError


@dataclass(frozen=True)
class PlanOptions:
    """The options of ``pbd-robot plan`` (same names, units and defaults).

    robot : robot name or description file; mode : "continuous" | "waypoints";
    segments : waypoint mode, "joint" | "linear"; speed : factor in (0, 1] on the limits;
    tcp_speed_mm_s : TCP speed limit at speed 1 [mm/s]; keep_timing : at least as long as
    demonstrated; tool_tcp_mm (3,) [mm] and tool_tcp_rotvec_deg (3,) [deg] : the robot TCP
    in the teaching tool's frame (None: the pointer tip); q_start_rad (6,) : IK start [rad];
    dwell_s [s], dwell_tolerance_mm [mm] : what a dwell is; hold_s : rest at each dwell [s];
    no_stops : continuous mode passes the dwells without stopping; tcp : the robot's TCP as on
    the pendant, "X,Y,Z,RX,RY,RZ" [m, rad], and tcp_file : the same from a pbd-robot.tcp
    file (both None: the hand-eye file's T_flange_tool, see :func:`pbd_robot.tcp.choose_tcp`)
    """
    robot: str = "ur5e"
    mode: str = "continuous"
    segments: str = "joint"
    speed: float = 0.5
    tcp_speed_mm_s: float = 250.0
    keep_timing: bool = False
    tool_tcp_mm: tuple[float, float, float] | None = None
    tool_tcp_rotvec_deg: tuple[float, float, float] | None = None
    q_start_rad: tuple[float, ...] | None = None
    dwell_s: float = 0.5
    dwell_tolerance_mm: float = 1.5
    hold_s: float = 0.2
    no_stops: bool = False
    tcp: str | None = None
    tcp_file: str | None = None

    def __post_init__(self):
        if not (0 < self.speed <= 1):
            raise InputError(f"--speed must be in (0, 1], got {self.speed}")
        if not self.hold_s >= 0:
            raise InputError(f"--hold-s must not be negative, got {self.hold_s}")
        if self.mode not in ("continuous", "waypoints"):
            raise InputError(f"--mode must be continuous or waypoints, got {self.mode!r}")
        if self.segments not in ("joint", "linear"):
            raise InputError(f"--segments must be joint or linear, got {self.segments!r}")
        if self.q_start_rad is not None and len(self.q_start_rad) != 6:
            raise InputError(f"--q-start-rad needs 6 joints, got {len(self.q_start_rad)}")

    def T_tool_tcp(self) -> np.ndarray | None:
        """(4, 4) robot TCP in the tool frame [m], or None (the pointer tip)."""
        from .geometry import make_T, matrix_from_rotvec
        if not (self.tool_tcp_mm or self.tool_tcp_rotvec_deg):
            return None
        p = np.array(self.tool_tcp_mm or (0.0, 0.0, 0.0), dtype=float) * 1e-3
        rv = np.radians(np.array(self.tool_tcp_rotvec_deg or (0.0, 0.0, 0.0), dtype=float))
        return make_T(matrix_from_rotvec(rv), p)

    def request(self, demo, robot, inputs, process=None, cell=None):
        """The PlanRequest for ``demo`` (a Demonstration) on ``robot`` (a RobotModel with its
        TCP), with ``inputs`` (PlanInputs: T_base_cam, TCP source, calibrations), the cell's
        ``process`` map (event -> output) and ``cell`` (the dry run's Cell), each or None."""
        from .trajectory import PathSettings, PlanRequest, WaypointSettings
        return PlanRequest(demo=demo, robot=robot, T_base_cam=inputs.T_base_cam, T_tool_tcp=self.T_tool_tcp(),
                           tcp_source=inputs.tcp_source, calibrations=inputs.calibrations,
                           mode=self.mode, segment=self.segments, speed=self.speed,
                           tcp_speed_max_m_s=self.tcp_speed_mm_s * 1e-3, keep_timing=self.keep_timing,
                           q_seed=None if self.q_start_rad is None else np.array(self.q_start_rad, dtype=float),
                           waypoint=WaypointSettings(dwell_s=self.dwell_s, dwell_m=self.dwell_tolerance_mm * 1e-3),
                           path=PathSettings(stop_at_dwells=not self.no_stops, hold_s=self.hold_s),
                           process=process, cell=cell)


def plan_demonstration(demo, options: PlanOptions = PlanOptions(), handeye_path: str | os.PathLike | None = None,
                       cell_path: str | os.PathLike | None = None, *, where: str = "the demonstration",
                       on_message: Callable[[str], None] | None = None):
    """Plan ``demo`` (a Demonstration, e.g. ``read_demo(path).demo``) with ``options``;
    the PlanResult.

    handeye_path : the hand-eye calibration with T_base_cam (and T_flange_tool); cell_path :
    the cell file, whose table and boxes the arm's configuration keeps clear of and whose
    process section maps the demonstration's events to outputs (defaults: calib/handeye.yaml,
    calib/cell.yaml, or the shipped ones); where : the demonstration's file name, for
    messages; on_message : gets the lines for the user (the TCP used, notes on the
    calibrations)."""
    from .dryrun import load_cell_or_default
    from .kinematics import load_robot
    from .process import load_process_map
    from .provenance import plan_inputs
    from .resources import default_file
    from .tcp import describe
    from .trajectory import plan
    inputs = plan_inputs(demo.metadata, where, handeye_path, options.tcp, options.tcp_file)
    for line in (f"robot TCP: {describe(inputs.T_flange_tcp)} (from {inputs.tcp_source})",) + inputs.notes:
        if on_message is not None:
            on_message(line)
    robot = load_robot(options.robot).with_tcp(inputs.T_flange_tcp)
    process = load_process_map(cell_path or default_file("calib", "cell.yaml"))
    return plan(options.request(demo, robot, inputs, process, load_cell_or_default(cell_path)))

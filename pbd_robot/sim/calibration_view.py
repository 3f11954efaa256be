"""Stand-ins for recording a camera-to-robot calibration on the synthetic cell.

- :class:`LiveSyntheticSource`: the synthetic rig filming the teaching tool wherever it is
  *now* (a ``StereoSource``): ``pose_now()`` gives the true ``T_cam_tool`` at each read.
  With the tool bolted to an arm, :func:`tool_on_arm` makes that the arm's measured flange
  (the simulated arm, or the UR controller stand-in as its client reads it) times the
  synthetic cell's true mounting, seen from the cell's true camera pose.
- :class:`SimulatedJogger`: the operator at the pendant, for ``record_jogged``: before each
  sample it moves the simulated arm to the next of a list of poses.
- :class:`SimulatedToucher`: the operator touching points, for ``record_touch``: it holds the
  hand-held tool's tip on point k (tilted to face the cameras), then moves the simulated
  arm's TCP onto the same point.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry import inv_T, make_T
from .operator import true_flange_tool


class LiveSyntheticSource:
    """Frame pairs of the synthetic rig rendering the tool at ``pose_now()`` (true
    T_cam_tool (4, 4) [m], or None: out of view) at the moment of each read.

    rig : the TRUE rig (default :func:`~pbd_robot.sim.stereo_rig.default_rig`)
    fps : the pairs' times advance by 1 / fps [s]; seed : sensor noise
    """

    def __init__(self, pose_now: Callable[[], np.ndarray | None], *, rig=None, tool=None, fps: float = 30.0,
                 seed: int = 0, supersample: int = 2):
        from ..sim.stereo_rig import default_rig
        from ..tool import load_tool
        self.pose_now = pose_now
        self.rig = rig or default_rig()
        self.tool = tool or load_tool()
        self.fps, self.seed, self.supersample = float(fps), int(seed), int(supersample)
        self.name = "synthetic rig (live)"
        self.dropped_pairs = 0
        self._n = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass

    def read(self):
        from ..vision.sources import FramePair
        from .source import render_pair
        T = self.pose_now()
        k = self._n
        self._n += 1
        left, right = render_pair(self.rig, T, self.tool, None, self.seed, 20000 + k, self.supersample)
        return FramePair(k, k / self.fps, left, right, truth=None if T is None else np.array(T))




def tool_on_arm(robot, flange_model, T_base_cam_true: np.ndarray, T_flange_tool_true: np.ndarray
                ) -> Callable[[], np.ndarray]:
    """``pose_now`` of a tool bolted to ``robot``'s flange: true T_cam_tool from the arm's
    measured joints (``robot.joint_positions()``), the flange model (zero TCP), the true
    camera pose and the true mounting."""
    T_cam_base = inv_T(np.asarray(T_base_cam_true))
    X = np.asarray(T_flange_tool_true)
    return lambda: T_cam_base @ flange_model.fk(np.asarray(robot.joint_positions())) @ X


def start_joints(flange_model, cell=None, T_flange_tool: np.ndarray | None = None) -> np.ndarray:
    """Joints that put the tool on the flange at the synthetic cell's work centre, facing the
    cameras (where an operator would jog the arm before a calibration tour) [rad]."""
    from .operator import SyntheticCell
    cell = cell or SyntheticCell()
    X = true_flange_tool() if T_flange_tool is None else np.asarray(T_flange_tool)
    T_base_tool = make_T(cell.tool_orientation(np.array([0.0, 0.0, 1.0])), np.asarray(cell.work_center_m))
    return flange_model.ik(T_base_tool @ inv_T(X))


def touch_points(cell=None) -> np.ndarray:
    """(8, 3) points around the synthetic cell's work centre, base frame [m]: spread over
    0.24 x 0.20 m and 20-150 mm above the table, not on one plane (for ``record_touch``)."""
    from .operator import SyntheticCell
    c = np.asarray((cell or SyntheticCell()).work_center_m, dtype=float)
    offsets = np.array([[-0.12, -0.10, 0.02], [0.12, -0.10, 0.08], [0.12, 0.10, 0.03], [-0.12, 0.10, 0.10],
                        [0.0, 0.0, 0.15], [0.06, -0.04, 0.05], [-0.06, 0.05, 0.12], [0.0, 0.10, 0.06]])
    return np.column_stack([c[0] + offsets[:, 0], c[1] + offsets[:, 1], offsets[:, 2]])


def touch_start_joints(tcp_model, cell=None) -> np.ndarray:
    """Joints with the TCP pointing down 0.25 m above the synthetic cell's work centre, elbow
    up (the branch from which the IK of the touch points keeps the arm clear of the table) [rad]."""
    from .operator import SyntheticCell
    c = np.asarray((cell or SyntheticCell()).work_center_m, dtype=float)
    elbow_up = np.array([0.0, -1.0, -1.5, -2.2, 1.57, 0.0])
    return tcp_model.ik(make_T(np.diag([1.0, -1.0, -1.0]), [c[0], c[1], 0.25]), elbow_up)


class SimulatedJogger:
    """``ready(k)`` for ``record_jogged`` on a SimRobot: moves the arm to ``poses[k]``
    (T_base_flange (4, 4) [m]) at ``speed`` [rad/s] and says yes; no once the list is done."""

    def __init__(self, robot, flange_model, poses: Sequence[np.ndarray], speed: float = 1.0):
        self.robot, self.model, self.poses, self.speed = robot, flange_model, list(poses), speed

    def __call__(self, k: int) -> bool:
        if k >= len(self.poses):
            return False
        q = self.model.ik(self.poses[k], np.asarray(self.robot.joint_positions()))
        self.robot.move_joint(q, self.speed, 2.0 * self.speed)
        return True


class SimulatedToucher:
    """``ready(k, half)`` for ``record_touch``: points (N, 3) in the base frame [m].

    "tool": the hand-held tool's tip on point k, axis tilted ``tilt_rad`` from vertical in
    a direction that changes per point, markers facing the cameras (``hand_pose`` is the
    true T_cam_tool, for a :class:`LiveSyntheticSource`); "robot": the arm's TCP
    (``tcp_model``'s TCP, pointing down) moved onto point k."""

    def __init__(self, robot, tcp_model, points: np.ndarray, cell=None, tilt_rad: float = math.radians(15.0)):
        from .operator import SyntheticCell
        self.robot, self.model = robot, tcp_model
        self.points = np.asarray(points, dtype=float)
        self.cell = cell or SyntheticCell()
        self.tilt_rad = tilt_rad
        self.T_cam_tool: np.ndarray | None = None

    def hand_pose(self) -> np.ndarray | None:
        return self.T_cam_tool

    def __call__(self, k: int, half: str) -> bool:
        if k >= len(self.points):
            return False
        p = self.points[k]
        if half == "tool":
            az = 2.0 * math.pi * k / max(len(self.points), 1)
            n = Rotation.from_rotvec(self.tilt_rad * np.array([math.cos(az), math.sin(az), 0.0])).apply([0, 0, 1.0])
            R = self.cell.tool_orientation(n)
            self.T_cam_tool = inv_T(self.cell.T_base_cam) @ make_T(R, p)
        else:
            self.T_cam_tool = None          # the operator takes the tool away
            R_down = np.diag([1.0, -1.0, -1.0])
            q = self.model.ik(make_T(R_down, p), np.asarray(self.robot.joint_positions()))
            self.robot.move_joint(q, 1.0, 2.0)
        return True

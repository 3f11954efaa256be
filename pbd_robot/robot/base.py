"""The ``Robot`` protocol: what every arm backend offers, real or simulated.

A Robot is a context manager: leaving the ``with`` block (normally, on an exception or
on Ctrl-C) always stops the arm and disconnects. Units: joints [rad], poses (4, 4)
``T_base_tcp`` [m], speeds [rad/s], accelerations [rad/s^2], times [s].

Commands never raise for a robot fault (protective stop, emergency stop, lost
connection): the controller simply stops obeying, and :meth:`Robot.state` /
:meth:`Robot.fault` say what happened. Callers check the state after every command
(:func:`pbd_robot.robot.stream.stream` does, once per control period).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


class RobotState(str, enum.Enum):
    """What the controller reports."""
    OK = "ok"
    PROTECTIVE_STOP = "protective stop"
    EMERGENCY_STOP = "emergency stop"
    DISCONNECTED = "disconnected"


@dataclass(frozen=True)
class Settle:
    """How a stream ends on a backend whose servo lags its target: the last sample is held
    (sent every period) for at least ``min_s`` [s], then until every measured joint is
    within ``tolerance_rad`` [rad] of it, for at most ``max_s`` [s] in all."""
    min_s: float
    max_s: float
    tolerance_rad: float


@runtime_checkable
class Robot(Protocol):
    """An arm that can be streamed to.

    name : the robot description's name ("ur5e"), must match the trajectory's
    address : where it is ("sim", "ur://192.168.1.10")
    period_s : control period of :meth:`servo` [s]
    moves_hardware : True for a real arm (a passing dry run is required before streaming)
    """
    name: str
    address: str
    period_s: float
    moves_hardware: bool

    def __enter__(self) -> "Robot": ...
    def __exit__(self, *exc) -> None: ...

    def joint_positions(self) -> np.ndarray:
        """(6,) measured joints [rad]."""

    def tcp_pose(self) -> np.ndarray:
        """(4, 4) measured T_base_tcp [m]."""

    def move_joint(self, q: np.ndarray, speed: float, acceleration: float) -> None:
        """Move to joints q (6,) [rad], linear in joint space, leading axis at most ``speed``
        [rad/s] and ``acceleration`` [rad/s^2]; blocks until there or stopped by a fault.
        Ends any servo stream first."""

    def servo(self, q: np.ndarray) -> None:
        """One control period of streaming: target q (6,) [rad]; returns when the period is over."""

    def stop(self) -> None:
        """Stop moving now (ends a servo stream; decelerates). Safe to call in any state."""

    def state(self) -> RobotState:
        """The controller's state now."""

    def fault(self) -> str:
        """Why the state is not OK ('' when it is)."""

    def time_s(self) -> float:
        """The clock the stream is paced by [s] (monotonic)."""

    def close(self) -> None:
        """Stop and disconnect (idempotent)."""


class RobotBase:
    """Context-manager plumbing shared by the backends: ``__exit__`` stops, then closes,
    whatever happened inside the block."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.stop()
        finally:
            self.close()

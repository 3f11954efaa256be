"""The ``Robot`` protocol: what every arm backend offers, real or simulated.

A Robot is a context manager: leaving the ``with`` block (normally, on an exception or
on Ctrl-C) always stops the arm and disconnects. Units: joints [rad], poses (4, 4)
``T_base_tcp`` [m], speeds [rad/s], accelerations [rad/s^2], times [s].

Commands never raise for a robot fault (protective stop, emergency stop, lost
connection): the controller simply stops obeying, and :meth:`Robot.state` /
:meth:`Robot.fault` say what happened. Callers check the state after every command
(:func:`pbd_robot.robot.stream.stream` does, once per control period).

Pacing: :meth:`Robot.servo` only sends a target; the caller keeps the schedule with
:meth:`Robot.wait_until` on the robot's clock (:meth:`Robot.time_s`), so everything it does
in a period (state checks, readings, progress output) lies inside that period.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass
from typing import Callable, Protocol, runtime_checkable

import numpy as np

# move_joint's jerk limit per unit of its acceleration limit [1/s] (rest to rest along the
# joint line; UR's movej itself has no jerk limit)
MOVE_JERK_PER_ACCELERATION = 10.0

# sleep_until: time.sleep wakes up to ~0.1 ms late, so the last SPIN_S are spun
SPIN_S = 2e-4


def sleep_until(t_s: float, clock=time.monotonic, sleep=time.sleep) -> None:
    """Block until ``clock()`` >= ``t_s`` [s]: ``sleep`` to within SPIN_S of it, then spin.
    Returns at once when that time has passed."""
    while True:
        d = t_s - clock()
        if d <= 0:
            return
        if d > SPIN_S:
            sleep(d - SPIN_S)


@dataclass(frozen=True, eq=False)
class Measurement:
    """One reading of the arm, all from the same controller state.

    timestamp_s : when the controller took it, on the controller's clock [s] (UR: the RTDE
        ``timestamp``, time since the controller started)
    q : (6,) measured joints [rad]; qd : (6,) measured joint speeds [rad/s] (UR: ``actual_qd``)
    """
    timestamp_s: float
    q: np.ndarray
    qd: np.ndarray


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
    model : the RobotModel (with the TCP) the arm is driven with
    address : where it is ("sim", "ur://192.168.1.10")
    period_s : control period of :meth:`servo` [s]
    moves_hardware : True for a real arm (a passing dry run is required before streaming)
    """
    name: str
    address: str
    period_s: float
    moves_hardware: bool
    model: object

    def __enter__(self) -> "Robot": ...
    def __exit__(self, *exc) -> None: ...

    def joint_positions(self) -> np.ndarray:
        """(6,) measured joints [rad]."""

    def tcp_pose(self) -> np.ndarray:
        """(4, 4) measured T_base_tcp [m]."""

    def move_joint(self, q: np.ndarray, speed: float, acceleration: float,
                   should_stop: Callable[[], str] | None = None) -> str:
        """Move to joints q (6,) [rad] along the straight joint line, leading axis at most
        ``speed`` [rad/s] and ``acceleration`` [rad/s^2], from rest to rest; blocks until
        there or stopped by a fault. Ends any servo stream first. ``should_stop()`` is asked
        once per control period while moving: a non-empty answer stops the arm (as
        :meth:`stop`) in that period and is returned; '' otherwise."""

    def measure(self) -> Measurement:
        """The joints, their speeds and when the controller measured them."""

    def servo(self, q: np.ndarray) -> None:
        """Send one streaming target q (6,) [rad] for the coming control period; returns at
        once (a simulated arm advances its clock by that period)."""

    def wait_until(self, t_s: float) -> None:
        """Block until :meth:`time_s` reads ``t_s`` [s] (returns at once if it has passed)."""

    def stop(self) -> None:
        """Stop moving now (ends a servo stream; decelerates). Safe to call in any state."""

    def state(self) -> RobotState:
        """The controller's state now."""

    def fault(self) -> str:
        """Why the state is not OK ('' when it is)."""

    def time_s(self) -> float:
        """The clock the stream is paced by [s] (monotonic; this computer's for a real arm)."""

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

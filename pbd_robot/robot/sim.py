"""``SimRobot``: the PyBullet arm behind the Robot protocol, stepping at the control period.

The simulated controller does what a UR controller does for the faults it can see:
a collision (any self or cell contact closer than the cell's clearances) or an injected
protective stop puts it into a protective stop, an injected emergency stop or connection
loss into those states, and a servo stream that brings no target for longer than the
watchdog time trips the watchdog (a protective stop). In every case the arm is stopped
in the period the fault is seen: the joints hold the measured position from the next
physics step on. Commands are ignored afterwards, as on the real controller.

Faults for tests are injected with :class:`SimFaults` (times on the robot's clock [s],
which starts at 0 and advances one period per :meth:`SimRobot.servo` and per period of
a :meth:`SimRobot.move_joint`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..errors import InputError
from ..sim.arm import Box, Cell, PyBulletArm
from .base import MOVE_JERK_PER_ACCELERATION, Measurement, RobotBase, RobotState


@dataclass(frozen=True)
class SimFaults:
    """Faults to inject.

    protective_stop_at_s : the controller enters a protective stop at this time [s]
    emergency_stop_at_s : ... an emergency stop
    disconnect_at_s : ... the connection is lost
    stall_at_s, stall_s : the target stream stalls at this time for this long [s] (the
        targets of that period arrive ``stall_s`` late)
    boxes : extra collision boxes put into the cell (e.g. one in the path)
    """
    protective_stop_at_s: float | None = None
    emergency_stop_at_s: float | None = None
    disconnect_at_s: float | None = None
    stall_at_s: float | None = None
    stall_s: float = 0.0
    boxes: tuple[Box, ...] = ()


@dataclass(frozen=True)
class StopEvent:
    """A stop of the arm: when the fault was seen and when the stop was issued (robot clock [s])."""
    cause: str
    seen_s: float
    issued_s: float


class SimRobot(RobotBase):
    """A :class:`PyBulletArm` behind the Robot protocol.

    robot : robot name or RobotModel; period_s : control period (default the robot's)
    q0 : (6,) start joints [rad]; cell : the Cell (default table at z = 0)
    T_flange_tcp : (4, 4) TCP offset [m]; faults : SimFaults
    watchdog_s : a servo stream with no target for longer than this trips the watchdog [s]
    """
    moves_hardware = False

    def __init__(self, robot="ur5e", period_s: float | None = None, q0=None, cell: Cell | None = None,
                 T_flange_tcp=None, faults: SimFaults = SimFaults(), watchdog_s: float = 0.05):
        cell = cell if cell is not None else Cell()
        if faults.boxes:
            cell = replace(cell, boxes=tuple(cell.boxes) + tuple(faults.boxes), name=cell.name + " + injected boxes")
        if not watchdog_s > 0:
            raise InputError(f"watchdog_s must be positive, got {watchdog_s}")
        self.arm = PyBulletArm(robot, period_s=period_s, q0=q0, cell=cell, T_flange_tcp=T_flange_tcp)
        self.model = self.arm.model
        self.name = self.arm.model.name
        self.address = "sim"
        self.period_s = self.arm.period_s
        self.faults = faults
        self.watchdog_s = float(watchdog_s)
        self._state = RobotState.OK
        self._fault = ""
        self._stalled = False
        self._servoing = False
        self.stops: list[StopEvent] = []
        self.servo_calls = 0
        self.outputs: dict[str, float | bool] = {}              # process outputs now
        self.output_log: list[tuple[float, str, float | bool]] = []   # (robot clock [s], output, value)

    # -- Robot protocol
    def joint_positions(self) -> np.ndarray:
        return self.arm.q()

    def measure(self) -> Measurement:
        return Measurement(self.arm.time_s, self.arm.q(), self.arm.qd())

    def tcp_pose(self) -> np.ndarray:
        return self.arm.T_base_tcp()

    def wait_until(self, t_s: float) -> None:
        """The simulated clock advances by a period per :meth:`servo`; a wait for a later
        time lets the arm hold its target until then."""
        while self.time_s() < t_s - 1e-9:
            self._period()

    def state(self) -> RobotState:
        return self._state

    def fault(self) -> str:
        return self._fault

    def time_s(self) -> float:
        return self.arm.time_s

    def servo(self, q) -> None:
        q = self.arm._joint_vector(q, "servo target")
        self.servo_calls += 1
        if self._state is not RobotState.OK:
            self._period()              # the controller ignores targets once stopped
            return
        f = self.faults
        if f.stall_at_s is not None and not self._stalled and self.time_s() >= f.stall_at_s - 1e-12:
            self._stalled = True
            n_late = int(round(f.stall_s / self.period_s))
            # the stream brings nothing for n_late periods: the arm holds its last target
            for k in range(n_late):
                self._period()
                if self._state is not RobotState.OK:
                    return
                if (k + 1) * self.period_s > self.watchdog_s + 1e-12:
                    self._trip(RobotState.PROTECTIVE_STOP,
                               f"watchdog: no servo target for {(k + 1) * self.period_s * 1e3:.0f} ms "
                               f"(limit {self.watchdog_s * 1e3:.0f} ms): the stream stalled")
                    return
        self._servoing = True
        self.arm.command(q)
        self._period()

    def move_joint(self, q, speed: float, acceleration: float, should_stop=None) -> str:
        from ..trajectory.timing import time_joint_line
        q = self.arm._joint_vector(q, "move target")
        if not (speed > 0 and acceleration > 0):
            raise InputError(f"move_joint: speed and acceleration must be positive, got {speed}, {acceleration}")
        self._servoing = False
        if self._state is not RobotState.OK:
            return ""
        L = self.arm.model.limits
        if not L.within(q, tol=1e-9):
            raise InputError(f"move_joint: target {np.round(q, 4).tolist()} is outside the joint limits")
        # the straight joint line, as stream's approach_move rehearses it (and UR's movej runs)
        move = time_joint_line(self.arm.q(), q, speed, acceleration, MOVE_JERK_PER_ACCELERATION * acceleration,
                               self.period_s)
        for qk in move.q[1:]:
            self.arm.command(qk)
            self._period()
            if self._state is not RobotState.OK:
                return ""
            why = should_stop() if should_stop is not None else ""
            if why:
                self.stop()
                return why
        return ""

    def set_output(self, output: str, value) -> None:
        """Set a process output (``digital_out[0]`` ...); recorded with the robot clock in
        ``output_log``. Refused once the connection is lost, as a real controller would be."""
        from ..errors import RobotFault
        from ..process import Output
        o = Output.parse(output)
        if self._state is RobotState.DISCONNECTED:
            raise RobotFault(f"sim: cannot set {output}: connection lost")
        value = bool(value) if o.digital else float(value)
        self.outputs[o.name] = value
        self.output_log.append((self.time_s(), o.name, value))

    def stop(self) -> None:
        """Hold the measured position (one period to come to rest); the stream ends."""
        if not self.arm.connected:
            return
        self._servoing = False
        self._halt()

    def close(self) -> None:
        self.arm.close()

    # -- simulation
    def idle(self, duration_s: float) -> None:
        """Let time pass holding the current target (faults still apply)."""
        for _ in range(int(round(duration_s / self.period_s))):
            self._period()

    def _period(self) -> None:
        """Advance one control period, then look for faults (as the controller does)."""
        self.arm.step()
        if self._state is not RobotState.OK:
            return
        t = self.time_s() + 1e-12
        f = self.faults
        if f.emergency_stop_at_s is not None and t >= f.emergency_stop_at_s:
            self._trip(RobotState.EMERGENCY_STOP, f"emergency stop (injected at t = {f.emergency_stop_at_s:.3f} s)")
        elif f.disconnect_at_s is not None and t >= f.disconnect_at_s:
            self._trip(RobotState.DISCONNECTED, f"connection lost (injected at t = {f.disconnect_at_s:.3f} s)")
        elif f.protective_stop_at_s is not None and t >= f.protective_stop_at_s:
            self._trip(RobotState.PROTECTIVE_STOP, f"protective stop (injected at t = {f.protective_stop_at_s:.3f} s)")
        else:
            hits = self.arm.contacts()
            if hits:
                self._trip(RobotState.PROTECTIVE_STOP, f"protective stop: collision: {hits[0]}")

    def _trip(self, state: RobotState, cause: str) -> None:
        self._state, self._fault = state, cause
        self._halt(cause)

    def _halt(self, cause: str = "stop requested") -> None:
        seen = self.time_s()
        self.arm.command(self.arm.q())
        self.arm._prev_target = self.arm.target      # hold from the next physics step on
        self.arm.step()
        self.stops.append(StopEvent(cause, seen, seen))

    def __repr__(self) -> str:
        return f"SimRobot({self.name!r}, state={self._state.value!r})"

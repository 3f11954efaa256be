"""The stand-in's implementation of ur_rtde's control script (``rtde_control.script``): the
RTDE registers and the register handshake of its commands, run once per control period."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from ...errors import UnreachableError
from ...geometry import make_T, matrix_from_rotvec, rotvec_from_matrix
from ..ur_motion import IDLE, SERVO, SPEED, movej_path, movel_poses
from .codes import (CMD_GET_TCP_OFFSET, CMD_IS_STEADY, CMD_MOVEJ, CMD_MOVEJ_IK, CMD_MOVEL, CMD_MOVEL_FK, CMD_NONE,
                    CMD_PROTECTIVE_STOP, CMD_SERVOJ, CMD_SERVO_STOP, CMD_SET_WATCHDOG, CMD_SPEEDJ, CMD_SPEED_STOP,
                    CMD_STOPJ, CMD_STOPL, CMD_STOP_SCRIPT, CMD_WATCHDOG, REALTIME_CMDS, SCRIPT_DONE, SCRIPT_READY)

if TYPE_CHECKING:
    from .controller import URController


@dataclass
class Registers:
    """RTDE general-purpose registers (48 of each), as the controller holds them."""
    in_int: list = field(default_factory=lambda: [0] * 48)
    in_double: list = field(default_factory=lambda: [0.0] * 48)
    out_int: list = field(default_factory=lambda: [0] * 48)
    out_double: list = field(default_factory=lambda: [0.0] * 48)


class ControlScript:
    """The stand-in's implementation of ur_rtde's ``rtde_control.script``: the register
    handshake and the commands, run once per control period by the controller.

    Non-realtime commands: process once, then ``output_int_register_0`` = 2 (done) when the
    work is complete (a blocking move: when it ends); the client's clear (command 0) makes
    it 1 (ready). Realtime commands (servoJ, speedJ, ...) are processed every period and
    leave it at 1. ``output_int_register_2`` carries async progress as the script encodes it.
    """

    def __init__(self, ctl: "URController", int_offset: int, float_offset: int):
        self.ctl = ctl
        self.oi, self.of = int_offset, float_offset
        self.executing = False
        self.waiting: Callable[[], bool] | None = None   # blocking op: done when it returns True
        self.pending_plan: tuple[dict, bool] | None = None  # movel IK being computed
        self.async_move = False
        self._wr_count = 0
        self._op_id = 0
        self.running = True
        self.set_out_int(0, SCRIPT_READY)
        self.async_progress(-1)

    # registers with the script's offsets
    def in_int(self, i: int) -> int:
        return self.ctl.regs.in_int[i + self.oi]

    def in_d(self, i: int) -> float:
        return self.ctl.regs.in_double[i + self.of]

    def set_out_int(self, i: int, v: int) -> None:
        self.ctl.regs.out_int[i + self.oi] = int(v)

    def set_out_d(self, i: int, v: float) -> None:
        self.ctl.regs.out_double[i + self.of] = float(v)

    def q_in(self, i0: int = 0) -> np.ndarray:
        return np.array([self.in_d(i0 + k) for k in range(6)])

    def async_progress(self, value: int) -> None:
        self._wr_count = (self._wr_count + 1) % 128
        if value == 0:
            self._op_id = (self._op_id + 1) % 128
        reg = self._wr_count * 65536 + self._op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.set_out_int(2, reg)

    def fail(self, message: str) -> None:
        """A runtime error in the script: the program stops (as URScript errors do)."""
        self.ctl.log(f"control script: {message}; program stopped")
        self.ctl.stop_program()

    # one period
    def tick(self) -> None:
        m = self.ctl.motion
        if self.async_move and m.path_done and m.mode != "stopping":
            self.async_move = False
            self.async_progress(-1)
        if self.pending_plan is not None and self._take_plan():
            return
        if self.waiting is not None:
            if self.waiting():
                self.waiting = None
                self.set_out_int(0, SCRIPT_DONE)
            return
        cmd = self.in_int(0)
        if cmd in REALTIME_CMDS:
            self.process(cmd)
            if self.running:
                self.set_out_int(0, SCRIPT_READY)
        elif cmd == CMD_NONE:
            self.executing = False
            self.set_out_int(0, SCRIPT_READY)
        elif not self.executing:
            self.executing = True
            self.process(cmd)

    def _done_now(self) -> None:
        self.set_out_int(0, SCRIPT_DONE)

    def _wait_motion(self) -> None:
        m = self.ctl.motion
        self.waiting = lambda: m.mode == IDLE

    def _start_move(self, path: np.ndarray, asynchronous: bool) -> None:
        m = self.ctl.motion
        if m.mode in (SERVO, SPEED):
            self.fail("another thread is already controlling the robot (servoj/speedj running: "
                      "call servoStop/speedStop before a move)")
            return
        m.follow(path)
        if asynchronous:
            self.async_move = True
            self.async_progress(0)
            self._done_now()
        else:
            self._wait_motion()

    def _plan_in_background(self, poses: np.ndarray, q_start: np.ndarray, asynchronous: bool) -> None:
        """IK along a movel path (N samples, ~0.1 ms each) off the control loop, with the
        controller's planning copy of the model; :meth:`tick` starts the move when it is ready."""
        holder: dict = {}

        def work():
            try:
                holder["result"] = self.ctl.planner.ik_path(poses, q_start)
            except Exception as e:       # reported by the script as a runtime error
                holder["error"] = e
            holder["done"] = True
        self.pending_plan = (holder, asynchronous)
        threading.Thread(target=work, name="movel-planner", daemon=True).start()

    def _take_plan(self) -> bool:
        """True while a movel plan is still being computed."""
        holder, asynchronous = self.pending_plan
        if "done" not in holder:
            return True
        self.pending_plan = None
        if "error" in holder:
            self.fail(f"movel: {holder['error']}")
        elif not holder["result"].report.ok:
            self.fail(f"movel: {holder['result'].report.summary(1)}")
        else:
            self._start_move(holder["result"].q, asynchronous)
        return False

    def process(self, cmd: int) -> None:
        ctl, m = self.ctl, self.ctl.motion
        model = ctl.model
        if cmd in (CMD_MOVEJ, CMD_MOVEJ_IK, CMD_MOVEL, CMD_MOVEL_FK):
            v, a, asynchronous = self.in_d(6), self.in_d(7), self.in_int(1) == 1
            target = self.q_in(0)
            try:
                if cmd == CMD_MOVEJ_IK:
                    target = model.ik(make_T(matrix_from_rotvec(target[3:]), target[:3]), m.q)
                if cmd in (CMD_MOVEJ, CMD_MOVEJ_IK):
                    if not model.limits.within(target, 1e-9):
                        self.fail(f"movej: target {np.round(target, 4).tolist()} outside the joint limits")
                        return
                    path = movej_path(m.q, target, v, a, m.dt)
                else:
                    T_goal = model.fk_tcp(target) if cmd == CMD_MOVEL_FK else \
                        make_T(matrix_from_rotvec(target[3:]), target[:3])
                    poses = movel_poses(model.fk_tcp(m.q), T_goal, v, a, m.dt)
                    self._plan_in_background(poses, m.q.copy(), asynchronous)
                    return
            except UnreachableError as e:
                self.fail(f"move: {e}")
                return
            self._start_move(path, asynchronous)
        elif cmd == CMD_SERVOJ:
            if m.mode not in (SERVO, IDLE, "stopping"):
                self.fail(f"servoj while another motion ({m.mode}) controls the robot")
                return
            m.servo_to(self.q_in(0), lookahead_s=self.in_d(9), gain=self.in_d(10))
        elif cmd == CMD_SPEEDJ:
            if m.mode not in (SPEED, IDLE, "stopping"):
                self.fail("speedj while another motion runs")
                return
            m.speed(self.q_in(0), self.in_d(6))
        elif cmd in (CMD_SERVO_STOP, CMD_SPEED_STOP):
            a = self.in_d(0)
            m.stop(a if a > 0 else 10.0)
            self._wait_motion()
        elif cmd in (CMD_STOPJ, CMD_STOPL):
            a = self.in_d(0)
            if cmd == CMD_STOPL:   # tool deceleration [m/s^2] -> joint time to stop
                v_tcp = float(np.linalg.norm(model.jacobian(m.q)[:3] @ m.qd))
                peak = float(np.max(np.abs(m.qd)))
                a = peak * max(a, 1e-6) / max(v_tcp, 1e-9) if v_tcp > 1e-9 else 10.0
            m.stop(a if a > 0 else 2.0)
            self.async_move = False
            self.async_progress(-1)
            if self.in_int(1) == 1:
                self._done_now()
            else:
                self._wait_motion()
        elif cmd == CMD_SET_WATCHDOG:
            # rtde_set_watchdog(input_int_register_<offset>, min_frequency, "stop")
            freq = self.in_d(0)
            ctl.set_watchdog(self.oi, freq)
            self._done_now()
        elif cmd == CMD_WATCHDOG:
            pass                     # the kick is the register update itself
        elif cmd == CMD_GET_TCP_OFFSET:
            T = model.T_flange_tcp
            for k, x in enumerate([*T[:3, 3], *rotvec_from_matrix(T[:3, :3])]):
                self.set_out_d(k, x)
            self._done_now()
        elif cmd == CMD_IS_STEADY:
            self.set_out_int(1, int(m.mode == IDLE and float(np.max(np.abs(ctl.arm.qd()))) < 1e-3))
            self._done_now()
        elif cmd == CMD_PROTECTIVE_STOP:
            ctl.protective_stop("triggered by the client")
        elif cmd == CMD_STOP_SCRIPT:
            ctl.log("control script: stop script received")
            m.stop(10.0)
            ctl.stop_program()
        else:
            self.fail(f"command {cmd} is not implemented by the stand-in")

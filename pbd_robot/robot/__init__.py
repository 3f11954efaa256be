"""Robots behind one protocol: :class:`SimRobot` (PyBullet) and :class:`URRobot` (ur_rtde),
and :func:`stream`, which replays a trajectory on either.

``connect_robot("sim" | "ur://HOST", model, ...)`` builds one from a command-line address.
"""

from __future__ import annotations

from ..errors import InputError
from .base import Robot, RobotBase, RobotState
from .execution import ExecutionReport, execution_csv, save_execution
from .retime import Resumption, resume_from, slow_down
from .stream import stream


def parse_address(address: str) -> tuple[str, str]:
    """("sim", "") or ("ur", host) from "sim" / "ur://HOST"; InputError otherwise."""
    if address == "sim":
        return "sim", ""
    if address.startswith("ur://") and len(address) > 5 and "/" not in address[5:]:
        return "ur", address[5:]
    raise InputError(f"robot address must be 'sim' or 'ur://HOST', got {address!r}")


def connect_robot(address: str, model, period_s: float, **options) -> Robot:
    """A connected Robot for ``address``: SimRobot (options: q0, cell, faults) or URRobot
    (options: settings). ``model`` is the RobotModel (with the TCP offset)."""
    kind, host = parse_address(address)
    if kind == "sim":
        from .sim import SimRobot
        return SimRobot(model, period_s=period_s, **options)
    from .ur import URRobot
    return URRobot(host, model, period_s=period_s, **options)


__all__ = ["Robot", "RobotBase", "RobotState", "ExecutionReport", "Resumption", "stream", "slow_down", "resume_from",
           "execution_csv", "save_execution", "connect_robot", "parse_address"]

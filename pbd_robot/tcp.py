"""The robot's TCP (``T_flange_tcp``): the tool the arm carries, which the planner sends
along the taught path.

Given as the pendant shows it, ``x,y,z,rx,ry,rz`` (metres and a UR rotation vector in
radians), on the command line (``--tcp``) or in a TCP file (``--tcp-file``, YAML or
JSON, ``format: pbd-robot.tcp``, ``version: 1``, ``xyz_m``, ``rotvec_rad``). Without
either, the hand-eye file's ``T_flange_tool`` is used when that calibration was made
with the teaching tool on the flange; otherwise :func:`choose_tcp` refuses and says how
to give it. A replay on a UR compares it with the controller's active TCP
(:func:`check_active_tcp`).

Not to be confused with ``--tool-tcp-mm`` (``PlanRequest.T_tool_tcp``): the point of
the *taught* tool that the robot's TCP is sent to (default: the teaching tool's tip).
"""

from __future__ import annotations

import math
import os

import numpy as np

from .errors import InputError
from .geometry import make_T, matrix_from_rotvec, rotvec_from_matrix

FORMAT = "pbd-robot.tcp"
# a replay refuses an active TCP further than this from the planned one
MISMATCH_M = 0.5e-3
MISMATCH_RAD = math.radians(0.1)
HOW_TO_GIVE = ("give the robot's TCP as on the pendant: --tcp x,y,z,rx,ry,rz (metres, rotation vector in radians), "
               "or --tcp-file FILE (pbd-robot.tcp: xyz_m, rotvec_rad)")


def tcp_from_pose(values, what: str) -> np.ndarray:
    """(4, 4) T_flange_tcp from [x, y, z, rx, ry, rz] (m, rotation vector [rad])."""
    try:
        v = np.asarray([float(x) for x in values], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected six numbers x,y,z,rx,ry,rz (m, rad)") from None
    if v.shape != (6,) or not np.all(np.isfinite(v)):
        raise InputError(f"{what}: expected six finite numbers x,y,z,rx,ry,rz (m, rad), got {len(v)}")
    if np.linalg.norm(v[:3]) > 2.0:
        raise InputError(f"{what}: a TCP {np.linalg.norm(v[:3]):.3g} m from the flange is implausible; "
                         f"x, y, z are in metres")
    return make_T(matrix_from_rotvec(v[3:]), v[:3])


def pose_from_tcp(T_flange_tcp: np.ndarray) -> np.ndarray:
    """(6,) [x, y, z, rx, ry, rz] (m, rad) of a T_flange_tcp, the pendant's convention."""
    T = np.asarray(T_flange_tcp, dtype=float)
    return np.concatenate([T[:3, 3], rotvec_from_matrix(T[:3, :3])])


def parse_tcp(text: str) -> np.ndarray:
    """``--tcp x,y,z,rx,ry,rz`` to T_flange_tcp (4, 4)."""
    return tcp_from_pose(str(text).split(","), f"--tcp {text!r}")


def load_tcp_file(path: str | os.PathLike) -> np.ndarray:
    """T_flange_tcp (4, 4) from a TCP file (``format: pbd-robot.tcp``, ``xyz_m``, ``rotvec_rad``)."""
    from .files import as_array, check_format, field, load_document
    doc = load_document(path, "TCP file")
    check_format(doc, path, FORMAT)
    xyz = as_array(field(doc, "xyz_m", path), (3,), path, "xyz_m")
    rv = as_array(field(doc, "rotvec_rad", path), (3,), path, "rotvec_rad")
    return tcp_from_pose([*xyz, *rv], str(path))


def describe(T_flange_tcp: np.ndarray) -> str:
    v = pose_from_tcp(T_flange_tcp)
    return "x,y,z,rx,ry,rz = " + ",".join(f"{x:.6g}" for x in v)


def choose_tcp(tcp: str | None, tcp_file: str | os.PathLike | None, handeye=None,
               handeye_path: str | os.PathLike | None = None) -> tuple[np.ndarray, str]:
    """(T_flange_tcp (4, 4), where it came from): ``--tcp`` text, else ``--tcp-file``, else the
    hand-eye calibration's T_flange_tool (``handeye``: a HandEyeResult); InputError saying
    how to give the TCP when there is none of these."""
    if tcp is not None and tcp_file is not None:
        raise InputError("give the TCP once: --tcp or --tcp-file, not both")
    if tcp is not None:
        return parse_tcp(tcp), f"--tcp {tcp}"
    if tcp_file is not None:
        return load_tcp_file(tcp_file), f"TCP file {tcp_file}"
    if handeye is not None and handeye.T_flange_tool is not None:
        return np.array(handeye.T_flange_tool, dtype=float), f"T_flange_tool of {handeye_path} ({handeye.method})"
    why = (f"the hand-eye calibration {handeye_path} (method {handeye.method}) was not made with the teaching tool "
           f"on the flange, so it does not know the robot's tool" if handeye is not None
           else "no hand-eye calibration with the teaching tool on the flange")
    raise InputError(f"the robot's TCP is needed to plan ({why}): {HOW_TO_GIVE}")


def tcp_difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(position [m], rotation [rad]) between two TCP offsets."""
    from .geometry import pose_error
    dp, dr = pose_error(np.asarray(T_a, dtype=float), np.asarray(T_b, dtype=float))
    return float(dp), float(dr)


def check_active_tcp(T_active: np.ndarray, T_planned: np.ndarray, address: str, mismatch_ok: bool = False) -> str:
    """Compare the controller's active TCP with the one the trajectory was planned for.
    Within MISMATCH_M / MISMATCH_RAD: returns ''. Beyond: InputError (nothing has moved),
    or with ``mismatch_ok`` a line saying what differs."""
    dp, dr = tcp_difference(T_active, T_planned)
    if dp <= MISMATCH_M and dr <= MISMATCH_RAD:
        return ""
    what = (f"the active TCP of {address} ({describe(T_active)}) differs from the trajectory's "
            f"({describe(T_planned)}) by {dp * 1e3:.2f} mm and {math.degrees(dr):.2f} deg")
    if mismatch_ok:
        return f"warning: {what}; moving anyway (--tcp-mismatch-ok)"
    raise InputError(f"{what} (allowed {MISMATCH_M * 1e3:g} mm, {math.degrees(MISMATCH_RAD):g} deg); the arm was "
                     f"not moved: set the TCP on the pendant, or plan with --tcp matching it "
                     f"(--tcp-mismatch-ok moves anyway)")

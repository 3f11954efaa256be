"""Closed-form inverse kinematics of Universal Robots arms, on their DH description.

IK for UR arms (DH description with UR's structure) enumerates the 8 closed-form
branches (Hawkins, "Analytic inverse kinematics for the Universal Robots UR-5/UR-10
arms", 2013, re-derived here). :class:`~pbd_robot.kinematics.RobotModel` chooses among
them and polishes on the URDF model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DHTable:
    """Standard DH parameters, (6,) each: ``T_base_flange = prod_i Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``."""
    a: np.ndarray       # [m]
    d: np.ndarray       # [m]
    alpha: np.ndarray   # [rad]

    @property
    def is_ur(self) -> bool:
        """True if the table has UR's structure (what the closed-form IK needs)."""
        ur_alpha = np.array([math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2, 0])
        zero_a = self.a[[0, 3, 4, 5]]
        zero_d = self.d[[1, 2]]
        return bool(np.allclose(self.alpha, ur_alpha, atol=1e-12) and np.all(zero_a == 0) and np.all(zero_d == 0))


def dh_fk(dh: DHTable, q: np.ndarray) -> np.ndarray:
    """T_base_flange (4, 4) from the DH table and joints q (6,) [rad], plain numpy."""
    T = np.eye(4)
    for a, d, alpha, th in zip(dh.a, dh.d, dh.alpha, np.asarray(q, dtype=float)):
        ct, st, ca, sa = math.cos(th), math.sin(th), math.cos(alpha), math.sin(alpha)
        T = T @ np.array([[ct, -st * ca, st * sa, a * ct],
                          [st, ct * ca, -ct * sa, a * st],
                          [0.0, sa, ca, d],
                          [0.0, 0.0, 0.0, 1.0]])
    return T


def ur_ik_branches(dh: DHTable, T_base_flange: np.ndarray, q6_hint: float = 0.0):
    """All closed-form solutions of a UR arm (DH with UR's structure) for a flange pose.

    T_base_flange : (4, 4) pose of the flange in the base frame [m]
    q6_hint : wrist-3 angle used when the wrist is singular (sin q5 = 0) [rad]
    Returns (solutions, why): solutions is a list of up to 8 tuples of 6 angles (not
    wrapped, no joint limits applied); why is '' or the reason none exists.
    Arguments of acos within 1e-9 of +-1 are clipped (boundary of the workspace); the
    caller verifies with FK.
    """
    d1, d4, d5, d6 = float(dh.d[0]), float(dh.d[3]), float(dh.d[4]), float(dh.d[5])
    a2, a3 = float(dh.a[1]), float(dh.a[2])
    (xx, yx, zx, px), (xy, yy, zy, py), (xz, yz, zz, pz), _ = T_base_flange.tolist()
    # wrist centre (origin of DH frame 5): flange minus d6 along the flange z axis
    p5x, p5y, p5z = px - d6 * zx, py - d6 * zy, pz - d6 * zz
    r = math.hypot(p5x, p5y)
    if r < abs(d4) * (1 - 1e-12):
        return [], f"wrist centre {r*1e3:.1f} mm from the base axis, closer than the shoulder offset {abs(d4)*1e3:.1f} mm"
    psi = math.atan2(p5y, p5x)
    phi = math.acos(min(1.0, d4 / r)) if r > 0 else 0.0
    sols = []
    why = ""
    acos, atan2, sin, cos = math.acos, math.atan2, math.sin, math.cos
    for q1 in (psi + phi + math.pi / 2, psi - phi + math.pi / 2):
        s1, c1 = sin(q1), cos(q1)
        c5 = (px * s1 - py * c1 - d4) / d6
        if abs(c5) > 1 + 1e-9:
            why = why or f"wrist cannot turn the flange into this orientation (cos q5 = {c5:.3f})"
            continue
        q5a = acos(max(-1.0, min(1.0, c5)))
        # components of the joint-2 axis z1 = (s1, -c1, 0) on the flange x and y axes
        x_z1 = xx * s1 - xy * c1
        y_z1 = yx * s1 - yy * c1
        for q5 in (q5a, -q5a):
            s5, c5_ = sin(q5), cos(q5)
            q6 = q6_hint if abs(s5) < 1e-10 else atan2(-y_z1 / s5, x_z1 / s5)
            s6, c6 = sin(q6), cos(q6)
            # T_0_5 = T_0_6 inv(A6), T_0_4 = T_0_5 inv(A5), T_1_4 = inv(A1) T_0_4 (UR structure)
            a0 = (c6 * xx - s6 * yx, c6 * xy - s6 * yy, c6 * xz - s6 * yz)     # x5
            a1 = (s6 * xx + c6 * yx, s6 * xy + c6 * yy, s6 * xz + c6 * yz)     # y5
            x4 = (c5_ * a0[0] - s5 * zx, c5_ * a0[1] - s5 * zy, c5_ * a0[2] - s5 * zz)
            p4 = (p5x + d5 * a1[0], p5y + d5 * a1[1], p5z + d5 * a1[2])
            x = c1 * p4[0] + s1 * p4[1]
            y = p4[2] - d1
            c3 = (x * x + y * y - a2 * a2 - a3 * a3) / (2 * a2 * a3)
            if abs(c3) > 1 + 1e-9:
                why = why or (f"wrist centre {math.hypot(x, y)*1e3:.1f} mm from the shoulder in the arm plane, "
                              f"reachable {abs(abs(a2) - abs(a3))*1e3:.1f}..{(abs(a2) + abs(a3))*1e3:.1f} mm")
                continue
            q3a = acos(max(-1.0, min(1.0, c3)))
            phi4 = atan2(x4[2], c1 * x4[0] + s1 * x4[1])
            base2 = atan2(y, x)
            for q3 in (q3a, -q3a):
                q2 = base2 - atan2(a3 * sin(q3), a2 + a3 * cos(q3))
                sols.append((q1, q2, q3, phi4 - q2 - q3, q5, q6))
    return sols, ("" if sols else why)

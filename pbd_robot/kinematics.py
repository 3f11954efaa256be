"""Robot kinematics on Pinocchio: FK, Jacobian, IK, path IK with a reachability report.

Frames: ``base`` is the robot base as the controller reports TCP poses (RTDE), ``flange``
is UR's ``tool0``, ``tcp`` is the tool centre point, ``T_flange_tcp`` the TCP offset.
Joint order is UR's (base, shoulder, elbow, wrist 1, wrist 2, wrist 3); SI units.

Pinocchio's model/data split is kept: a :class:`RobotModel` owns one ``pin.Model`` and
one ``pin.Data`` for its own calls, so one RobotModel must not be used from two threads
at once (``robot.copy()`` gives another Data on the same Model).

IK for UR arms (DH description with UR's structure) enumerates the 8 closed-form
branches (Hawkins, "Analytic inverse kinematics for the Universal Robots UR-5/UR-10
arms", 2013, re-derived here), chooses for each joint the multiple of 2 pi closest to the
seed within the joint limits, and polishes the best branch with Pinocchio Newton steps
on the URDF model until the position and rotation tolerances hold (this also covers a
URDF that deviates slightly from its DH table). Other arms use damped least squares from
several deterministic seeds. A returned ``q`` is always within the joint limits.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pinocchio as pin

from .errors import InputError, UnreachableError
from .files import as_array, as_float, check_format, field, load_document
from .geometry import inv_T, is_rigid, make_T, matrix_from_rotvec
from .limits import JointLimits
from .reachability import (BRANCH_FLIP, ELBOW_SINGULARITY, JOINT_LIMIT, LOW_MANIPULABILITY, NO_CONVERGENCE,
                           OUT_OF_REACH, SHOULDER_SINGULARITY, WRIST_SINGULARITY, PathIK, ReachabilityReport,
                           SingularityThresholds)
from .resources import packaged_file
from .ur_ik import DHTable, ur_ik_branches

ROBOT_FORMAT = "pbd-robot.robot"
N_JOINTS = 6
TWO_PI = 2.0 * math.pi

# --- plain values ---------------------------------------------------------------------

HOME_Q_RAD = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)   # upper arm up, wrist down


def home_q(limits: JointLimits) -> np.ndarray:
    """(6,) the home configuration ``HOME_Q_RAD`` within ``limits`` [rad]: the IK's default
    seed and the simulated arm's starting pose."""
    return np.clip(np.array(HOME_Q_RAD), limits.q_min, limits.q_max)


def _rigid_mask(T: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """(N,) True where the (N, 4, 4) poses are finite proper rigid transforms (batched check)."""
    R = T[:, :3, :3]
    ok = np.all(np.isfinite(T.reshape(len(T), -1)), axis=1)
    with np.errstate(invalid="ignore"):
        ortho = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).reshape(len(T), -1).max(axis=1) < tol
        det = np.abs(np.linalg.det(R) - 1.0) < tol
        last = np.abs(T[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1) < tol
    return ok & ortho & det & last


def _serial_chain(model: pin.Model, frame_id: int):
    """The chain from the base to ``frame_id`` as plain arrays for :func:`_chain_fk`: per
    joint its fixed placement (R (3, 3), p (3,)) and its unit axis (3,), then the frame's
    placement in the last joint. None unless the model is a serial chain of N_JOINTS
    single-angle revolute joints (joint j the child of j - 1) that this reproduces to 1e-9
    at test configurations."""
    axes = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0), "JointModelRZ": (0.0, 0.0, 1.0)}
    if model.njoints != N_JOINTS + 1 or model.frames[frame_id].parentJoint != N_JOINTS:
        return None
    joints = []
    for j in range(1, model.njoints):
        jm = model.joints[j]
        name = jm.shortname()
        if model.parents[j] != j - 1 or jm.nq != 1 or jm.idx_q != j - 1:
            return None
        if name in axes:
            axis = np.array(axes[name])
        elif name == "JointModelRevoluteUnaligned":
            axis = np.array(jm.extract().axis, dtype=float)
        else:
            return None
        M = model.jointPlacements[j]
        joints.append((M.rotation.copy(), M.translation.copy(), axis / np.linalg.norm(axis)))
    F = model.frames[frame_id].placement
    chain = (tuple(joints), F.rotation.copy(), F.translation.copy())
    data = model.createData()
    rng = np.random.default_rng(7)
    Q = rng.uniform(-math.pi, math.pi, (3, N_JOINTS))
    for q in Q:
        pin.forwardKinematics(model, data, q)
        T_ref = pin.updateFramePlacement(model, data, frame_id).homogeneous
        if np.abs(_chain_fk(chain, q[None])[0] - T_ref).max() > 1e-9:
            return None
    return chain


def _chain_fk(chain, Q: np.ndarray) -> np.ndarray:
    """(M, 4, 4) poses of the chain's frame for joint rows Q (M, 6): per joint
    T <- T M_j Rot(axis_j, q_j) (Rodrigues: Rot = I + sin q K + (1 - cos q) K^2), then T <- T F.
    Rows of R are stacked (3M, 3) so that each product with a fixed matrix is one GEMM."""
    joints, R_f, p_f = chain
    n = len(Q)
    R = np.tile(np.eye(3), (n, 1))                  # (3n, 3): R_k in rows 3k..3k+2
    p = np.zeros((n, 3))
    for j, (R_j, p_j, a) in enumerate(joints):
        p += (R @ p_j).reshape(n, 3)
        K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
        A = R @ R_j
        s = np.repeat(np.sin(Q[:, j]), 3)[:, None]
        c1 = np.repeat(1.0 - np.cos(Q[:, j]), 3)[:, None]
        R = A + s * (A @ K) + c1 * (A @ (K @ K))
    out = np.zeros((n, 4, 4))
    out[:, :3, :3] = (R @ R_f).reshape(n, 3, 3)
    out[:, :3, 3] = p + (R @ p_f).reshape(n, 3)
    out[:, 3, 3] = 1.0
    return out


# --- the model -----------------------------------------------------------------------------

class RobotModel:
    """A robot arm: Pinocchio model of its URDF, limits, TCP offset, FK/IK.

    Attributes: name, series, period_s (control period [s]), limits (JointLimits),
    T_flange_tcp (4, 4), dh (DHTable or None), reach_m, payload_kg, joint_names,
    adjacent_links (link-name pairs not checked for self-collision), urdf_path.
    """

    def __init__(self, *, name: str, urdf_path: Path, pin_model: pin.Model, limits: JointLimits,
                 period_s: float, T_flange_tcp: np.ndarray, dh: DHTable | None, series: str = "",
                 reach_m: float = float("nan"), payload_kg: float = float("nan"),
                 joint_names: tuple = (), adjacent_links: tuple = (), flange_frame: str = "tool0"):
        self.name = name
        self.series = series
        self.urdf_path = Path(urdf_path)
        self.period_s = float(period_s)
        self.limits = limits
        self.dh = dh
        self.reach_m = reach_m
        self.payload_kg = payload_kg
        self.joint_names = tuple(joint_names)
        self.adjacent_links = tuple(adjacent_links)
        self.flange_frame = flange_frame
        self._base_model = pin_model                     # without the tcp frame; shared
        self.T_flange_tcp = np.array(T_flange_tcp, dtype=float)
        self.T_flange_tcp.setflags(write=False)
        self._T_tcp_flange = inv_T(self.T_flange_tcp)
        self.model = pin.Model(pin_model)
        self.flange_id = self.model.getFrameId(flange_frame)
        fl = self.model.frames[self.flange_id]
        tcp_frame = pin.Frame("tcp", fl.parentJoint, self.flange_id,
                              fl.placement * pin.SE3(self.T_flange_tcp), pin.FrameType.OP_FRAME)
        self.tcp_id = self.model.addFrame(tcp_frame)
        self.data = self.model.createData()
        self._reach_origin, self._reach_radius = self._reach_sphere()
        self._analytic = dh is not None and dh.is_ur
        self._home = home_q(limits)
        rng = np.random.default_rng(20240607)
        lo, hi = np.maximum(limits.q_min, -math.pi), np.minimum(limits.q_max, math.pi)
        self._restart_seeds = [self._home] + [rng.uniform(lo, hi) for _ in range(11)]
        self._chain = _serial_chain(self.model, self.tcp_id)

    # -- variants
    def with_tcp(self, T_flange_tcp: np.ndarray) -> "RobotModel":
        """A new RobotModel with the TCP offset ``T_flange_tcp`` (4, 4) [m] (same Model, new Data)."""
        T = np.asarray(T_flange_tcp, dtype=float)
        if not is_rigid(T):
            raise InputError(f"{self.name}: T_flange_tcp must be a rigid 4x4 transform")
        return self._variant(T_flange_tcp=T)

    def with_limits(self, limits: JointLimits) -> "RobotModel":
        """A new RobotModel with other joint limits (e.g. reduced for a cell)."""
        return self._variant(limits=limits)

    def copy(self) -> "RobotModel":
        """Same robot with its own pin.Data (for another thread)."""
        return self._variant()

    def _variant(self, **changes) -> "RobotModel":
        kw = dict(name=self.name, urdf_path=self.urdf_path, pin_model=self._base_model, limits=self.limits,
                  period_s=self.period_s, T_flange_tcp=self.T_flange_tcp, dh=self.dh, series=self.series,
                  reach_m=self.reach_m, payload_kg=self.payload_kg, joint_names=self.joint_names,
                  adjacent_links=self.adjacent_links, flange_frame=self.flange_frame)
        kw.update(changes)
        return RobotModel(**kw)

    def __repr__(self) -> str:
        return f"RobotModel({self.name!r}, urdf={str(self.urdf_path)!r})"

    # -- kinematics
    def fk(self, q: np.ndarray) -> np.ndarray:
        """T_base_flange (4, 4) [m] for joints q (6,) [rad]."""
        q = self._q(q, "q")
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.flange_id).homogeneous

    def fk_tcp(self, q: np.ndarray) -> np.ndarray:
        """T_base_tcp (4, 4) [m] for joints q (6,) [rad]."""
        q = self._q(q, "q")
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.tcp_id).homogeneous

    def fk_tcp_many(self, Q: np.ndarray) -> np.ndarray:
        """T_base_tcp (M, 4, 4) [m] for joint rows Q (M, 6) [rad]: :meth:`fk_tcp` of each row,
        batched in numpy for a serial chain of revolute joints (else row by row)."""
        Q = np.asarray(Q, dtype=np.float64)
        if Q.ndim != 2 or Q.shape[1] != N_JOINTS or not np.all(np.isfinite(Q)):
            raise InputError(f"{self.name}: joint rows must be finite and of shape Mx{N_JOINTS}, "
                             f"got {'x'.join(map(str, Q.shape))}")
        if self._chain is None:
            return np.stack([self.fk_tcp(q) for q in Q]) if len(Q) else np.zeros((0, 4, 4))
        return _chain_fk(self._chain, Q)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """TCP Jacobian (6, 6) in the base frame: rows (v [m/s], w [rad/s]) per joint rate [rad/s]."""
        q = self._q(q, "q")
        return pin.computeFrameJacobian(self.model, self.data, q, self.tcp_id, pin.LOCAL_WORLD_ALIGNED)

    def manipulability(self, q: np.ndarray) -> float:
        """Yoshikawa manipulability sqrt(det(J J^T)) of the TCP Jacobian (m and rad rows)."""
        J = self.jacobian(q)
        return float(math.sqrt(max(np.linalg.det(J @ J.T), 0.0)))

    def singularity_measures(self, q: np.ndarray) -> tuple[float, float, float]:
        """(|sin q5|, |sin q3|, shoulder measure [m]) of a UR arm (nan for other arms).

        The shoulder measure is sqrt(r^2 - d4^2), r the distance of the wrist centre
        (DH frame 5 origin) from the base axis: 0 when the two shoulder branches meet.
        """
        q = self._q(q, "q")
        return self._singularity(q)

    def _singularity(self, q):
        if not self._analytic:
            return float("nan"), float("nan"), float("nan")
        T = self._fk_flange_fast(q)
        d4, d6 = self.dh.d[3], self.dh.d[5]
        p5 = T[:3, 3] - d6 * T[:3, 2]
        r2 = p5[0] ** 2 + p5[1] ** 2
        return abs(math.sin(q[4])), abs(math.sin(q[2])), math.sqrt(max(r2 - d4 * d4, 0.0))

    def _fk_flange_fast(self, q):
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.flange_id).homogeneous

    # -- IK
    def ik(self, T_base_tcp: np.ndarray, q_seed: np.ndarray | None = None, pos_tol: float = 1e-6,
           rot_tol: float = 1e-6, method: str = "auto") -> np.ndarray:
        """Joints q (6,) [rad], within the joint limits, with fk_tcp(q) = T_base_tcp within
        ``pos_tol`` [m] and ``rot_tol`` [rad]; the solution closest to ``q_seed`` (6,) [rad]
        (default: a home configuration).

        method : "auto" (closed form + Pinocchio polish for UR arms, else numeric),
                 "numeric" (damped least squares from q_seed and fixed restart seeds).
        Raises UnreachableError; its ``reason`` attribute is one of UNREACHABLE_REASONS.
        """
        T = np.asarray(T_base_tcp, dtype=float)
        if T.shape != (4, 4) or not _rigid_mask(T[None])[0]:
            raise InputError(f"{self.name} IK: T_base_tcp must be a rigid 4x4 transform, got shape {T.shape}")
        seed = self._home if q_seed is None else self._q(q_seed, "q_seed")
        if method not in ("auto", "numeric"):
            raise InputError(f"{self.name} IK: method must be 'auto' or 'numeric', got {method!r}")
        q, reason, detail = self._solve(T, seed, pos_tol, rot_tol, numeric=(method == "numeric"))
        if q is None:
            err = UnreachableError(f"{self.name}: pose not reachable: {reason}: {detail}")
            err.reason, err.detail = reason, detail
            raise err
        return q

    def ik_path(self, T_base_tcp: np.ndarray, q_start: np.ndarray, max_joint_step: float = 0.3,
                pos_tol: float = 1e-6, rot_tol: float = 1e-6,
                thresholds: SingularityThresholds = SingularityThresholds()) -> PathIK:
        """IK along a path of TCP poses, keeping one configuration branch.

        T_base_tcp : (N, 4, 4) TCP poses in the base frame [m]
        q_start : (6,) the robot's current joints [rad]; sample 0 takes the solution closest
                  to it, every later sample the one closest to the previous solution
        max_joint_step : a joint moving more than this [rad] between consecutive reachable
                  samples flags a branch flip
        """
        Ts = np.asarray(T_base_tcp, dtype=float)
        if Ts.ndim != 3 or Ts.shape[1:] != (4, 4) or Ts.shape[0] == 0:
            raise InputError(f"{self.name} path IK: T_base_tcp must have shape Nx4x4, got {'x'.join(map(str, Ts.shape))}")
        bad = np.flatnonzero(~_rigid_mask(Ts))
        if len(bad):
            raise InputError(f"{self.name} path IK: sample {bad[0]} is not a rigid 4x4 transform")
        prev = self._q(q_start, "q_start")
        n = len(Ts)
        Q = np.full((n, N_JOINTS), np.nan)
        reach = np.zeros(n, dtype=bool)
        meas = {k: np.full(n, np.nan) for k in ("joint_margin", "manipulability", "sigma_min", "wrist",
                                                 "elbow", "shoulder_m", "max_joint_step")}
        flags, details = [], []
        have_prev = False
        manip_min = thresholds.manipulability
        if manip_min is None:
            L = self.reach_m if np.isfinite(self.reach_m) and self.reach_m > 0 else 0.85
            manip_min = 1e-4 * (L / 0.85) ** 3
        for i in range(n):
            q, reason, detail = self._solve(Ts[i], prev, pos_tol, rot_tol)
            if q is None:
                flags.append((reason,))
                details.append(f"{reason}: {detail}")
                continue
            Q[i] = q
            reach[i] = True
            f, d = [], []
            margin, j = self.limits.margin(q)
            meas["joint_margin"][i] = margin
            J = pin.computeFrameJacobian(self.model, self.data, q, self.tcp_id, pin.LOCAL_WORLD_ALIGNED)
            sv = np.linalg.svd(J, compute_uv=False)
            manip = float(np.prod(sv))
            meas["manipulability"][i], meas["sigma_min"][i] = manip, float(sv[-1])
            w, e, s = self._singularity(q)
            meas["wrist"][i], meas["elbow"][i], meas["shoulder_m"][i] = w, e, s
            if w < thresholds.wrist:
                f.append(WRIST_SINGULARITY)
                d.append(f"near a wrist singularity (|sin q5| = {w:.3f}, threshold {thresholds.wrist})")
            if e < thresholds.elbow:
                f.append(ELBOW_SINGULARITY)
                d.append(f"near an elbow singularity (|sin q3| = {e:.3f}, threshold {thresholds.elbow})")
            if s < thresholds.shoulder_m:
                f.append(SHOULDER_SINGULARITY)
                d.append(f"near a shoulder singularity (wrist centre {s*1e3:.1f} mm from it, "
                         f"threshold {thresholds.shoulder_m*1e3:.1f} mm)")
            if manip < manip_min:
                f.append(LOW_MANIPULABILITY)
                d.append(f"low manipulability {manip:.2e} (threshold {manip_min:.1e})")
            step = np.abs(q - prev)
            if have_prev or i == 0:
                jj = int(np.argmax(step))
                meas["max_joint_step"][i] = step[jj]
                if step[jj] > max_joint_step:
                    f.append(BRANCH_FLIP)
                    frm = "the start" if i == 0 else "the previous sample"
                    d.append(f"branch flip: joint {jj + 1} jumps {step[jj]:.2f} rad from {frm} "
                             f"(threshold {max_joint_step:.2f} rad)")
            prev, have_prev = q, True
            flags.append(tuple(f))
            details.append("; ".join(d))
        report = ReachabilityReport(reachable=reach, flags=tuple(flags), details=tuple(details), **meas)
        return PathIK(q=Q, report=report)

    # -- internals
    def _q(self, q, name: str) -> np.ndarray:
        try:
            arr = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{self.name}: {name} must be {N_JOINTS} joint angles [rad]") from None
        if arr.shape != (N_JOINTS,) or not np.all(np.isfinite(arr)):
            raise InputError(f"{self.name}: {name} must be {N_JOINTS} finite joint angles [rad], got shape "
                             f"{'x'.join(map(str, arr.shape)) or 'scalar'}")
        return arr

    def _solve(self, T_base_tcp, seed, pos_tol, rot_tol, numeric=False):
        """(q or None, reason, detail). No input validation (done by the callers)."""
        target = pin.SE3(T_base_tcp)
        if self._analytic and not numeric:
            T_flange = T_base_tcp @ self._T_tcp_flange
            branches, why = ur_ik_branches(self.dh, T_flange, q6_hint=float(seed[5]))
            if not branches:
                return None, OUT_OF_REACH, why
            Q = self._nearest_within_limits(np.array(branches), seed)
            lo, hi = self.limits.q_min, self.limits.q_max
            bad = (Q < lo) | (Q > hi)
            valid = ~bad.any(axis=1)
            if not valid.any():
                excess = np.where(Q > hi, Q - hi, lo - Q)
                b, j = np.unravel_index(np.argmin(np.where(bad, excess, np.inf)), Q.shape)
                lim = hi[j] if Q[b, j] > hi[j] else lo[j]
                return None, JOINT_LIMIT, f"joint {j + 1} needs {Q[b, j]:.2f} rad, limit {lim:.2f} rad"
            Q = Q[valid]
            cands = Q[np.argsort(np.sum((Q - seed) ** 2, axis=1))]
            best_err = None
            for q0 in cands:
                q, err = self._polish(q0, target, pos_tol, rot_tol, max_iter=6)
                if q is not None:
                    return q, "", ""
                best_err = err if best_err is None or err[0] < best_err[0] else best_err
            # analytic branches could not be polished (e.g. a URDF far from its DH table)
        q, err = self._polish(seed, target, pos_tol, rot_tol, max_iter=60)
        if q is not None:
            return q, "", ""
        best = err
        for s in self._restart_seeds:
            q, err = self._polish(s, target, pos_tol, rot_tol, max_iter=60)
            if q is not None:
                return q, "", ""
            best = err if err[0] < best[0] else best
        # out of reach when the TCP is beyond any reach bound
        dist = float(np.linalg.norm(T_base_tcp[:3, 3] - self._reach_origin))
        if dist > self._reach_radius:
            return None, OUT_OF_REACH, (f"TCP {dist*1e3:.1f} mm from the shoulder, "
                                        f"reach at most {self._reach_radius*1e3:.1f} mm")
        return None, NO_CONVERGENCE, (f"best residual {best[0]*1e3:.3f} mm / {math.degrees(best[1]):.3f} deg "
                                      f"(tolerance {pos_tol*1e3:.3g} mm / {math.degrees(rot_tol):.3g} deg)")

    def _reach_sphere(self) -> tuple[np.ndarray, float]:
        """(centre (3,) in the base frame [m], radius [m]) of a sphere the TCP never leaves.

        Centre: the origin of joint 2 if joint 1 does not move it (UR: the shoulder), else
        joint 1's origin; radius: the lengths of every later joint placement, the flange
        and the TCP offset added up (triangle inequality)."""
        m, d = self.model, self.model.createData()
        q = np.zeros(m.nq)
        pin.forwardKinematics(m, d, q)
        o2 = d.oMi[2].translation.copy()
        q[0] = 1.0
        pin.forwardKinematics(m, d, q)
        first = 3 if np.allclose(d.oMi[2].translation, o2, atol=1e-12) else 2
        centre = o2 if first == 3 else m.jointPlacements[1].translation.copy()
        total = sum(float(np.linalg.norm(m.jointPlacements[j].translation)) for j in range(first, m.njoints))
        fl = m.frames[self.flange_id].placement.translation
        return centre, total + float(np.linalg.norm(fl)) + float(np.linalg.norm(self.T_flange_tcp[:3, 3]))

    def _nearest_within_limits(self, Q, seed):
        """Q (n, 6) angles: per joint the value q + 2 pi k closest to the seed (6,) that lies
        within the limits, or (if none does) the nearest one outside them."""
        lo, hi = self.limits.q_min, self.limits.q_max
        out = Q + TWO_PI * np.round((seed - Q) / TWO_PI)
        out = np.where(out > hi, out - TWO_PI, out)
        return np.where(out < lo, out + TWO_PI, out)

    def _polish(self, q0, target: pin.SE3, pos_tol, rot_tol, max_iter):
        """Newton / damped least squares on the TCP pose from q0, clamped to the limits.
        Returns (q, (pos_err, rot_err)) with q None if the tolerances were not met."""
        model, data, fid = self.model, self.data, self.tcp_id
        lo, hi = self.limits.q_min, self.limits.q_max
        q = np.clip(np.array(q0, dtype=float), lo, hi)
        R_t, p_t = target.rotation, target.translation
        err = (float("inf"), float("inf"))
        lam2 = 1e-10
        for it in range(max_iter + 1):
            pin.forwardKinematics(model, data, q)
            M = pin.updateFramePlacement(model, data, fid)
            dp = p_t - M.translation
            dw = M.rotation @ pin.log3(M.rotation.T @ R_t)
            e_p, e_r = math.sqrt(dp @ dp), math.sqrt(dw @ dw)
            err = (e_p, e_r)
            if e_p <= pos_tol and e_r <= rot_tol:
                return q, err
            if it == max_iter:
                break
            J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
            e = np.concatenate([dp, dw])
            # damping grows with the error: Newton near the solution, DLS far from it
            lam2 = 1e-10 + 1e-3 * min(1.0, e_p + 0.1 * e_r)
            dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), e)
            nrm = float(np.max(np.abs(dq)))
            if nrm > 0.5:
                dq *= 0.5 / nrm
            q = np.clip(q + dq, lo, hi)
        return None, err


# --- loading ---------------------------------------------------------------------------------

def load_robot(name_or_path: str | os.PathLike = "ur5e", T_flange_tcp: np.ndarray | None = None) -> RobotModel:
    """Load a robot description: a shipped name ("ur5e", "ur10e", ...), a robot YAML, or a
    URDF with a YAML of the same name beside it (format pbd-robot.robot version 1).
    ``T_flange_tcp`` (4, 4) overrides the file's TCP offset."""
    text = os.fspath(name_or_path)
    p = Path(text)
    if p.suffix == "" and os.sep not in text and "/" not in text:
        yaml_path = packaged_file("robots", f"{text}.yaml")
    elif p.suffix.lower() == ".urdf":
        yaml_path = p.with_suffix(".yaml")
        if not yaml_path.is_file():
            raise InputError(f"{p}: robot description needs {yaml_path.name} beside it (limits, period, TCP)")
    else:
        yaml_path = p
    return _load_yaml(yaml_path, T_flange_tcp)


def _load_yaml(path: Path, T_override) -> RobotModel:
    doc = load_document(path, "robot description")
    check_format(doc, path, ROBOT_FORMAT)
    name = str(field(doc, "name", path))
    urdf = path.parent / str(field(doc, "urdf", path))
    if not urdf.is_file():
        raise InputError(f"{path}: urdf {urdf} not found")
    period = as_float(field(doc, "control_period_s", path), path, "control_period_s", positive=True)
    lim = field(doc, "limits", path)
    if not isinstance(lim, dict):
        raise InputError(f"{path}: limits must be a mapping")
    arrs = {}
    for key in ("position_min_rad", "position_max_rad", "velocity_rad_s", "acceleration_rad_s2", "jerk_rad_s3"):
        arrs[key] = as_array(field(lim, key, path, "limits: "), (N_JOINTS,), path, f"limits.{key}")
    for key in ("velocity_rad_s", "acceleration_rad_s2", "jerk_rad_s3"):
        if np.any(arrs[key] <= 0):
            j = int(np.argmax(arrs[key] <= 0))
            raise InputError(f"{path}: limits.{key}: joint {j + 1} must be positive, got {arrs[key][j]}")
    if np.any(arrs["position_min_rad"] >= arrs["position_max_rad"]):
        j = int(np.argmax(arrs["position_min_rad"] >= arrs["position_max_rad"]))
        raise InputError(f"{path}: limits: joint {j + 1} position_min_rad must be below position_max_rad")
    limits = JointLimits(arrs["position_min_rad"], arrs["position_max_rad"], arrs["velocity_rad_s"],
                         arrs["acceleration_rad_s2"], arrs["jerk_rad_s3"])
    for a in (limits.q_min, limits.q_max, limits.qd_max, limits.qdd_max, limits.qddd_max):
        a.setflags(write=False)
    dh = None
    if "dh" in doc:
        dd = doc["dh"]
        if not isinstance(dd, dict):
            raise InputError(f"{path}: dh must be a mapping with a_m, d_m, alpha_rad")
        dh = DHTable(*(as_array(field(dd, k, path, "dh: "), (N_JOINTS,), path, f"dh.{k}") for k in ("a_m", "d_m", "alpha_rad")))
    if T_override is not None:
        T_tcp = np.asarray(T_override, dtype=float)
        if not is_rigid(T_tcp):
            raise InputError(f"{name}: T_flange_tcp must be a rigid 4x4 transform")
    else:
        tcp = doc.get("tcp_offset", {"xyz_m": [0, 0, 0], "rotvec_rad": [0, 0, 0]})
        if not isinstance(tcp, dict):
            raise InputError(f"{path}: tcp_offset must be a mapping with xyz_m and rotvec_rad")
        T_tcp = make_T(matrix_from_rotvec(as_array(field(tcp, "rotvec_rad", path, "tcp_offset: "), (3,), path, "tcp_offset.rotvec_rad")),
                       as_array(field(tcp, "xyz_m", path, "tcp_offset: "), (3,), path, "tcp_offset.xyz_m"))
    flange = str(doc.get("flange_frame", "tool0"))
    try:
        model = pin.buildModelFromUrdf(str(urdf))
    except (RuntimeError, ValueError) as e:
        raise InputError(f"{urdf}: cannot build a kinematic model ({str(e).splitlines()[0] if str(e) else e})") from None
    if model.nq != N_JOINTS:
        raise InputError(f"{urdf}: expected {N_JOINTS} revolute joints, got nq = {model.nq}")
    if not model.existFrame(flange):
        raise InputError(f"{urdf}: no frame {flange!r} (flange_frame in {path.name})")
    joints = tuple(doc.get("joints", [model.names[j] for j in range(1, model.njoints)]))
    urdf_joints = tuple(model.names[j] for j in range(1, model.njoints))
    if joints != urdf_joints:
        raise InputError(f"{path}: joints {list(joints)} do not match the URDF's {list(urdf_joints)}")
    adjacent = tuple(tuple(p) for p in doc.get("adjacent_links", []))
    return RobotModel(name=name, urdf_path=urdf, pin_model=model, limits=limits, period_s=period,
                      T_flange_tcp=T_tcp, dh=dh, series=str(doc.get("series", "")),
                      reach_m=float(doc.get("reach_m", float("nan"))),
                      payload_kg=float(doc.get("payload_kg", float("nan"))), joint_names=joints,
                      adjacent_links=adjacent, flange_frame=flange)


def shipped_robots() -> tuple[str, ...]:
    """Names of the robot descriptions shipped with pbd-robot."""
    return ("ur3e", "ur5e", "ur10e", "ur16e", "ur3", "ur5", "ur10")

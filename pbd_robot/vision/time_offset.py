"""The clock offset between two free-running cameras, estimated from the moving tool.

Two USB cameras stamp their frames with different latencies: the right camera's stamp
minus the left's for the same instant is a constant ``time_offset_s`` (the temporal model:
:mod:`pbd_robot.vision.timing`). :func:`estimate_time_offset` finds the offset at which the
moving tool's outlines fit the tool model best; a still tool carries no information about
it, and it refuses rather than invent one.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError
from ..geometry import inv_T
from .timing import RIGHT, CameraTiming, _geometry, _refine_all


@dataclass(frozen=True)
class OffsetEstimate:
    """offset_s : the right camera's clock minus the left one's [s]; sigma_s : its
    1-sigma uncertainty [s] (statistical_s and OFFSET_SYSTEMATIC_S together);
    statistical_s : the part the recording shows (:func:`offset_uncertainty`); frames :
    moving frames it rests on; median_speed_m_s : the tool tip's median speed over the
    recording [m/s]"""

    offset_s: float
    sigma_s: float
    frames: int
    median_speed_m_s: float
    statistical_s: float = float("nan")

    def line(self) -> str:
        return (f"clock offset {self.offset_s * 1e3:+.2f} ms (+-{self.sigma_s * 1e3:.2f} ms, of which "
                f"{self.statistical_s * 1e3:.2f} ms statistical) from {self.frames} frames of the moving tool "
                f"(median speed {self.median_speed_m_s * 1e3:.0f} mm/s)")


#: The part of the clock offset's uncertainty a recording does not show [s]: biases of the
#: marker measurement that vary with the place in the image, not from frame to frame, and
#: that the tool's motion turns into an offset. On the synthetic rig (0.2 m/s figure of
#: eight, 90 pairs, 8 ms exposure, offsets 0 and 7 ms) the estimate is 0.22-0.28 ms low
#: where its statistical part says +-0.06-0.08 ms (``bench tracking --motion``).
OFFSET_SYSTEMATIC_S = 0.3e-3

#: Frames of one block of the offset's uncertainty estimate [s]: errors of neighbouring
#: frames (the detector on a marker seen the same way, the motion model over the same
#: stretch) are alike, so the spread is measured between blocks this long, not frames.
OFFSET_BLOCK_S = 0.2


class _FrameCosts:
    """Each record's weighted reprojection cost (squared residuals over sigma, summed)
    with its pose refined at its left frame's time, as a function of the clock offset
    (the records' poses and motions held): :func:`refine_timed` for all records at once
    (one Gauss-Newton step for all poses: the offset search calls it a hundred times)."""

    def __init__(self, records, Ts, motions, tracker, timing: CameraTiming):
        tool_P, T_cams, f = _geometry(tracker)
        obs = [(i, o) for i, r in enumerate(records) for o in r.observations]
        self.n = len(records)
        self.frame = np.array([i for i, _ in obs])
        self.starts = np.searchsorted(self.frame, np.arange(self.n))   # every record has outlines, in order
        cam = np.array([o.camera for _, o in obs])
        self.right = cam == RIGHT
        axis = np.array([o.axis for _, o in obs])
        self.meas = axis[:, :2] / axis[:, 2:3]
        self.w = np.array([1.0 / o.sigma_px for _, o in obs])
        self.P_tool = tool_P[np.array([o.marker for _, o in obs])]
        # dt of every outline but for the offset: frame stamp - pose time + row * line delay
        self.dt0 = np.array([o.frame_t_s + timing.line_delay_s * o.row_px - records[i].t_s for i, o in obs])
        self.Rc = np.array([T_cams[c][:3, :3] for c in cam])
        self.tc = np.array([T_cams[c][:3, 3] for c in cam])
        self.fc = np.array([f[c] for c in cam], dtype=np.float64)
        self.T_start = np.array(Ts, dtype=np.float64)
        d = 3
        self.p_coef = np.zeros((self.n, 3, d))
        self.r_coef = np.zeros((self.n, 3, d))
        self.R_ref = np.repeat(np.eye(3)[None], self.n, axis=0)
        self.moving = np.zeros(self.n, bool)
        for k, m in enumerate(motions):
            if m is not None:
                self.p_coef[k, :, :m.p_coef.shape[1]] = m.p_coef
                self.r_coef[k, :, :m.r_coef.shape[1]] = m.r_coef
                self.R_ref[k] = m.R_ref
                self.moving[k] = True
        self.T0_inv = np.array([inv_T(m.T_at([0.0])[0]) if m is not None else np.eye(4) for m in motions])

    def _moved_points(self, offset: float) -> np.ndarray:
        """(m, 3) each outline's marker in the tool frame at the pose time, moved by the
        tool's motion from then to when it was seen: B(dt) @ P (see refine_timed)."""
        fr = self.frame
        dt = self.dt0 - offset * self.right
        powers = dt[:, None] ** np.arange(self.p_coef.shape[2])[None]
        p = np.einsum("mk,mjk->mj", powers, self.p_coef[fr])
        r = np.einsum("mk,mjk->mj", powers, self.r_coef[fr])
        R = self.R_ref[fr] @ Rotation.from_rotvec(r).as_matrix()
        Ti = self.T0_inv[fr]
        B_R = Ti[:, :3, :3] @ R
        B_t = np.einsum("mij,mj->mi", Ti[:, :3, :3], p) + Ti[:, :3, 3]
        P = np.einsum("mij,mj->mi", B_R, self.P_tool) + B_t
        still = ~self.moving[fr]
        P[still] = self.P_tool[still]
        return P

    def __call__(self, offset: float, iterations: int = 10) -> np.ndarray:
        """(n,) the costs at clock offset ``offset`` [s]."""
        fr = self.frame
        P_tool = self._moved_points(offset)
        R, t = self.T_start[:, :3, :3].copy(), self.T_start[:, :3, 3].copy()
        scale = (self.fc * self.w)[:, None, None]
        for it in range(iterations + 1):
            P = np.einsum("mij,mj->mi", R[fr], P_tool) + t[fr]
            Pc = np.einsum("mij,mj->mi", self.Rc, P) + self.tc
            x, y, z = Pc[:, 0], Pc[:, 1], Pc[:, 2]
            res = (Pc[:, :2] / Pc[:, 2:3] - self.meas) * self.fc[:, None] * self.w[:, None]
            if it == iterations:
                break
            J_proj = np.zeros((len(fr), 2, 3))
            J_proj[:, 0, 0] = J_proj[:, 1, 1] = 1 / z
            J_proj[:, 0, 2] = -x / z ** 2
            J_proj[:, 1, 2] = -y / z ** 2
            J_P = np.zeros((len(fr), 3, 6))
            J_P[:, 0, 1], J_P[:, 0, 2] = P[:, 2], -P[:, 1]
            J_P[:, 1, 0], J_P[:, 1, 2] = -P[:, 2], P[:, 0]
            J_P[:, 2, 0], J_P[:, 2, 1] = P[:, 1], -P[:, 0]
            J_P[:, :, 3:] = np.eye(3)
            J = np.einsum("mab,mbc,mcd->mad", J_proj, self.Rc, J_P) * scale
            H = np.add.reduceat(np.einsum("mai,maj->mij", J, J), self.starts, axis=0)
            g = np.add.reduceat(np.einsum("mai,ma->mi", J, res), self.starts, axis=0)
            delta = -np.linalg.solve(H + 1e-9 * np.eye(6), g[:, :, None])[:, :, 0]
            dR = Rotation.from_rotvec(delta[:, :3]).as_matrix()
            R = dR @ R
            t = np.einsum("nij,nj->ni", dR, t) + delta[:, 3:]
            if np.abs(delta).max() < 1e-10:
                iterations = it + 1
        return np.add.reduceat(np.sum(res ** 2, axis=1), self.starts)


def _minimise(cost, lo: float, hi: float, step: float, tol: float) -> float:
    """The minimum of ``cost`` over [lo, hi]: a grid of ``step``, then golden section on
    the best cell's bracket down to ``tol``."""
    grid = np.arange(lo, hi + 1e-12, step)
    costs = np.array([cost(o) for o in grid])
    best = int(np.argmin(costs))
    a, b = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
    g = (np.sqrt(5) - 1) / 2
    x1, x2 = b - g * (b - a), a + g * (b - a)
    f1, f2 = cost(x1), cost(x2)
    while b - a > tol:
        if f1 < f2:
            b, x2, f2 = x2, x1, f1
            x1 = b - g * (b - a)
            f1 = cost(x1)
        else:
            a, x1, f1 = x1, x2, f2
            x2 = a + g * (b - a)
            f2 = cost(x2)
    return 0.5 * (a + b)


def offset_uncertainty(t_s: np.ndarray, c_lo: np.ndarray, c_mid: np.ndarray, c_hi: np.ndarray, h: float,
                       n_res: int, n_params: int, block_s: float = OFFSET_BLOCK_S) -> float:
    """1-sigma uncertainty [s] of an offset at the minimum of a sum of per-frame costs,
    from each frame's cost at the minimum and ``h`` [s] either side (``c_*`` (n,), frames
    at times ``t_s`` (n,) [s]). The larger of: the curvature of the total cost with the
    fit's own noise level (``n_res`` residuals, ``n_params`` parameters), and the spread of
    the per-frame slopes between blocks of ``block_s`` (a sandwich estimate: it holds
    when neighbouring frames' errors are alike and the noise is not what the model
    says)."""
    slope = (c_hi - c_lo) / (2 * h)
    curvature = float(np.sum(c_lo + c_hi - 2 * c_mid) / h ** 2)
    if not curvature > 0:
        return float("inf")
    scale = float(np.sum(c_mid)) / max(n_res - n_params, 1)
    model = np.sqrt(2.0 * scale / curvature)
    # the slopes summed per block; the estimate moves by -sum(slopes) / curvature
    blocks = np.floor((np.asarray(t_s) - np.min(t_s)) / block_s).astype(int)
    g = np.bincount(blocks, weights=slope)
    g = g[np.bincount(blocks) > 0]
    nb = len(g)
    sandwich = np.sqrt(nb / max(nb - 1, 1) * np.sum((g - g.mean()) ** 2)) / curvature if nb > 1 else np.inf
    return float(max(model, sandwich))


def estimate_time_offset(records, tracker, timing: CameraTiming = CameraTiming(), search_s: float = 0.025,
                         half_window_s: float = 0.075, min_speed_m_s: float = 0.02,
                         max_sigma_s: float = 0.5e-3) -> OffsetEstimate:
    """The right camera's clock offset that best fits the moving tool's outlines: the
    weighted reprojection cost of every pose refined at its left frame's time, as a
    function of the offset, searched over ``timing.time_offset_s +- search_s`` and
    refined to its minimum; then the poses and their motion are refined again with that
    offset and the minimum is looked for once more near it (the motion fitted to poses
    made with a wrong offset is slightly wrong too). Only frames where the tip moves
    faster than ``min_speed_m_s`` count. The uncertainty: :func:`offset_uncertainty` and
    OFFSET_SYSTEMATIC_S.
    Raises InputError when the tool hardly moved or the minimum is not sharp enough
    (uncertainty over ``max_sigma_s``): a still tool says nothing about the offset."""
    usable = [r for r in records if r.observations]
    if len(usable) < 5:
        raise InputError(f"clock offset: {len(usable)} frame pairs with a pose; at least 5 are needed")
    Ts = [r.pose.T_cam_tool for r in usable]
    Ts, _, motions = _refine_all(usable, tracker, timing, half_window_s, Ts)
    speeds = np.array([motions[i].speed_m_s if motions.get(i) is not None else 0.0 for i in range(len(usable))])
    median_speed = float(np.median(speeds))
    moving_idx = [i for i, s in enumerate(speeds) if s > min_speed_m_s]
    if len(moving_idx) < 10:
        raise InputError(f"clock offset: the tool hardly moved (median speed {median_speed * 1e3:.1f} mm/s, "
                         f"{len(moving_idx)} frames faster than {min_speed_m_s * 1e3:.0f} mm/s): a still tool says "
                         "nothing about the cameras' clock offset; record the tool moving (0.1-0.3 m/s) or give it "
                         "(--time-offset-ms)")
    moving = [usable[i] for i in moving_idx]
    c0 = timing.time_offset_s
    offset, lo, hi, step, tol = c0, c0 - search_s, c0 + search_s, 2.5e-3, 0.1e-3
    for _ in range(2):
        Tm, mm = [Ts[i] for i in moving_idx], [motions[i] for i in moving_idx]

        costs = _FrameCosts(moving, Tm, mm, tracker, timing)

        def cost(o, costs=costs):
            return float(np.sum(costs(o)))

        offset = _minimise(cost, lo, hi, step, tol)
        if abs(offset - c0) > search_s - 1e-3:
            raise InputError(f"clock offset: the best fit {offset * 1e3:+.1f} ms is at the edge of the search "
                             f"({c0 * 1e3:+.1f} +- {search_s * 1e3:.0f} ms); the cameras' clocks differ more than that")
        # the poses and their motion again with this offset, the search again near it
        Ts, _, motions = _refine_all(usable, tracker, replace(timing, time_offset_s=offset), half_window_s, Ts)
        lo, hi, step, tol = offset - 1.5e-3, offset + 1.5e-3, 0.75e-3, 0.01e-3
    Tm, mm = [Ts[i] for i in moving_idx], [motions[i] for i in moving_idx]
    h = 1.0e-3
    costs = _FrameCosts(moving, Tm, mm, tracker, timing)
    c_lo, c_mid, c_hi = (costs(o) for o in (offset - h, offset, offset + h))
    n_res = sum(2 * len(r.observations) for r in moving)
    statistical = offset_uncertainty(np.array([r.t_s for r in moving]), c_lo, c_mid, c_hi, h, n_res,
                                     6 * len(moving) + 1)
    sigma = float(np.hypot(statistical, OFFSET_SYSTEMATIC_S))
    if not sigma <= max_sigma_s:
        raise InputError(f"clock offset: not determined by this recording (uncertainty {sigma * 1e3:.2f} ms, "
                         f"{len(moving_idx)} moving frames, median speed {median_speed * 1e3:.0f} mm/s); record the "
                         "tool moving in all directions or give it (--time-offset-ms)")
    return OffsetEstimate(float(offset), sigma, len(moving_idx), median_speed, statistical)

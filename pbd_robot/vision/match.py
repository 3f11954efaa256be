"""Stereo correspondence of sphere outlines and their triangulation.

A left and a right outline can be the same sphere only if their centre rays satisfy the
epipolar constraint and the sphere sizes they imply agree with each other and with one
of the tool's markers. Triangulation uses the optimal (Hartley-Sturm) correction of the
two centre rays, then the linear method, in normalized image coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .camera import StereoRig
from .compiled import jit
from .detect import Circle


@dataclass(frozen=True)
class StereoPoint:
    """A sphere seen in both images.

    p_cam : (3,) sphere centre in the left camera frame [m]
    radius_m : sphere radius implied by the outline sizes [m]
    left, right : indices of the outlines in the left / right circle lists
    epipolar_px : distance of the right centre from the left centre's epipolar line [px]
    """

    p_cam: np.ndarray
    radius_m: float
    left: int
    right: int
    epipolar_px: float


@dataclass(frozen=True)
class MatchConfig:
    epipolar_tol_px: float = 2.5
    depth_range_m: tuple[float, float] = (0.2, 5.0)
    # The size an outline implies is at most a little too large (noise) but can be much
    # too small: on a dim sphere lit from the front the limb is darker than the background
    # and only the bright part is found. So a marker of radius r takes implied sizes in
    # [radius_low * r - radius_abs_m, radius_high * r + radius_abs_m]; the tool's distances
    # then decide (pose.identify_markers).
    radius_low: float = 0.7
    radius_high: float = 1.12
    radius_abs_m: float = 0.5e-3
    radius_agree_rel: float = 0.2       # left and right implied sizes agree within this fraction

    def compatible(self, r_est, r_marker):
        """True where an implied size r_est can be a marker of radius r_marker (broadcasts)."""
        r_est, r_marker = np.asarray(r_est), np.asarray(r_marker)
        return ((r_est >= self.radius_low * r_marker - self.radius_abs_m)
                & (r_est <= self.radius_high * r_marker + self.radius_abs_m))


def triangulate(rig: StereoRig, x_left: np.ndarray, x_right: np.ndarray) -> np.ndarray:
    """Points (N, 3) in the left camera frame [m] from normalized image coordinates
    (N, 2) in each camera, after the optimal correction onto the epipolar geometry."""
    x_left, x_right = optimal_correction(rig.essential(), x_left, x_right)
    P1, P2 = rig.projection_matrices()
    X = cv2.triangulatePoints(P1, P2, x_left.T, x_right.T)
    return (X[:3] / X[3]).T


def optimal_correction(E: np.ndarray, x_left: np.ndarray, x_right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nearest point pairs (N, 2) each, normalized image coordinates, to x_left and
    x_right (N, 2) that satisfy the epipolar constraint x_right' E x_left = 0 exactly
    (least squares in the image: the correction of Hartley and Sturm, as cv2.correctMatches),
    by Lindstrom's two-step closed form ("Triangulation made easy", CVPR 2010, niter2):
    the same points to ~1e-11 (1e-8 px), compiled, point by point (~2 us for five
    points; cv2.correctMatches: ~90 us per point)."""
    x_left = np.ascontiguousarray(x_left, dtype=np.float64).reshape(-1, 2)
    x_right = np.ascontiguousarray(x_right, dtype=np.float64).reshape(-1, 2)
    out_left, out_right = np.empty_like(x_left), np.empty_like(x_right)
    _optimal_correction_kernel(np.ascontiguousarray(E, dtype=np.float64), x_left, x_right, out_left, out_right)
    return out_left, out_right


@jit
def _optimal_correction_kernel(E, x_left, x_right, out_left, out_right):
    """:func:`optimal_correction` into out_left, out_right (N, 2)."""
    for i in range(x_left.shape[0]):
        u, v = x_left[i, 0], x_left[i, 1]
        p, q = x_right[i, 0], x_right[i, 1]
        # the constraint's gradient in the right image (E x_left)[:2] and in the left one (x_right' E)[:2]
        nr0 = E[0, 0] * u + E[0, 1] * v + E[0, 2]
        nr1 = E[1, 0] * u + E[1, 1] * v + E[1, 2]
        nl0 = p * E[0, 0] + q * E[1, 0] + E[2, 0]
        nl1 = p * E[0, 1] + q * E[1, 1] + E[2, 1]
        a = nr0 * (E[0, 0] * nl0 + E[0, 1] * nl1) + nr1 * (E[1, 0] * nl0 + E[1, 1] * nl1)
        b = 0.5 * (nr0 * nr0 + nr1 * nr1 + nl0 * nl0 + nl1 * nl1)
        c = p * nr0 + q * nr1 + (E[2, 0] * u + E[2, 1] * v + E[2, 2])
        d = math.sqrt(max(b * b - a * c, 0.0))
        lam = c / (b + d)
        dr0, dr1, dl0, dl1 = lam * nr0, lam * nr1, lam * nl0, lam * nl1
        nr0, nr1 = nr0 - (E[0, 0] * dl0 + E[0, 1] * dl1), nr1 - (E[1, 0] * dl0 + E[1, 1] * dl1)
        nl0, nl1 = nl0 - (dr0 * E[0, 0] + dr1 * E[1, 0]), nl1 - (dr0 * E[0, 1] + dr1 * E[1, 1])
        lam = lam * 2.0 * d / (nr0 * nr0 + nr1 * nr1 + nl0 * nl0 + nl1 * nl1)
        out_left[i, 0], out_left[i, 1] = u - lam * nl0, v - lam * nl1
        out_right[i, 0], out_right[i, 1] = p - lam * nr0, q - lam * nr1


def match_circles(rig: StereoRig, left: list[Circle], right: list[Circle], marker_radii_m: np.ndarray,
                  config: MatchConfig = MatchConfig()) -> list[StereoPoint]:
    """Every left/right outline pair that can be the same marker sphere.

    marker_radii_m : (K,) radii of the tool's markers [m]; a pair whose implied sphere
    size fits none of them is not a marker.
    """
    if not left or not right:
        return []
    E = rig.essential()
    f_right = rig.right.f_px
    axes_l = np.array([c.axis for c in left])
    axes_r = np.array([c.axis for c in right])
    xl = axes_l[:, :2] / axes_l[:, 2:3]
    xr = axes_r[:, :2] / axes_r[:, 2:3]
    hl = np.column_stack([xl, np.ones(len(xl))])
    hr = np.column_stack([xr, np.ones(len(xr))])
    lines = hl @ E.T                                            # (L, 3) epipolar lines in the right image
    dist = np.abs(hr @ lines.T).T / np.linalg.norm(lines[:, :2], axis=1)[:, None] * f_right   # (L, R) px
    ii, jj = np.nonzero(dist < config.epipolar_tol_px)
    if len(ii) == 0:
        return []
    P = triangulate(rig, xl[ii], xr[jj])
    d_left = np.linalg.norm(P, axis=1)
    P_right = P @ rig.R.T + rig.T
    d_right = np.linalg.norm(P_right, axis=1)
    r_left = d_left * np.sin(np.array([c.alpha for c in left])[ii])
    r_right = d_right * np.sin(np.array([c.alpha for c in right])[jj])
    z_lo, z_hi = config.depth_range_m
    r = 0.5 * (r_left + r_right)
    keep = ((z_lo < P[:, 2]) & (P[:, 2] < z_hi) & (z_lo < P_right[:, 2]) & (P_right[:, 2] < z_hi)
            & ~(np.abs(r_left - r_right) > config.radius_agree_rel * r + 0.5e-3)
            & config.compatible(r[:, None], np.asarray(marker_radii_m)[None]).any(axis=1))
    return [StereoPoint(P[k], float(r[k]), int(ii[k]), int(jj[k]), float(dist[ii[k], jj[k]]))
            for k in np.nonzero(keep)[0]]

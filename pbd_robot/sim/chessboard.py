"""Chessboards filmed by the synthetic rig (for stereo calibration), with exact corners.

The ``board`` frame: origin at the first inner corner, x along a row of inner corners,
y down the columns, z into the board (OpenCV's object points ``(i * square, j * square, 0)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry import look_at, make_T, transform_points
from ..vision.camera import StereoRig
from . import render as _r
from .stereo_rig import (DEFAULT_LIGHTING, LIGHTING_CONDITIONS, WORK_AXES_CAM, WORK_CENTER_CAM, Lighting, T_cami_cam,
                         _base_image, _outline_bbox, camera_centers, default_rig)


def chessboard_points(inner: tuple[int, int] = (9, 6), square_m: float = 0.025) -> np.ndarray:
    """(nx * ny, 3) inner corners in the board frame [m], OpenCV's order (x fastest):
    ``(i * square_m, j * square_m, 0)``."""
    nx, ny = inner
    j, i = np.mgrid[0:ny, 0:nx]
    return np.column_stack([i.ravel() * square_m, j.ravel() * square_m, np.zeros(nx * ny)]).astype(np.float64)


def _board_outline(inner, square_m, border_m) -> np.ndarray:
    """(4, 3) outer corners of the board (squares plus white border) in the board frame."""
    nx, ny = inner
    x0, y0 = -square_m - border_m, -square_m - border_m
    x1, y1 = nx * square_m + border_m, ny * square_m + border_m
    return np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float)


@dataclass
class _BoardView:
    R: np.ndarray          # board axes in the camera frame
    p: np.ndarray          # board origin in the camera frame [m]
    inner: tuple[int, int]
    square_m: float
    border_m: float
    shading: _r.Shading

    WHITE = 0.85
    BLACK = 0.05

    def evaluate(self, uv: np.ndarray, D: np.ndarray):
        n = self.R[:, 2]
        denom = D @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.p @ n) / denom
        P = t[:, None] * D - self.p
        x, y = P @ self.R[:, 0], P @ self.R[:, 1]
        nx, ny = self.inner
        s, b = self.square_m, self.border_m
        on = (np.isfinite(t) & (t > 0) & (x >= -s - b) & (x <= nx * s + b) & (y >= -s - b) & (y <= ny * s + b))
        in_squares = (x >= -s) & (x < nx * s) & (y >= -s) & (y < ny * s)
        black = in_squares & ((np.floor(x / s) + np.floor(y / s)) % 2 == 0)
        label = np.where(on, np.where(black, 2, 1), 0).astype(np.int32)
        # a matt plane under a directional light: one radiance per colour
        front = float(self.p @ n) > 0                          # the camera sees the printed face
        normal = -n if front else n
        lit = self.shading.ambient + self.shading.intensity * max(float(normal @ self.shading.light), 0.0)
        l_white, l_black = (self.WHITE * lit, self.BLACK * lit) if front else (0.3 * lit, 0.3 * lit)
        value = np.where(on, np.where(black, l_black, l_white), 0.0)
        return label, value


def render_chessboard(rig: StereoRig, T_cam_board: np.ndarray, rng: np.random.Generator,
                      inner: tuple[int, int] = (9, 6), square_m: float = 0.025,
                      lighting: Lighting | None = None, background_seed: int | None = 0,
                      border_m: float | None = None,
                      supersample: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) uint8 (H, W) images of a planar chessboard at T_cam_board (4, 4) in
    the left camera frame [m]: ``inner`` = (columns, rows) of inner corners, squares of
    ``square_m`` [m], a white border of ``border_m`` (default one square) round the
    squares. The board frame is OpenCV's (see :func:`chessboard_points`); its inner
    corners project to ``Camera.project`` of those points. Edge pixels get
    ``supersample``**2 subsamples (8x8 by default: straight, nearly axis-aligned edges
    need finer coverage steps than round outlines)."""
    T_cam_board = np.asarray(T_cam_board, dtype=np.float64)
    if T_cam_board.shape != (4, 4):
        raise InputError(f"render_chessboard: T_cam_board must be 4x4, got {T_cam_board.shape}")
    if not (square_m > 0 and square_m < 1.0):
        raise InputError(f"render_chessboard: square_m is {square_m}; it is in metres (expected 0 < square_m < 1)")
    if min(inner) < 2:
        raise InputError(f"render_chessboard: inner corners must be at least 2x2, got {inner}")
    lighting = lighting or LIGHTING_CONDITIONS[DEFAULT_LIGHTING]
    border_m = square_m if border_m is None else border_m
    images = []
    for index in (0, 1):
        camera = rig.camera(index)
        T_c_cam = T_cami_cam(rig, index)
        T_c_board = T_c_cam @ T_cam_board
        view = _BoardView(T_c_board[:3, :3], T_c_board[:3, 3], tuple(inner), float(square_m), float(border_m),
                          lighting.shading(T_c_cam[:3, :3]))
        img = _base_image(camera, index, background_seed, lighting)
        corners = _board_outline(inner, square_m, border_m)
        edge_pts = np.vstack([corners[i] + np.linspace(0, 1, 24)[:, None] * (corners[(i + 1) % 4] - corners[i])
                              for i in range(4)])
        P = transform_points(T_c_board, edge_pts)
        if np.all(P[:, 2] > 0):
            box = _r.clip_box(_outline_bbox(camera.project(P)), camera.width, camera.height)
            if box is not None:
                _r.render_region(img, _r.ray_map(camera), box, view.evaluate, supersample)
        images.append(_r.sensor(img, rng, lighting.gain, lighting.noise_sigma, lighting.blur_sigma, lighting.shot_noise))
    return images[0], images[1]


def random_board_poses(rng: np.random.Generator, n: int, rig: StereoRig | None = None,
                       inner: tuple[int, int] = (9, 6), square_m: float = 0.025, max_tilt_deg: float = 40.0,
                       margin_px: float = 20.0) -> list[np.ndarray]:
    """``n`` diverse T_cam_board (4, 4): board centres spread over the working volume
    (0.65..1.35 m deep), tilted up to +-``max_tilt_deg`` about both board axes and
    turned +-20 deg in plane, each fully visible (with its white border, ``margin_px``
    from the edges) in BOTH cameras and facing both (< 65 deg from their lines of sight)."""
    from scipy.spatial.transform import Rotation
    rig = rig or default_rig()
    centers = camera_centers(rig)
    mid = centers.mean(axis=0)
    nx, ny = inner
    local_center = np.array([(nx - 1) * square_m / 2, (ny - 1) * square_m / 2, 0.0])
    outline = _board_outline(inner, square_m, square_m)
    poses = []
    for _ in range(200 * max(n, 1)):
        if len(poses) == n:
            break
        c = WORK_CENTER_CAM + WORK_AXES_CAM @ (rng.uniform(-0.5, 0.5, size=3) * np.array([0.5, 0.35, 0.7]))
        view_dir = c - mid
        view_dir /= np.linalg.norm(view_dir)
        R0 = look_at(mid, c, -WORK_AXES_CAM[:, 1])        # board z away from the rig, x across, y down
        tilt = Rotation.from_euler("xyz", [rng.uniform(-max_tilt_deg, max_tilt_deg),
                                           rng.uniform(-max_tilt_deg, max_tilt_deg),
                                           rng.uniform(-20.0, 20.0)], degrees=True).as_matrix()
        R = R0 @ tilt
        T = make_T(R, c - R @ local_center)
        ok = True
        for index in (0, 1):
            camera = rig.camera(index)
            T_c_board = T_cami_cam(rig, index) @ T
            P = transform_points(T_c_board, outline)
            if np.any(P[:, 2] <= 0.2):
                ok = False
                break
            uv = camera.project(P)
            if (uv.min(axis=0) < margin_px).any() or uv[:, 0].max() > camera.width - 1 - margin_px \
                    or uv[:, 1].max() > camera.height - 1 - margin_px:
                ok = False
                break
            sight = T_c_board[:3, 3] + T_c_board[:3, :3] @ local_center
            cos_a = float(T_c_board[:3, 2] @ sight / np.linalg.norm(sight))
            if cos_a < np.cos(np.deg2rad(65.0)):
                ok = False
                break
        if ok:
            poses.append(T)
    if len(poses) < n:
        raise InputError(f"random_board_poses: found only {len(poses)} of {n} board poses visible in both cameras")
    return poses

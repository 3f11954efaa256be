"""Random scenes for the synthetic rig: tool poses spread over the working volume, stray
reflections (see :mod:`.stereo_rig` for the frames and the volume)."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..geometry import make_T, transform_points
from ..tool import Tool
from ..vision.camera import StereoRig
from .stereo_rig import (WORK_AXES_CAM, WORK_CENTER_CAM, WORK_SIZE_M, Distractor, T_cami_cam, _default_tool,
                         camera_centers, default_rig)


def random_tool_pose(rng: np.random.Generator, max_tilt_deg: float = 45.0, rig: StereoRig | None = None,
                     margin_px: float | None = 10.0, tool: Tool | None = None) -> np.ndarray:
    """A random T_cam_tool (4, 4): the tip uniform in the working volume, the tool's up
    axis (-z of the tool frame, tip -> markers) within ``max_tilt_deg`` of the direction
    from the tip to the midpoint of the camera centres (uniform on that cone's cap), any
    rotation about the up axis.

    margin_px : draw again (rarely needed: at a corner of the volume, tilted fully
        outwards) until every marker's disc is at least this far inside both images;
        None = no check, the plain distribution.
    """
    rig = rig or default_rig()
    mid = camera_centers(rig).mean(axis=0)
    for _ in range(1000):
        T = _tool_pose_draw(rng, max_tilt_deg, mid)
        if margin_px is None or _markers_inside(rig, tool or _default_tool(), T) >= margin_px:
            return T
    raise InputError(f"random_tool_pose: no pose with all markers {margin_px} px inside both images in 1000 draws")


def _tool_pose_draw(rng: np.random.Generator, max_tilt_deg: float, mid: np.ndarray) -> np.ndarray:
    tip = WORK_CENTER_CAM + WORK_AXES_CAM @ (rng.uniform(-0.5, 0.5, size=3) * np.array(WORK_SIZE_M))
    to_cams = mid - tip
    to_cams /= np.linalg.norm(to_cams)
    cos_max = np.cos(np.deg2rad(max_tilt_deg))
    cos_t = rng.uniform(cos_max, 1.0)
    sin_t = np.sqrt(max(0.0, 1.0 - cos_t ** 2))
    phi = rng.uniform(0, 2 * np.pi)
    a = np.cross(to_cams, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(to_cams, a)
    up = cos_t * to_cams + sin_t * (np.cos(phi) * a + np.sin(phi) * b)
    z = -up
    x = np.cross(z, [0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    spin = rng.uniform(0, 2 * np.pi)
    x, y = np.cos(spin) * x + np.sin(spin) * y, -np.sin(spin) * x + np.cos(spin) * y
    return make_T(np.column_stack([x, y, z]), tip)


def _markers_inside(rig: StereoRig, tool: Tool, T_cam_tool: np.ndarray) -> float:
    """Smallest distance [px] from a marker's disc (centre projection +- f r / z) to an
    image border over both images (negative: out of the image)."""
    worst = np.inf
    for index in (0, 1):
        camera = rig.camera(index)
        P = transform_points(T_cami_cam(rig, index) @ T_cam_tool, tool.P_tool)
        if np.any(P[:, 2] <= 0):
            return -np.inf
        uv = camera.project(P)
        r = camera.f_px * tool.radii_m / P[:, 2]
        worst = min(worst, float(np.min(np.concatenate([uv[:, 0] - r, uv[:, 1] - r, camera.width - 1 - uv[:, 0] - r,
                                                        camera.height - 1 - uv[:, 1] - r]))))
    return worst


def random_distractors(rng: np.random.Generator, n_per_image: int, T_cam_tool: np.ndarray | None = None,
                       rig: StereoRig | None = None, tool: Tool | None = None,
                       radius_px: tuple[float, float] = (4.0, 20.0), brightness: tuple[float, float] = (0.9, 1.6),
                       near_tool_prob: float = 0.3) -> tuple[Distractor, ...]:
    """``n_per_image`` stray reflections in each image, independently placed: uniformly
    over the image, or (with probability ``near_tool_prob``, when ``T_cam_tool`` is given)
    just beside a marker's disc (gap 2..40 px). Radii uniform in ``radius_px`` [px]."""
    rig = rig or default_rig()
    out = []
    for index in (0, 1):
        camera = rig.camera(index)
        near = []
        if T_cam_tool is not None:
            tool = tool or _default_tool()
            T_c_tool = T_cami_cam(rig, index) @ np.asarray(T_cam_tool, float)
            P = transform_points(T_c_tool, tool.P_tool)
            near = [(camera.project(p)[0], camera.f_px * r / p[2]) for p, r in zip(P, tool.radii_m)]
        for _ in range(n_per_image):
            r = float(rng.uniform(*radius_px))
            if near and rng.uniform() < near_tool_prob:
                c, rm = near[int(rng.integers(len(near)))]
                ang = rng.uniform(0, 2 * np.pi)
                dist = rm + r + rng.uniform(2.0, 40.0)
                center = c + dist * np.array([np.cos(ang), np.sin(ang)])
            else:
                center = np.array([rng.uniform(0, camera.width - 1), rng.uniform(0, camera.height - 1)])
            out.append(Distractor(index, (float(center[0]), float(center[1])), r, float(rng.uniform(*brightness)),
                                  float(rng.uniform(0.6, 1.6))))
    return tuple(out)

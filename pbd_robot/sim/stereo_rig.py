"""The synthetic stereo rig: a known two-camera rig that renders the teaching tool and
chessboards with exact ground truth.

Frames (docs/frames.md): ``cam`` = left camera optical frame (x right, y down, z forward),
``cam2`` = right camera, ``X_cam2 = R @ X_cam + T``; ``tool`` = teaching tool (origin at
the tip, +z towards the work); ``board`` = chessboard, origin at its first inner corner,
x along a row of inner corners, y down the columns, z into the board (OpenCV's object
points ``(i * square, j * square, 0)``).

The ``rig`` frame used to lay the cell out: origin midway between the camera centres,
x from the left to the right camera, y down, z forward. The working volume is a box
centred 1 m in front of the rig, its axes along the rig frame's: 0.6 m across (x), 0.4 m
high (y), 0.4 m deep (z).

Rendering is a ray caster (see :mod:`pbd_robot.sim.render`): every (sub)pixel is turned
into a ray through the lens model (``Camera.normalized``, OpenCV's distortion) and
intersected analytically with spheres, cylinders and planes.

The parts: the lighting conditions (:mod:`.lighting`), what a pair shows and the tool's
primitives (:mod:`.scene`), exact outlines in the image (:mod:`.outlines`); here the rig,
rendering and the markers' ground truth. Chessboards are rendered by :mod:`.chessboard`;
random tool poses and stray reflections are drawn by :mod:`.random_scenes`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import inv_T, look_at, make_T, transform_points
from ..vision.camera import Camera, StereoRig
from . import render as _r
from .lighting import DEFAULT_LIGHTING, LIGHTING_CONDITIONS, Lighting
from .outlines import _clip_halfplane, _outline_bbox, _primitive_bbox, _union, polygon_area_centroid, sphere_outline
from .scene import _OCCLUDER_LABEL, Distractor, Occluder, Scene, _default_tool, tool_primitives  # noqa: F401

# Names of the parts, used here and where the synthetic rig is used, re-exported
__all__ = ["IMAGE_SIZE", "BASELINE_M", "WORK_DISTANCE_M", "WORK_SIZE_M", "WORK_CENTER_CAM", "WORK_AXES_CAM",
           "default_rig", "camera_centers", "T_cami_cam", "render_view", "render_stereo", "project_markers",
           "MarkerTruth", "VISIBLE_MIN_FRACTION", "Lighting", "LIGHTING_CONDITIONS", "DEFAULT_LIGHTING", "Scene",
           "Distractor", "Occluder", "sphere_outline", "polygon_area_centroid"]

# ----------------------------------------------------------------------- the rig

IMAGE_SIZE = (1920, 1080)
BASELINE_M = 0.4
WORK_DISTANCE_M = 1.0
WORK_SIZE_M = (0.6, 0.4, 0.4)


def _rig_poses() -> tuple[np.ndarray, np.ndarray]:
    """(T_rig_cam, T_rig_cam2): both cameras on the rig's x axis, toed in so their optical
    axes pass through the working volume's centre, with small mounting errors."""
    from scipy.spatial.transform import Rotation
    target = np.array([0.0, 0.0, WORK_DISTANCE_M])
    up = np.array([0.0, -1.0, 0.0])
    poses = []
    for x, tweak_deg in ((-BASELINE_M / 2, (0.15, -0.1, 0.2)), (BASELINE_M / 2, (-0.2, 0.12, -0.3))):
        eye = np.array([x, 0.0, 0.0])
        R = look_at(eye, target, up)
        # a small mounting error: rotate about the camera's own axes, keeping the axis
        # close to the target (tenths of a degree)
        R = R @ Rotation.from_euler("xyz", tweak_deg, degrees=True).as_matrix()
        poses.append(make_T(R, eye))
    return poses[0], poses[1]


def default_rig() -> StereoRig:
    """The default synthetic rig's TRUE calibration: two 1920x1080 cameras, f ~ 1400 px,
    mild barrel distortion, baseline 0.4 m, toed in towards the working volume's centre
    1 m in front of the rig. ``calib/stereo.yaml`` holds the same values."""
    K1 = np.array([[1395.0, 0.0, 963.5], [0.0, 1396.2, 537.8], [0.0, 0.0, 1.0]])
    D1 = np.array([-0.102, 0.051, 0.0004, -0.0003, -0.008])
    K2 = np.array([[1402.0, 0.0, 956.4], [0.0, 1401.3, 543.1], [0.0, 0.0, 1.0]])
    D2 = np.array([-0.096, 0.046, -0.0002, 0.0005, -0.006])
    T_rig_cam, T_rig_cam2 = _rig_poses()
    T_cam2_cam = inv_T(T_rig_cam2) @ T_rig_cam
    w, h = IMAGE_SIZE
    return StereoRig(Camera(K1, D1, w, h), Camera(K2, D2, w, h), T_cam2_cam[:3, :3].copy(),
                     T_cam2_cam[:3, 3].copy(), rms_px=0.0)


def _work_frame() -> tuple[np.ndarray, np.ndarray]:
    T_rig_cam, _ = _rig_poses()
    T_cam_rig = inv_T(T_rig_cam)
    return transform_points(T_cam_rig, np.array([[0.0, 0.0, WORK_DISTANCE_M]]))[0], T_cam_rig[:3, :3].copy()


#: (3,) centre of the working volume in the left camera frame [m] (~1 m away).
#: WORK_AXES_CAM : (3, 3) the volume's axes (columns: across, high, deep) in the left
#: camera frame; WORK_SIZE_M gives the extent along each.
WORK_CENTER_CAM, WORK_AXES_CAM = _work_frame()


def camera_centers(rig: StereoRig) -> np.ndarray:
    """(2, 3) centres of the left and right cameras in the left camera frame [m]."""
    return np.array([np.zeros(3), -rig.R.T @ rig.T])


def T_cami_cam(rig: StereoRig, index: int) -> np.ndarray:
    """(4, 4) pose of the left camera frame in camera ``index``'s frame (0 left, 1 right)."""
    return np.eye(4) if index == 0 else rig.T_cam2_cam


@dataclass(frozen=True)
class _Patch:
    """Image-space occluder: square of half-side ``half`` about ``center`` cut by the
    line (uv - center) . n = offset (the patch is the side where it is >= offset)."""

    center: np.ndarray
    n: np.ndarray
    offset: float
    half: float
    radiance: float

    def contains(self, uv: np.ndarray) -> np.ndarray:
        q = uv - self.center
        a = q @ self.n
        b = q @ np.array([-self.n[1], self.n[0]])
        return (a >= self.offset) & (a <= self.half) & (np.abs(b) <= self.half)

    def bbox(self):
        return (self.center[0] - 1.5 * self.half, self.center[1] - 1.5 * self.half,
                self.center[0] + 1.5 * self.half, self.center[1] + 1.5 * self.half)


def _occluder_patch(occ: Occluder, camera: Camera, center_c: np.ndarray, radius: float, shading: _r.Shading) -> _Patch | None:
    if occ.fraction <= 0:
        return None
    outline = sphere_outline(camera, center_c, radius, 256)
    area, centroid = polygon_area_centroid(outline)
    r_disc = np.sqrt(area / np.pi)
    a = np.deg2rad(occ.angle_deg)
    n = np.array([np.cos(a), np.sin(a)])
    half = 1.6 * r_disc
    rel = outline - centroid
    lo, hi = float((rel @ n).min()), float((rel @ n).max())
    if occ.fraction >= 1.0:
        offset = lo - 1.0
    else:
        for _ in range(60):   # bisection: covered area decreases with the offset
            mid = 0.5 * (lo + hi)
            part = _clip_halfplane(rel, n, mid)
            covered = polygon_area_centroid(part)[0] if len(part) >= 3 else 0.0
            if covered > occ.fraction * area:
                lo = mid
            else:
                hi = mid
        offset = 0.5 * (lo + hi)
    facing = np.array([0.0, 0.0, -1.0])
    radiance = occ.albedo * (shading.ambient + shading.intensity * max(float(facing @ shading.light), 0.0))
    return _Patch(centroid, n, offset, half, radiance)


@dataclass
class _View:
    """Everything needed to ray-cast the scene in one camera."""

    camera: Camera
    prims: list
    patches: list
    shading: _r.Shading

    def __post_init__(self):
        self.boxes = [_primitive_bbox(self.camera, p) for p in self.prims]
        self.boxes = [None if b is None else (b[0] - 2, b[1] - 2, b[2] + 2, b[3] + 2) for b in self.boxes]

    def evaluate(self, uv: np.ndarray, D: np.ndarray):
        label, value, _ = _r.cast(self.prims, D, self.shading, uv, self.boxes)
        for patch in self.patches:
            inside = patch.contains(uv)
            label[inside] = _OCCLUDER_LABEL
            value[inside] = patch.radiance
        return label, value

    def bbox(self):
        return _union(self.boxes + [p.bbox() for p in self.patches])


def _view(rig: StereoRig, scene: Scene, index: int) -> _View:
    camera = rig.camera(index)
    T_c_cam = T_cami_cam(rig, index)
    T_c_tool = T_c_cam @ scene.T_cam_tool
    shading = scene.lighting.shading(T_c_cam[:3, :3])
    prims = tool_primitives(scene.tool, T_c_tool, scene.body, scene.thumb)
    patches = []
    for occ in scene.occluders:
        if occ.camera != index:
            continue
        k = scene.tool.ids.index(occ.marker_id)
        sph = prims[k]
        patch = _occluder_patch(occ, camera, sph.center, sph.radius, shading)
        if patch is not None:
            patches.append(patch)
    return _View(camera, prims, patches, shading)


# ------------------------------------------------------------------------ rendering


def _base_image(camera: Camera, index: int, seed: int | None, lighting: Lighting,
                distractors=()) -> np.ndarray:
    img = _r.background(seed, index, camera.width, camera.height) * np.float32(lighting.background)
    for d in distractors:
        if d.camera == index:
            _r.draw_soft_disc(img, np.asarray(d.center_px, float), float(d.radius_px), float(d.brightness),
                              float(d.softness_px))
    return img


def render_view(rig: StereoRig, scene: Scene, index: int, rng: np.random.Generator,
                supersample: int = _r.SUPERSAMPLE) -> np.ndarray:
    """One image (H, W) uint8 of ``scene`` from camera ``index`` (0 left, 1 right)."""
    camera = rig.camera(index)
    img = _base_image(camera, index, scene.background_seed, scene.lighting, scene.distractors)
    view = _view(rig, scene, index)
    box = view.bbox()
    if box is not None:
        box = _r.clip_box(box, camera.width, camera.height)
    if box is not None:
        _r.render_region(img, _r.ray_map(camera), box, view.evaluate, supersample)
    L = scene.lighting
    return _r.sensor(img, rng, L.gain, L.noise_sigma, L.blur_sigma, L.shot_noise)


def render_stereo(rig: StereoRig, scene: Scene, rng: np.random.Generator,
                  supersample: int = _r.SUPERSAMPLE) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) uint8 (H, W) grey images of the tool in ``scene``; ``rng`` draws the
    sensor noise (left first)."""
    return render_view(rig, scene, 0, rng, supersample), render_view(rig, scene, 1, rng, supersample)


# ---------------------------------------------------------------------- ground truth

#: a marker counts as ``visible`` when at most this share of its disc is hidden
VISIBLE_MIN_FRACTION = 0.99


@dataclass(frozen=True)
class MarkerTruth:
    """Ground truth of one marker in one image.

    center_px : (2,) Camera.project of the sphere centre [px] (what a triangulation of
        sphere centres needs; NOT the centre of the outline, which is an ellipse-like curve
        pushed away from the principal point)
    outline_center_px : (2,) centroid of the exact outline (area centroid) [px]
    radius_px : radius of the circle with the outline's area [px]
    depth_m : z of the sphere centre in this camera's frame [m]
    visible_fraction : share of the disc seen (not hidden by the body, another sphere,
        an occluder, nor outside the image), from 4x4 subsamples per pixel
    visible : visible_fraction >= VISIBLE_MIN_FRACTION
    """

    center_px: np.ndarray
    outline_center_px: np.ndarray
    radius_px: float
    depth_m: float
    visible_fraction: float
    visible: bool


def project_markers(rig: StereoRig, scene: Scene, supersample: int = _r.SUPERSAMPLE) -> dict[int, dict[int, MarkerTruth]]:
    """Ground truth of ``scene``: ``truth[camera][marker_id] -> MarkerTruth`` (camera 0
    left, 1 right)."""
    out: dict[int, dict[int, MarkerTruth]] = {}
    offsets = _r.subsample_offsets(supersample)
    for index in (0, 1):
        camera = rig.camera(index)
        view = _view(rig, scene, index)
        xy_map = _r.ray_map(camera)
        out[index] = {}
        for k, marker in enumerate(scene.tool.markers):
            sph = view.prims[k]
            c = sph.center
            center_px = camera.project(c)[0]
            outline = sphere_outline(camera, c, sph.radius, 256)
            area, centroid = polygon_area_centroid(outline)
            box = _outline_bbox(outline)
            u0, v0 = int(np.floor(box[0])) - 1, int(np.floor(box[1])) - 1
            u1, v1 = int(np.ceil(box[2])) + 2, int(np.ceil(box[3])) + 2
            uu, vv = np.meshgrid(np.arange(u0, u1, dtype=float), np.arange(v0, v1, dtype=float))
            uv = (np.column_stack([uu.ravel(), vv.ravel()])[:, None, :] + offsets[None]).reshape(-1, 2)
            xy = _r.interpolate_rays(xy_map, uv)
            D = np.column_stack([xy, np.ones(len(xy))])
            own = np.isfinite(sph.intersect(D))
            label, _ = view.evaluate(uv, D)
            inside = ((uv[:, 0] >= -0.5) & (uv[:, 0] < camera.width - 0.5)
                      & (uv[:, 1] >= -0.5) & (uv[:, 1] < camera.height - 0.5))
            seen = own & inside & (label == sph.label)
            n_own = int(own.sum())
            fraction = float(seen.sum() / n_own) if n_own else 0.0
            out[index][marker.id] = MarkerTruth(center_px, centroid, float(np.sqrt(area / np.pi)), float(c[2]),
                                                fraction, fraction >= VISIBLE_MIN_FRACTION)
    return out

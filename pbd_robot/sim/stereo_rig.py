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

Chessboards are rendered by :mod:`.chessboard`; random tool poses and stray reflections
are drawn by :mod:`.random_scenes`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ..errors import InputError
from ..geometry import inv_T, look_at, make_T, transform_points
from ..resources import default_file
from ..tool import Tool, load_tool
from ..vision.camera import Camera, StereoRig
from . import render as _r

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


# ------------------------------------------------------------------------ lighting


@dataclass(frozen=True)
class Lighting:
    """Light, surfaces' response and sensor settings of one condition.

    direction : unit vector in the LEFT camera frame pointing towards the (directional) light
    intensity : light strength (radiance of a white surface lit head-on = albedo * intensity)
    ambient : ambient level (radiance of a white surface in shadow = albedo * ambient)
    specular, shininess : Blinn-Phong highlight strength and exponent
    gain : exposure x gain, grey level = 255 * gain * radiance
    noise_sigma : read noise [grey levels]; shot_noise : variance per grey level (0 = off)
    blur_sigma : optical blur [px]
    background : brightness of the background (texture in [0, 1] x this)
    """

    direction: tuple[float, float, float] = (0.25, -0.6, -0.76)
    intensity: float = 0.75
    ambient: float = 0.25
    specular: float = 0.25
    shininess: float = 30.0
    gain: float = 1.0
    noise_sigma: float = 1.5
    shot_noise: float = 0.0
    blur_sigma: float = 0.6
    background: float = 0.5

    def __post_init__(self):
        d = np.asarray(self.direction, dtype=np.float64)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-9:
            raise InputError(f"lighting: direction must be a non-zero 3-vector, got {self.direction!r}")
        for name in ("intensity", "ambient", "specular", "shininess", "gain", "noise_sigma", "shot_noise",
                     "blur_sigma", "background"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise InputError(f"lighting: {name} must be a finite number >= 0, got {v!r}")
        object.__setattr__(self, "direction", tuple(float(x) for x in d / np.linalg.norm(d)))

    @property
    def direction_cam(self) -> np.ndarray:
        """(3,) unit vector towards the light in the left camera frame."""
        return np.array(self.direction)

    def shading(self, R_cami_cam: np.ndarray) -> _r.Shading:
        """The light as seen in camera i's frame (R_cami_cam rotates left-camera vectors)."""
        return _r.Shading(R_cami_cam @ self.direction_cam, self.intensity, self.ambient, self.specular,
                          self.shininess)


def _conditions() -> dict[str, Lighting]:
    L = Lighting
    return {
        # very dim, low gain, noisy: markers only ~40 grey levels above black
        "dim_noisy": L(direction=(0.2, -0.5, -0.85), intensity=0.6, ambient=0.08, specular=0.1, gain=0.32,
                       noise_sigma=5.0, shot_noise=0.3, blur_sigma=0.7, background=0.45),
        "dim": L(direction=(0.1, -0.4, -0.9), intensity=0.65, ambient=0.12, specular=0.15, gain=0.5,
                 noise_sigma=3.0, blur_sigma=0.65, background=0.45),
        # far ceiling light, gain up: the discs stand only 2x / 1.5x the noise above the
        # background on average (some markers less), the limbs hardly at all
        "dim_contrast2": L(direction=(0.15, -0.7, -0.7), intensity=0.5, ambient=0.1, specular=0.05, gain=0.45,
                           noise_sigma=5.0, shot_noise=0.3, blur_sigma=0.8, background=0.53),
        "dim_contrast1.5": L(direction=(0.15, -0.7, -0.7), intensity=0.5, ambient=0.1, specular=0.05, gain=0.45,
                             noise_sigma=5.0, shot_noise=0.3, blur_sigma=0.8, background=0.57),
        "office": L(),
        # light from the cameras' side: evenly lit discs, dark rim all round
        "frontal": L(direction=(0.0, 0.0, -1.0), intensity=0.8, ambient=0.2, specular=0.35, shininess=40.0,
                     noise_sigma=1.5, blur_sigma=0.6),
        # a lamp beside the cameras and a bright background: the limb, lit at a grazing
        # angle, is darker than the background: a dark ring around a bright disc
        "frontal_bright_background": L(direction=(0.0, 0.0, -1.0), intensity=0.75, ambient=0.08, specular=0.3,
                                       shininess=40.0, noise_sigma=1.5, blur_sigma=0.6, background=1.0),
        # ceiling light straight above: lower halves dark
        "overhead": L(direction=(0.0, -1.0, -0.05), intensity=0.9, ambient=0.18, specular=0.3, shininess=30.0,
                      noise_sigma=2.0, blur_sigma=0.6),
        # a lamp above and to the right, inclined 45 deg
        "inclined": L(direction=(0.55, -0.55, -0.63), intensity=0.85, ambient=0.2, specular=0.35, shininess=35.0,
                      noise_sigma=1.8, blur_sigma=0.7),
        # window on the left: right limbs dark
        "side_left": L(direction=(-0.95, -0.1, -0.3), intensity=0.9, ambient=0.12, specular=0.3, shininess=30.0,
                       noise_sigma=2.0, blur_sigma=0.6),
        # bright side light from the right, strong highlights, dark left limbs
        "bright_side": L(direction=(0.9, -0.25, -0.35), intensity=1.1, ambient=0.1, specular=0.8, shininess=50.0,
                         gain=1.15, noise_sigma=2.0, blur_sigma=0.6, background=0.6),
        # bright, glossy: strong, small highlights, some saturation
        "bright_specular": L(direction=(-0.3, -0.45, -0.84), intensity=1.0, ambient=0.25, specular=1.0,
                             shininess=80.0, gain=1.25, noise_sigma=2.0, blur_sigma=0.55, background=0.6),
        # light behind the spheres as seen from the left camera: a lit crescent, a strong dark limb
        "backlit": L(direction=(0.35, -0.35, 0.87), intensity=1.0, ambient=0.22, specular=0.4, shininess=30.0,
                     gain=1.1, noise_sigma=2.0, blur_sigma=0.6, background=0.55),
    }


#: name -> Lighting, thirteen conditions from very dim and noisy to bright and back-lit.
LIGHTING_CONDITIONS: dict[str, Lighting] = _conditions()
DEFAULT_LIGHTING = "office"


# -------------------------------------------------------------------------- scenes


@dataclass(frozen=True)
class Distractor:
    """A stray bright reflection: a soft-edged bright disc drawn on the background of one image.

    camera : 0 left, 1 right; center_px : (2,) [px]; radius_px [px];
    brightness : radiance (1.0 = a white surface lit head-on); softness_px : edge width [px]
    """

    camera: int
    center_px: tuple[float, float]
    radius_px: float
    brightness: float = 1.2
    softness_px: float = 1.0


@dataclass(frozen=True)
class Occluder:
    """A flat matt patch in front of the tool hiding ``fraction`` (0..1) of marker
    ``marker_id``'s disc in image ``camera`` (0 left, 1 right).

    The patch is a square in the image (side 3.2 disc radii around the disc) cut by one
    straight edge; the edge is perpendicular to ``angle_deg`` (image direction from the
    disc towards the patch: 0 = from +u (right), 90 = from +v (below)) and placed so the
    patch covers exactly ``fraction`` of the disc's area (the exact projected outline,
    not a circle). It also hides whatever else lies behind it. ``albedo`` : its
    reflectance, lit by the scene's light with its normal towards the camera.
    """

    camera: int
    marker_id: int
    fraction: float
    angle_deg: float = 0.0
    albedo: float = 0.3


@dataclass(frozen=True, eq=False)
class Scene:
    """What one stereo pair shows.

    T_cam_tool : (4, 4) tool pose in the left camera frame [m]
    tool : the tool's geometry (None = ``load_tool()``, the default tool)
    background_seed : texture seed (None = plain grey background)
    body : render the tool's body (shaft, hub, rods) as well as its spheres
    thumb : the operator's thumb covers the tool's switch sphere (if it has one)
    """

    T_cam_tool: np.ndarray
    tool: Tool | None = None
    lighting: Lighting = field(default_factory=lambda: LIGHTING_CONDITIONS[DEFAULT_LIGHTING])
    distractors: tuple[Distractor, ...] = ()
    occluders: tuple[Occluder, ...] = ()
    background_seed: int | None = 0
    body: bool = True
    thumb: bool = False

    def __post_init__(self):
        T = np.asarray(self.T_cam_tool, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(f"scene: T_cam_tool must be a finite 4x4 pose, got shape {T.shape}")
        object.__setattr__(self, "T_cam_tool", T)
        object.__setattr__(self, "distractors", tuple(self.distractors))
        object.__setattr__(self, "occluders", tuple(self.occluders))
        if self.tool is None:
            object.__setattr__(self, "tool", _default_tool())
        ids = set(self.tool.ids)
        for o in self.occluders:
            if o.camera not in (0, 1):
                raise InputError(f"scene: occluder camera must be 0 (left) or 1 (right), got {o.camera}")
            if o.marker_id not in ids:
                raise InputError(f"scene: occluder hides marker {o.marker_id}, the tool has {sorted(ids)}")
            if not 0.0 <= o.fraction <= 1.0:
                raise InputError(f"scene: occluder fraction must be in 0..1, got {o.fraction}")
        for d in self.distractors:
            if d.camera not in (0, 1):
                raise InputError(f"scene: distractor camera must be 0 (left) or 1 (right), got {d.camera}")
            if not (d.radius_px > 0 and d.softness_px > 0 and d.brightness >= 0):
                raise InputError(f"scene: distractor at {d.center_px} needs radius_px > 0, softness_px > 0 and "
                                 f"brightness >= 0, got {d.radius_px}, {d.softness_px}, {d.brightness}")


# --------------------------------------------------------------------- tool geometry


def _default_tool() -> Tool:
    """``load_tool()`` (the user's calib/tool.yaml, else the shipped one), parsed once per file version."""
    path = default_file("calib", "tool.yaml")
    return _load_tool_cached(str(path), path.stat().st_mtime_ns)


@lru_cache(maxsize=4)
def _load_tool_cached(path: str, mtime_ns: int) -> Tool:
    return load_tool(path)


MARKER_ALBEDO = 0.85
BODY_ALBEDO = 0.12
SHAFT_RADIUS_M = 0.004
HUB_RADIUS_M = 0.006
ROD_RADIUS_M = 0.0015
_BODY_LABEL = 100      # hub 100, shaft 101, tip ball 102, rods 110 + k
_OCCLUDER_LABEL = 200
SWITCH_LABEL = 90      # the switch sphere; its rod 91, the thumb 92 (tip) and 93
SKIN_ALBEDO = 0.35
THUMB_RADIUS_M = 0.009


def _marker_label(k: int) -> int:
    return k + 1


def tool_primitives(tool: Tool, T_c_tool: np.ndarray, body: bool = True, thumb: bool = False) -> list:
    """Ray-castable primitives of the tool in a camera frame c: the marker spheres first
    (label k + 1 for marker index k), then, with ``body``, the hub (a ball at the imaginary
    sphere's centre), the shaft (tip -> hub, with a ball at the tip) and the rods (hub ->
    each marker). A tool with a switch sphere: that sphere (marker white) and its rod from
    the hub, and with ``thumb`` the operator's thumb over it (:func:`thumb_primitives`)."""
    R, p = T_c_tool[:3, :3], T_c_tool[:3, 3]
    prims: list = []
    for k, m in enumerate(tool.markers):
        prims.append(_r.Sphere(R @ m.center_m + p, float(m.radius_m), _marker_label(k), MARKER_ALBEDO, 1.0))
    if tool.switch is not None:
        prims.append(_r.Sphere(R @ tool.switch.center_m + p, float(tool.switch.radius_m), SWITCH_LABEL,
                               MARKER_ALBEDO, 1.0))
        if thumb:
            prims += thumb_primitives(tool, T_c_tool)
    if not body:
        return prims
    if tool.switch is not None:
        hub_c = R @ tool.sphere()[0] + p
        rod = R @ tool.switch.center_m + p - hub_c
        Lr = float(np.linalg.norm(rod))
        prims.append(_r.Cylinder(hub_c, rod / Lr, Lr, ROD_RADIUS_M, SWITCH_LABEL + 1, BODY_ALBEDO))
    hub_tool, _ = tool.sphere()
    hub = R @ hub_tool + p
    prims.append(_r.Sphere(hub, HUB_RADIUS_M, _BODY_LABEL, BODY_ALBEDO, 0.2))
    prims.append(_r.Sphere(p.copy(), SHAFT_RADIUS_M, _BODY_LABEL + 2, BODY_ALBEDO, 0.2))
    shaft = hub - p
    L = float(np.linalg.norm(shaft))
    prims.append(_r.Cylinder(p.copy(), shaft / L, L, SHAFT_RADIUS_M, _BODY_LABEL + 1, BODY_ALBEDO))
    for k, m in enumerate(tool.markers):
        c = R @ m.center_m + p
        rod = c - hub
        Lr = float(np.linalg.norm(rod))
        prims.append(_r.Cylinder(hub, rod / Lr, Lr, ROD_RADIUS_M, _BODY_LABEL + 10 + k, BODY_ALBEDO))
    return prims


def thumb_primitives(tool: Tool, T_c_tool: np.ndarray) -> list:
    """The operator's thumb pressed on the switch sphere, in a camera frame c: a round tip
    (radius THUMB_RADIUS_M, skin) that encloses the sphere, pushed 2 mm out from the hub,
    and the thumb's first joint running from it along the shaft towards the tip."""
    R, p = T_c_tool[:3, :3], T_c_tool[:3, 3]
    c_tool = tool.switch.center_m
    out = c_tool - tool.sphere()[0]
    out = out / np.linalg.norm(out)
    tip_tool = c_tool + 2e-3 * out
    along = np.array([0.0, 0.0, 1.0]) - 0.5 * out          # towards the work, leaning off the shaft
    along /= np.linalg.norm(along)
    tip = R @ tip_tool + p
    return [_r.Sphere(tip, THUMB_RADIUS_M, SWITCH_LABEL + 2, SKIN_ALBEDO, 0.3),
            _r.Cylinder(tip, R @ along, 0.035, THUMB_RADIUS_M, SWITCH_LABEL + 3, SKIN_ALBEDO, 0.3)]


def _circle_points(center: np.ndarray, normal: np.ndarray, radius: float, n: int) -> np.ndarray:
    """(n, 3) points on a circle in 3-D."""
    a = np.cross(normal, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(normal, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    th = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return center + radius * (np.cos(th)[:, None] * a + np.sin(th)[:, None] * b)


def sphere_outline(camera: Camera, center_c: np.ndarray, radius: float, n: int = 256) -> np.ndarray:
    """(n, 2) exact outline [px] of a sphere (centre (3,) in the camera frame [m]) in the
    image: the forward projection (distortion applied) of the circle where the cone of
    rays from the camera centre touches the sphere. Counter-clockwise in the image
    (u right, v down) is not guaranteed; use the absolute area."""
    L2 = float(center_c @ center_c)
    if L2 <= radius ** 2 or center_c[2] <= 0:
        raise InputError("sphere_outline: the sphere contains or is behind the camera centre")
    c_touch = center_c * (1.0 - radius ** 2 / L2)
    rho = radius * np.sqrt(L2 - radius ** 2) / np.sqrt(L2)
    return camera.project(_circle_points(c_touch, center_c / np.sqrt(L2), rho, n))


def polygon_area_centroid(poly: np.ndarray) -> tuple[float, np.ndarray]:
    """(|area|, centroid (2,)) of a simple polygon (n, 2) (shoelace formula)."""
    x, y = poly[:, 0], poly[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    a = cross.sum() / 2.0
    cx = ((x + xn) * cross).sum() / (6.0 * a)
    cy = ((y + yn) * cross).sum() / (6.0 * a)
    return abs(a), np.array([cx, cy])


def _clip_halfplane(poly: np.ndarray, n: np.ndarray, s: float) -> np.ndarray:
    """Part of polygon (k, 2) with (p . n) >= s (Sutherland-Hodgman, one edge)."""
    d = poly @ n - s
    out = []
    k = len(poly)
    for i in range(k):
        j = (i + 1) % k
        if d[i] >= 0:
            out.append(poly[i])
        if (d[i] >= 0) != (d[j] >= 0):
            t = d[i] / (d[i] - d[j])
            out.append(poly[i] + t * (poly[j] - poly[i]))
    return np.array(out) if out else np.zeros((0, 2))


def _outline_bbox(points: np.ndarray) -> tuple[float, float, float, float]:
    return float(points[:, 0].min()), float(points[:, 1].min()), float(points[:, 0].max()), float(points[:, 1].max())


def _primitive_bbox(camera: Camera, prim) -> tuple[float, float, float, float] | None:
    """Float pixel box around a primitive's image (generous: polygons are inscribed)."""
    if isinstance(prim, _r.Sphere):
        if prim.center[2] <= prim.radius:
            return None
        pts = sphere_outline(camera, prim.center, prim.radius * 1.03, 32)
    else:
        ends = [prim.start, prim.start + prim.length * prim.axis]
        if min(e[2] for e in ends) <= prim.radius:
            return None
        pts = camera.project(np.vstack([_circle_points(e, prim.axis, prim.radius * 1.1, 16) for e in ends]))
    return _outline_bbox(pts)


def _union(boxes):
    boxes = [b for b in boxes if b is not None]
    if not boxes:
        return None
    b = np.array(boxes)
    return float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].max())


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


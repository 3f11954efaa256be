"""What one stereo pair of the synthetic rig shows: the tool's pose, lighting, stray
reflections and occluders (:class:`Scene`), and the tool as ray-castable primitives in a
camera's frame (:func:`tool_primitives`: marker spheres, body, switch sphere, thumb)."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ..errors import InputError
from ..resources import default_file
from ..tool import Tool, load_tool
from . import render as _r
from .lighting import DEFAULT_LIGHTING, LIGHTING_CONDITIONS, Lighting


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

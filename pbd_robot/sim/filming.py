"""How the synthetic rig films a moving tool like two real webcams: free-running (a phase
between the cameras that drifts), clocks that disagree (an offset between their stamps),
an exposure time (motion blur) and a rolling shutter (row by row).

:class:`Filming` holds those settings; :func:`frame_times` gives every frame's true and
stamped times; :func:`render_view_moving` renders one camera's frame of a moving tool:
the scene's radiance rendered at sub-times close enough that the tool moves at most
``max_step_px`` between them, and every row integrated over its own exposure window
``[t + v * line_delay_s - exposure_s / 2, t + v * line_delay_s + exposure_s / 2]`` (a
frame's time is its first row's, mid-exposure), then the sensor once.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from ..errors import InputError
from ..geometry import transform_points
from . import render as _r
from .stereo_rig import Scene, T_cami_cam, _base_image, _view, render_view


@dataclass(frozen=True)
class Filming:
    """Camera timing of the synthetic rig.

    phase_s : the right camera exposes this long after the left one [s] (free-running
        cameras: anything within half a frame period)
    drift : the phase grows by this many seconds per second (the cameras' clocks run at
        slightly different rates), wrapped into +-half a frame period (a frame slips)
    time_offset_s : the right camera stamps its frames this much later than the left
        one for the same exposure instant [s] (what ``calibrate time-offset`` finds)
    exposure_s : exposure time [s] (0: an instant)
    line_delay_s : rolling shutter: row v is exposed v * line_delay_s after row 0 [s]
    max_step_px : sub-renders are taken where the tool moves at most this far [px]
    """

    phase_s: float = 0.0
    drift: float = 0.0
    time_offset_s: float = 0.0
    exposure_s: float = 0.0
    line_delay_s: float = 0.0
    max_step_px: float = 0.4

    def __post_init__(self):
        for name in ("phase_s", "drift", "time_offset_s", "exposure_s", "line_delay_s"):
            if not np.isfinite(getattr(self, name)):
                raise InputError(f"filming: {name} must be finite, got {getattr(self, name)}")
        if not 0 <= self.exposure_s <= 0.1:
            raise InputError(f"filming: exposure must be in 0..100 ms, got {self.exposure_s * 1e3:g} ms")
        if not 0 <= self.line_delay_s < 1e-3:
            raise InputError(f"filming: line delay must be in [0, 1 ms) per row, got {self.line_delay_s} s")
        if not self.max_step_px > 0:
            raise InputError(f"filming: max_step_px must be positive, got {self.max_step_px}")

    @property
    def still(self) -> bool:
        """Both cameras expose at the same instant, instantly, all rows at once."""
        return self.phase_s == 0 and self.drift == 0 and self.exposure_s == 0 and self.line_delay_s == 0


#: Two free-running 30 fps webcams as the demo films them: the right one 11 ms behind,
#: drifting 0.2 ms per second, 8 ms exposure, global shutter, clocks in agreement.
WEBCAMS = Filming(phase_s=0.011, drift=2e-4, exposure_s=0.008, max_step_px=0.6)


def frame_times(n: int, fps: float, filming: Filming) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(true left times (n,), true right times (n,), right stamps (n,)) [s] of ``n`` pairs
    at ``fps``: the left camera's clock is the true one; the right frame paired with left
    frame k is the one exposed nearest to it."""
    if not fps > 0:
        raise InputError(f"filming: fps must be positive, got {fps}")
    period = 1.0 / fps
    t_left = np.arange(n) / fps
    phase = filming.phase_s + filming.drift * t_left
    phase = (phase + period / 2) % period - period / 2          # the nearest right frame
    t_right = t_left + phase
    return t_left, t_right, t_right + filming.time_offset_s


def _image_rows(rig, index: int, T_cam_tool: np.ndarray, tool) -> tuple[float, float, float]:
    """(top row, bottom row, image speed scale) of the tool's markers in camera ``index``."""
    P = transform_points(T_cami_cam(rig, index) @ T_cam_tool, tool.P_tool)
    uv = rig.camera(index).project(P)
    r = rig.camera(index).f_px * tool.radii_m.max() / max(float(P[:, 2].min()), 1e-3)
    return float(uv[:, 1].min() - r), float(uv[:, 1].max() + r), r


def _image_motion_px(rig, index: int, T: np.ndarray, tool) -> float:
    """Largest image displacement [px] of any marker centre between consecutive poses T (n, 4, 4)."""
    uv = np.array([rig.camera(index).project(transform_points(T_cami_cam(rig, index) @ Tk, tool.P_tool))
                   for Tk in T])
    return float(np.max(np.linalg.norm(np.diff(uv, axis=0), axis=2))) if len(T) > 1 else 0.0


def render_view_moving(rig, scene: Scene, index: int, rng: np.random.Generator,
                       T_cam_tool_at: Callable[[np.ndarray], np.ndarray], t_s: float, filming: Filming,
                       supersample: int = _r.SUPERSAMPLE, max_renders: int = 96) -> np.ndarray:
    """One (H, W) uint8 frame of camera ``index`` exposed at true time ``t_s`` (its first
    row, mid-exposure) of a tool moving as ``T_cam_tool_at(times (n,)) -> (n, 4, 4)``;
    everything else as in ``scene`` (see the module docstring)."""
    camera = rig.camera(index)
    e, ld = filming.exposure_s, filming.line_delay_s
    tool = scene.tool
    # the time span the tool's rows are exposed over
    T_mid = T_cam_tool_at(np.array([t_s + 0.5 * ld * camera.height]))[0]
    top, bottom, _ = _image_rows(rig, index, T_mid, tool)
    margin = 0.1 * camera.height * (ld > 0)
    v0 = float(np.clip(top - margin, 0, camera.height - 1))
    v1 = float(np.clip(bottom + margin, 0, camera.height - 1))
    ta, tb = t_s + ld * v0 - e / 2, t_s + ld * v1 + e / 2
    if tb - ta < 1e-9:
        return render_view(rig, replace(scene, T_cam_tool=T_cam_tool_at(np.array([t_s]))[0]), index, rng, supersample)
    probe = np.linspace(ta, tb, 9)
    motion_px = _image_motion_px(rig, index, T_cam_tool_at(probe), tool) * 8      # over the span, roughly
    n = int(np.clip(np.ceil(motion_px / filming.max_step_px) + 1, 2, max_renders))
    times = np.linspace(ta, tb, n)
    poses = T_cam_tool_at(times)
    views = [_view(rig, replace(scene, T_cam_tool=T), index) for T in poses]
    boxes = [v.bbox() for v in views]
    boxes = [b for b in boxes if b is not None]
    base = _base_image(camera, index, scene.background_seed, scene.lighting, scene.distractors)
    if not boxes:
        return _r.sensor(base, rng, scene.lighting.gain, scene.lighting.noise_sigma, scene.lighting.blur_sigma,
                         scene.lighting.shot_noise)
    b = np.array(boxes)
    box = _r.clip_box((b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max()), camera.width, camera.height)
    if box is None:
        return _r.sensor(base, rng, scene.lighting.gain, scene.lighting.noise_sigma, scene.lighting.blur_sigma,
                         scene.lighting.shot_noise)
    u0, v0i, u1, v1i = box
    # weights: each row's exposure window, averaged over the piecewise-linear sub-renders
    rows = np.arange(v0i, v1i, dtype=np.float64)
    m = 16
    frac = (np.arange(m) + 0.5) / m - 0.5
    s = t_s + ld * rows[:, None] + e * frac[None]                       # (rows, m) instants
    pos = np.clip((s - ta) / (tb - ta) * (n - 1), 0, n - 1)
    j0 = np.minimum(np.floor(pos).astype(int), n - 2)
    w1 = pos - j0
    W = np.zeros((len(rows), n))
    np.add.at(W, (np.repeat(np.arange(len(rows)), m), j0.ravel()), (1 - w1).ravel() / m)
    np.add.at(W, (np.repeat(np.arange(len(rows)), m), j0.ravel() + 1), w1.ravel() / m)
    xy_map = _r.ray_map(camera)
    scratch = base.copy()
    acc = np.zeros((v1i - v0i, u1 - u0), np.float64)
    for j, view in enumerate(views):
        if not W[:, j].any():
            continue
        scratch[v0i:v1i, u0:u1] = base[v0i:v1i, u0:u1]
        vb = view.bbox()
        if vb is not None:
            sub = _r.clip_box(vb, camera.width, camera.height)
            if sub is not None:
                _r.render_region(scratch, xy_map, sub, view.evaluate, supersample)
        acc += W[:, j][:, None] * scratch[v0i:v1i, u0:u1]
    image = base.copy()
    image[v0i:v1i, u0:u1] = acc
    L = scene.lighting
    return _r.sensor(image, rng, L.gain, L.noise_sigma, L.blur_sigma, L.shot_noise)


# ------------------------------------------------------------------ a moving tool

@dataclass(frozen=True)
class Sweep:
    """The tool swept through the working volume at a constant tip speed: a closed
    figure-of-eight (``size_m``: half-extents across, high and deep of the working
    volume's axes [m]) with the tool facing the cameras and rocking by up to
    ``tilt_deg`` about two axes; ``T_cam_tool(t)`` is exact at any time [s]."""

    speed_m_s: float = 0.2
    size_m: tuple[float, float, float] = (0.16, 0.08, 0.08)
    tilt_deg: float = 15.0

    def __post_init__(self):
        if not self.speed_m_s >= 0:
            raise InputError(f"sweep: speed must be >= 0, got {self.speed_m_s}")

    def _curve(self, s: np.ndarray) -> np.ndarray:
        from .stereo_rig import WORK_AXES_CAM, WORK_CENTER_CAM
        a, b, c = self.size_m
        local = np.column_stack([a * np.sin(s), b * np.sin(2 * s), c * np.cos(s)])
        return WORK_CENTER_CAM + local @ WORK_AXES_CAM.T

    def _phase(self, t: np.ndarray) -> np.ndarray:
        """Curve parameter s at times t: arc length = speed * t."""
        grid = np.linspace(0, 2 * np.pi, 4001)
        P = self._curve(grid)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
        length = arc[-1]
        d = self.speed_m_s * np.asarray(t, dtype=np.float64)
        loops = np.floor(d / length)
        return 2 * np.pi * loops + np.interp(d - loops * length, arc, grid)

    def T_cam_tool(self, t) -> np.ndarray:
        """(n, 4, 4) the tool in the left camera frame at times t (n,) [s] [m]."""
        from scipy.spatial.transform import Rotation
        from ..geometry import look_at
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        s = self._phase(t)
        tips = self._curve(s)
        out = np.repeat(np.eye(4)[None], len(t), axis=0)
        mid = np.array([0.2, 0.0, 0.0])              # about midway between the cameras
        tilt = np.deg2rad(self.tilt_deg)
        rock = Rotation.from_rotvec(np.column_stack([tilt * np.sin(s + 0.7), tilt * np.sin(2 * s), 0.3 * np.sin(s)]))
        for k, p in enumerate(tips):
            R = look_at(mid, p, np.array([0.0, -1.0, 0.0]))     # tool z from the cameras towards the tip
            out[k, :3, :3] = R @ rock[k].as_matrix()
            out[k, :3, 3] = p
        return out

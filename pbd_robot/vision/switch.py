"""The switch sphere: process on / off from the operator's thumb.

A tool may carry a small extra sphere (``switch`` in the tool file, :class:`~pbd_robot.tool.Switch`)
that the pose never uses. The thumb of the hand holding the tool covers it (process on) and
lifts off it (process off). Given the tool's pose in a frame pair, :class:`SwitchDetector`
looks at the place the pose puts the sphere in each image and says whether it is visible
there, with what confidence:

- per camera, the mean grey level of the core of the sphere's disc where the pose puts it
  (moved by how far that camera's measured markers lie from where the pose puts them:
  the right camera sees the tool a few milliseconds off the left) over the median of the
  same mean on the tool's markers in that image is the camera's *score*: the same white
  material under the same light, so about 1 when the sphere shows whatever the lighting,
  and the thumb's brightness over the sphere's (0.3-0.65 for skin in the synthetic cell's
  13 lighting conditions) when the thumb covers it; a thumb or glove darker than the
  sphere is what the rule assumes;
- a camera gives no reading when the sphere is outside its image or its disc comes within
  ``clearance_px`` of a marker's disc (a marker in front of it, or light spilling over);
- the sphere is **visible** when both cameras score >= ``visible_above``, **covered** when
  both score <= ``hidden_below``, and undecided otherwise (one camera blocked by something
  else, a thumb half on). ``visibility`` is the lower of the two scores, clipped to 0..1.

:class:`SwitchEvents` debounces the readings into events: the state starts uncovered
(process off); it changes when ``debounce_frames`` readings of the other state come
without a reading of the current one in between (undecided frames and frames without a
pose neither count nor reset). The event is dated midway between the last frame that read
the old state and the first that read the new one (so its time is within half a frame
interval of the thumb's move when every frame reads clearly); covering records the first
event name (``process_on``), uncovering the second (``process_off``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry import transform_points


@dataclass(frozen=True)
class SwitchConfig:
    """visible_above, hidden_below : score thresholds (both cameras) for visible / covered
    debounce_frames : readings of a new state in a row before it counts
    clearance_px : a camera whose view of the switch comes closer than this to a marker's
        disc gives no reading [px]
    core : the share of a disc's radius whose pixels are averaged
    """
    visible_above: float = 0.82
    hidden_below: float = 0.72
    debounce_frames: int = 3
    clearance_px: float = 2.0
    core: float = 0.6

    def __post_init__(self):
        if not 0.0 <= self.hidden_below < self.visible_above <= 1.5:
            raise InputError(f"switch: need 0 <= hidden_below < visible_above, got {self.hidden_below}, "
                             f"{self.visible_above}")
        if int(self.debounce_frames) != self.debounce_frames or self.debounce_frames < 1:
            raise InputError(f"switch: debounce_frames must be a positive number of frames, got {self.debounce_frames}")


@dataclass(frozen=True)
class SwitchReading:
    """One frame pair's reading of the switch sphere.

    visible : True (both cameras see it), False (both see it covered), None (undecided)
    visibility : the lower camera score clipped to 0..1 (how surely it shows)
    scores : per camera (left, right) its score, None where that camera gives no reading
    """
    visible: bool | None
    visibility: float
    scores: tuple[float | None, float | None]


class SwitchDetector:
    """Is the tool's switch sphere visible in a frame pair, at the place the pose predicts?
    ``rig`` : the calibrated StereoRig; ``tool`` : a Tool with a ``switch``."""

    def __init__(self, rig, tool, config: SwitchConfig = SwitchConfig()):
        if tool.switch is None:
            raise InputError(f"the tool {tool.name!r} has no switch sphere (add 'switch: {{radius_m, center_m}}' "
                             "to the tool file)")
        self.rig, self.tool, self.config = rig, tool, config
        self._T_cams_cam = [np.eye(4), rig.T_cam2_cam]
        self._P = np.vstack([tool.P_tool, tool.switch.center_m[None]])       # markers, then the switch
        self._radii = np.append(tool.radii_m, tool.switch.radius_m)

    def read(self, left: np.ndarray, right: np.ndarray, T_cam_tool: np.ndarray, details=None) -> SwitchReading:
        """The reading at pose ``T_cam_tool`` (4, 4) [m] of the tool in grey images ``left``,
        ``right``. ``details`` : the tracker's ``last_details`` for this pair (its measured
        marker outlines place the markers and the switch in each image; optional: else
        where the pose puts them)."""
        fits = getattr(details, "fits", None) or {}
        scores = [self._score(c, image, T_cam_tool, fits) for c, image in enumerate((left, right))]
        cfg = self.config
        if any(s is None for s in scores):
            return SwitchReading(None, 0.0, tuple(scores))
        low, high = min(scores), max(scores)
        visible = True if low >= cfg.visible_above else (False if high <= cfg.hidden_below else None)
        return SwitchReading(visible, float(np.clip(low, 0.0, 1.0)), tuple(scores))

    def _score(self, c: int, image, T_cam_tool, fits) -> float | None:
        cam = self.rig.camera(c)
        P = transform_points(self._T_cams_cam[c] @ T_cam_tool, self._P)
        if np.any(P[:, 2] <= 0):
            return None
        uv = cam.project(P)
        r = cam.f_px * self._radii / np.linalg.norm(P, axis=1)
        K = len(self.tool.markers)
        # the markers as the tracker measured them in this image (else where the pose puts them)
        measured = {k: (np.asarray(f.circle.uv, float), float(f.circle.radius_px))
                    for (cc, k), f in fits.items() if cc == c and f.circle is not None}
        if not measured:
            measured = {k: (uv[k], r[k]) for k in range(K)}
        shift = np.median([m[0] - uv[k] for k, m in measured.items()], axis=0)
        uv_s = uv[K] + shift
        h, w = image.shape
        if not (r[K] + 1 <= uv_s[0] < w - r[K] - 1 and r[K] + 1 <= uv_s[1] < h - r[K] - 1):
            return None
        gaps = np.linalg.norm(uv[:K] + shift - uv_s, axis=1) - r[:K] - r[K]
        if gaps.min() < self.config.clearance_px:
            return None
        refs = [_disc_mean(image, m[0], self.config.core * m[1]) for m in measured.values()]
        refs = [x for x in refs if x is not None]
        if len(refs) < 2:
            return None
        reference = float(np.median(refs))
        value = _disc_mean(image, uv_s, self.config.core * r[K])
        if value is None or reference <= 1.0:
            return None
        return value / reference


def _disc_mean(image: np.ndarray, uv: np.ndarray, radius_px: float) -> float | None:
    """Mean grey level of the pixels whose centres lie within ``radius_px`` of ``uv`` (None
    when the disc leaves the image or holds fewer than 4 pixels)."""
    h, w = image.shape
    rr = max(radius_px, 1.0)
    u0, u1 = int(np.floor(uv[0] - rr)), int(np.ceil(uv[0] + rr)) + 1
    v0, v1 = int(np.floor(uv[1] - rr)), int(np.ceil(uv[1] + rr)) + 1
    if u0 < 0 or v0 < 0 or u1 > w or v1 > h:
        return None
    vv, uu = np.mgrid[v0:v1, u0:u1]
    inside = (uu - uv[0]) ** 2 + (vv - uv[1]) ** 2 <= rr ** 2
    if inside.sum() < 4:
        return None
    return float(image[v0:v1, u0:u1][inside].mean())


class SwitchEvents:
    """Debounced switch readings -> process events (see the module docstring).

    names : (event when covered, event when uncovered), e.g. ("process_on", "process_off")
    """

    def __init__(self, names: tuple[str, str] = ("process_on", "process_off"), debounce_frames: int = 3):
        if len(names) != 2 or not all(isinstance(n, str) and n.isidentifier() for n in names):
            raise InputError(f"switch events must be two names (covered, uncovered), got {names!r}")
        self.names = tuple(names)
        self.debounce = int(debounce_frames)
        self.covered = False
        self._run: list[float] = []           # times of the readings of the other state so far
        self._last_same: float | None = None  # the last frame that read the current state

    def update(self, t_s: float, visible: bool | None) -> tuple[float, str] | None:
        """Feed one frame's reading (None: undecided or no pose); the event (t [s], name) it
        confirms, if any."""
        if visible is None:
            return None
        covered = not visible
        if covered == self.covered:
            self._run.clear()
            self._last_same = t_s
            return None
        self._run.append(t_s)
        if len(self._run) < self.debounce:
            return None
        t_event = self._run[0] if self._last_same is None else 0.5 * (self._last_same + self._run[0])
        self.covered = covered
        self._last_same = self._run[-1]
        self._run.clear()
        return t_event, self.names[0] if covered else self.names[1]


class SwitchWatch:
    """The switch as a source of teach events: :class:`SwitchDetector` + :class:`SwitchEvents`."""

    def __init__(self, rig, tool, names: tuple[str, str] = ("process_on", "process_off"),
                 config: SwitchConfig = SwitchConfig()):
        self.detector = SwitchDetector(rig, tool, config)
        self.events = SwitchEvents(names, config.debounce_frames)
        self.last: SwitchReading | None = None

    def update(self, t_s: float, left=None, right=None, T_cam_tool=None, details=None) -> tuple[float, str] | None:
        """One frame pair at time ``t_s`` [s] with the tool at ``T_cam_tool`` (None: no pose);
        the event it confirms, if any."""
        if T_cam_tool is None:
            self.last = None
            return self.events.update(t_s, None)
        self.last = self.detector.read(left, right, T_cam_tool, details)
        return self.events.update(t_s, self.last.visible)

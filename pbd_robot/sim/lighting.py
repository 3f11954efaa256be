"""The synthetic rig's lighting conditions: light, the surfaces' response and the sensor
(gain, noise, blur) of each, from very dim and noisy to bright and back-lit."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from . import render as _r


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

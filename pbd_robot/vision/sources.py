"""Where frame pairs come from while teaching: the :class:`StereoSource` protocol, the
:class:`FramePair` every source delivers, and what all sources share. The sources, equals
behind this one interface:

- :class:`~pbd_robot.vision.camera_source.CameraSource` (``vision/camera_source.py``) — two
  live ``cv2.VideoCapture`` devices (indices or URLs), each read by its own thread, frames
  timed by the driver's timestamp (else on arrival); each left frame is paired with the
  nearest right frame, and frames that find none within ``pair_tolerance_s`` are dropped
  and counted.
- :class:`~pbd_robot.vision.file_sources.VideoSource` (``vision/file_sources.py``) — two
  video files, frames timed by each container, paired by time.
- :class:`~pbd_robot.vision.file_sources.ImageFolderSource` (``vision/file_sources.py``) —
  two image folders (glob patterns), frames timed by nanosecond file names, a
  ``times.csv`` or their order, paired by time.
- :class:`pbd_robot.sim.source.SimSource` (with the simulator, which builds on this
  module) — the synthetic rig filming a scripted operator, rendered ahead in worker
  processes; it knows the true tool pose of every frame.

A source is a context manager (opening starts the cameras, leaving always releases
them). :meth:`StereoSource.read` returns the next :class:`FramePair` or ``None`` at the
end of a finite source; a camera that stops delivering raises :class:`SourceFault`
naming the camera, so the caller can keep what it recorded so far.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from ..errors import InputError

SIDES = ("left", "right")


class SourceFault(InputError):
    """A camera stopped delivering frames (or delivered something unusable) mid-stream."""


@dataclass(frozen=True, eq=False)
class FramePair:
    """One stereo pair: a left frame and the right frame nearest to it in time.

    index : 0-based number of the pair delivered by the source
    t_s : the left frame's time on the left camera's clock [s] (the time of the pose
        tracked from this pair)
    left, right : (H, W) uint8 grey images
    t_right_s : the right frame's time on the right camera's clock [s] (None: the same as
        t_s); the two clocks may differ by a constant offset (see
        :mod:`pbd_robot.vision.timing`)
    truth : for the synthetic rig, the true T_cam_tool (4, 4) at t_s [m] (None: out of
        view or unknown)
    """

    index: int
    t_s: float
    left: np.ndarray
    right: np.ndarray
    t_right_s: float | None = None
    truth: np.ndarray | None = None

    def __post_init__(self):
        if self.t_right_s is None:
            object.__setattr__(self, "t_right_s", float(self.t_s))

    @property
    def skew_s(self) -> float:
        """t_right_s - t_s [s]: how much later the right frame was stamped."""
        return float(self.t_right_s - self.t_s)

    @property
    def sizes(self) -> tuple[tuple[int, int], tuple[int, int]]:
        """((width, height) of the left image, (width, height) of the right) [px]."""
        return ((self.left.shape[1], self.left.shape[0]), (self.right.shape[1], self.right.shape[0]))


@runtime_checkable
class StereoSource(Protocol):
    """Frame pairs from two cameras (see the module docstring).

    name : what it is, for messages ("cameras 0,1", "images L/*.png R/*.png", ...)
    dropped_pairs : frames dropped because they found no partner in time
    """

    name: str
    dropped_pairs: int

    def __enter__(self) -> "StereoSource": ...
    def __exit__(self, *exc) -> None: ...

    def read(self) -> FramePair | None:
        """The next pair; None at the end of a finite source; SourceFault when a camera fails."""


def check_size(pair: FramePair, width: int, height: int, source: str = "source") -> None:
    """InputError naming the camera when a frame is not ``width`` x ``height`` [px] (the
    calibration's size): the tracker's geometry would be wrong for it."""
    for side, (w, h) in zip(SIDES, pair.sizes):
        if (w, h) != (width, height):
            raise InputError(f"{source}: the {side} camera delivers {w}x{h} frames but the stereo calibration is "
                             f"for {width}x{height}; set the camera to {width}x{height} (--width/--height) or "
                             "calibrate at this resolution")


def grey_frame(frame: np.ndarray, what: str) -> np.ndarray:
    """(H, W) uint8 grey image of a delivered frame (grey, BGR or BGRA); SourceFault naming
    ``what`` when it is none of those."""
    frame = np.asarray(frame)
    if frame.ndim == 3 and frame.shape[2] == 3:
        return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    if frame.ndim == 3 and frame.shape[2] == 4:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2GRAY)
    if frame.ndim == 2 and frame.dtype == np.uint8:
        return frame
    raise SourceFault(f"{what}: unusable frame of shape {frame.shape} and type {frame.dtype}")

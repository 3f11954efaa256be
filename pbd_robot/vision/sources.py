"""Where frame pairs come from while teaching: the :class:`StereoSource` protocol and its
implementations, equals behind one interface.

- :class:`CameraSource` — two live ``cv2.VideoCapture`` devices (indices or URLs), each
  read by its own thread and time-stamped on arrival; pairs are formed by timestamp and
  frames that find no partner within ``pair_tolerance_s`` are dropped and counted.
- :class:`VideoSource` — two video files, paired frame by frame.
- :class:`ImageFolderSource` — two image folders (glob patterns), paired in sorted order.
- :class:`pbd_robot.sim.source.SimSource` (with the simulator, which builds on this
  module) — the synthetic rig filming a scripted operator, rendered ahead in worker
  processes; it knows the true tool pose of every frame.

A source is a context manager (opening starts the cameras, leaving always releases
them). :meth:`StereoSource.read` returns the next :class:`FramePair` or ``None`` at the
end of a finite source; a camera that stops delivering raises :class:`SourceFault`
naming the camera, so the caller can keep what it recorded so far.
"""

from __future__ import annotations

import collections
import glob
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence, runtime_checkable

import cv2
import numpy as np

from ..errors import InputError
from .images import read_grey

SIDES = ("left", "right")


class SourceFault(InputError):
    """A camera stopped delivering frames (or delivered something unusable) mid-stream."""


@dataclass(frozen=True, eq=False)
class FramePair:
    """One stereo pair.

    index : 0-based number of the pair delivered by the source
    t_s : time of the pair on the source's clock [s] (the mean of the two frames' times)
    left, right : (H, W) uint8 grey images
    skew_s : |t_left - t_right| [s] (0 for files and the synthetic rig)
    truth : for the synthetic rig, the true T_cam_tool (4, 4) [m] (None: out of view or unknown)
    """

    index: int
    t_s: float
    left: np.ndarray
    right: np.ndarray
    skew_s: float = 0.0
    truth: np.ndarray | None = None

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


def _grey(frame: np.ndarray, what: str) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.ndim == 3 and frame.shape[2] == 3:
        return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    if frame.ndim == 3 and frame.shape[2] == 4:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2GRAY)
    if frame.ndim == 2 and frame.dtype == np.uint8:
        return frame
    raise SourceFault(f"{what}: unusable frame of shape {frame.shape} and type {frame.dtype}")


# --------------------------------------------------------------------------- image folders

class ImageFolderSource:
    """Pairs from two image folders, e.g. ``ImageFolderSource('L/*.png', 'R/*.png')``: the
    n-th file of each sorted pattern make pair n, at t = n / fps [s]. When one folder
    runs out before the other, :meth:`read` raises SourceFault naming that camera."""

    def __init__(self, left_pattern: str, right_pattern: str, fps: float = 30.0):
        if not fps > 0:
            raise InputError(f"image folders: fps must be positive, got {fps}")
        self.patterns = (str(left_pattern), str(right_pattern))
        self.files = tuple(sorted(glob.glob(p)) for p in self.patterns)
        for side, pattern, files in zip(SIDES, self.patterns, self.files):
            if not files:
                raise InputError(f"image folders: no {side} images match {pattern!r}")
        self.fps = float(fps)
        self.name = f"images {self.patterns[0]} {self.patterns[1]}"
        self.dropped_pairs = 0
        self._next = 0

    def __enter__(self):
        self._next = 0
        return self

    def __exit__(self, *exc) -> None:
        pass

    def __len__(self) -> int:
        return min(len(f) for f in self.files)

    def read(self) -> FramePair | None:
        n = self._next
        have = [n < len(f) for f in self.files]
        if not any(have):
            return None
        if not all(have):
            gone = SIDES[have.index(False)]
            other = SIDES[have.index(True)]
            raise SourceFault(f"{self.name}: the {gone} camera stopped delivering frames after frame {n - 1} "
                              f"(its folder {self.patterns[have.index(False)]!r} has {len(self.files[have.index(False)])} "
                              f"images, the {other} one {len(self.files[have.index(True)])})")
        left, right = (read_grey(f[n]) for f in self.files)
        self._next += 1
        return FramePair(n, n / self.fps, left, right)


# ------------------------------------------------------------------------------ videos

class VideoSource:
    """Pairs from two video files, frame n with frame n; t from the left video's position
    (or n / fps when the container does not give one). When one video ends before the
    other, :meth:`read` raises SourceFault naming that camera."""

    def __init__(self, left_path: str | os.PathLike, right_path: str | os.PathLike,
                 capture_factory: Callable[[str], Any] = cv2.VideoCapture):
        self.paths = (str(left_path), str(right_path))
        for side, p in zip(SIDES, self.paths):
            if not Path(p).is_file():
                raise InputError(f"{p}: {side} video not found")
        self.name = f"video {self.paths[0]} {self.paths[1]}"
        self.dropped_pairs = 0
        self._factory = capture_factory
        self._caps: list = []
        self._n = 0
        self._fps = 30.0

    def __enter__(self):
        self._n = 0
        for side, p in zip(SIDES, self.paths):
            cap = self._factory(p)
            if cap is None or not cap.isOpened():
                self.__exit__()
                raise InputError(f"{p}: cannot open the {side} video (not a video OpenCV can read)")
            self._caps.append(cap)
        fps = float(self._caps[0].get(cv2.CAP_PROP_FPS) or 0.0)
        self._fps = fps if 0 < fps < 1000 else 30.0
        return self

    def __exit__(self, *exc) -> None:
        for cap in self._caps:
            cap.release()
        self._caps = []

    def read(self) -> FramePair | None:
        if not self._caps:
            raise InputError(f"{self.name}: not open (use it in a with-block)")
        got = [cap.read() for cap in self._caps]
        ok = [bool(g[0]) and g[1] is not None for g in got]
        if not any(ok):
            return None
        if not all(ok):
            gone = SIDES[ok.index(False)]
            raise SourceFault(f"{self.name}: the {gone} video ended (or broke) at frame {self._n} while the "
                              f"other still has frames")
        ms = float(self._caps[0].get(cv2.CAP_PROP_POS_MSEC) or 0.0)
        n = self._n
        self._n += 1
        t = ms * 1e-3 if ms > 0 else n / self._fps
        return FramePair(n, t, _grey(got[0][1], f"{self.paths[0]} frame {n}"), _grey(got[1][1], f"{self.paths[1]} frame {n}"))


# ------------------------------------------------------------------------------ live cameras

@dataclass(frozen=True)
class CameraSettings:
    """Capture settings; None leaves the driver's value.

    width, height : frame size [px]; fps : frame rate [1/s]
    exposure : the driver's CAP_PROP_EXPOSURE value (units are the driver's: log2 s for
        V4L2/DirectShow, e.g. -6 = 1/64 s); auto_exposure : False turns auto exposure off
    gain : the driver's CAP_PROP_GAIN value (units are the driver's)
    pair_tolerance_s : two frames further apart than this are not a pair [s]
    timeout_s : a camera with no frame for this long has stopped delivering [s]
    newest : when the reader falls behind, skip to the newest frames (the skipped ones
        are counted in ``overruns``): latency stays at a frame or two instead of the
        buffer's length
    """

    width: int | None = None
    height: int | None = None
    fps: float | None = None
    exposure: float | None = None
    auto_exposure: bool | None = None
    gain: float | None = None
    pair_tolerance_s: float = 0.010
    timeout_s: float = 2.0
    newest: bool = True

    def __post_init__(self):
        if not (self.pair_tolerance_s > 0 and self.timeout_s > 0):
            raise InputError(f"pair tolerance and timeout must be positive, got {self.pair_tolerance_s} s, "
                             f"{self.timeout_s} s")
        for name in ("width", "height"):
            v = getattr(self, name)
            if v is not None and (int(v) != v or v <= 0):
                raise InputError(f"camera {name} must be a positive integer, got {v!r}")


class _Grabber(threading.Thread):
    """Reads one capture as fast as it delivers; keeps the newest frames with their
    arrival time (monotonic clock [s])."""

    def __init__(self, cap, what: str, keep: int = 8):
        super().__init__(daemon=True, name=f"grab {what}")
        self.cap, self.what = cap, what
        self.frames: collections.deque = collections.deque(maxlen=keep)
        self.lock = threading.Lock()
        self.running = True
        self.overruns = 0                # frames pushed out unread: the consumer was too slow
        self.last_frame_s = time.monotonic()
        self.failures = 0
        self.error = ""
        self.count = 0

    def run(self) -> None:
        while self.running:
            try:
                ok, frame = self.cap.read()
            except Exception as e:           # a driver error: report it, stop this camera
                self.error = f"{type(e).__name__}: {e}"
                return
            now = time.monotonic()
            if ok and frame is not None:
                with self.lock:
                    if len(self.frames) == self.frames.maxlen:
                        self.overruns += 1
                    self.frames.append((now, frame))
                    self.last_frame_s = now
                    self.count += 1
                self.failures = 0
            else:
                self.failures += 1
                time.sleep(0.002)

    def skip_to_newest(self, keep: int) -> None:
        """Drop all but the newest ``keep`` frames (counted as overruns)."""
        with self.lock:
            while len(self.frames) > keep:
                self.frames.popleft()
                self.overruns += 1

    def take_oldest(self):
        with self.lock:
            return self.frames[0] if self.frames else None

    def pop(self):
        with self.lock:
            return self.frames.popleft()


class CameraSource:
    """Two live cameras, e.g. ``CameraSource(["0", "1"], CameraSettings(1920, 1080))``.

    devices : two device indices ("0") or URLs/paths ("rtsp://...")
    capture_factory : makes a capture from an int index or a string (default
        ``cv2.VideoCapture``; tests pass fakes)
    """

    def __init__(self, devices: Sequence[str], settings: CameraSettings = CameraSettings(),
                 capture_factory: Callable[[Any], Any] = cv2.VideoCapture, clock: Callable[[], float] = time.monotonic):
        if len(devices) != 2:
            raise InputError(f"cameras: expected two devices (left,right), got {list(devices)}")
        self.devices = tuple(str(d) for d in devices)
        self.settings = settings
        self.name = f"cameras {self.devices[0]},{self.devices[1]}"
        self.dropped_pairs = 0
        self._factory = capture_factory
        self._clock = clock
        self._grabbers: list[_Grabber] = []
        self._n = 0
        self._t0: float | None = None
        self.unsupported: list[str] = []      # settings the drivers refused (exposure, gain)
        self._overruns_closed = 0

    @property
    def overruns(self) -> int:
        """Frames the cameras delivered that were pushed out before they were read (the
        consumer, e.g. the tracker, was slower than the cameras)."""
        return sum(g.overruns for g in self._grabbers) + self._overruns_closed

    @property
    def t0_s(self) -> float | None:
        """Monotonic clock time [s] of the first pair: pair.t_s + t0_s is when it arrived."""
        return self._t0

    def _open(self, device: str, side: str):
        arg: Any = int(device) if device.isdigit() else device
        cap = self._factory(arg)
        if cap is None or not cap.isOpened():
            raise InputError(f"{self.name}: cannot open the {side} camera {device!r} (is it connected, and not in "
                             "use by another program?)")
        s = self.settings
        for prop, value in ((cv2.CAP_PROP_FRAME_WIDTH, s.width), (cv2.CAP_PROP_FRAME_HEIGHT, s.height),
                            (cv2.CAP_PROP_FPS, s.fps)):
            if value is not None:
                cap.set(prop, float(value))
        if s.auto_exposure is not None:
            # V4L2: 1 = manual, 3 = aperture priority (auto); other backends map these
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 3.0 if s.auto_exposure else 1.0)
        for prop, value, name in ((cv2.CAP_PROP_EXPOSURE, s.exposure, "exposure"), (cv2.CAP_PROP_GAIN, s.gain, "gain")):
            if value is not None:
                # where the backend ignores it, say so (the operator sets the light instead)
                if not cap.set(prop, float(value)):
                    self.unsupported.append(f"the {side} camera's driver does not set {name}")
        return cap

    def __enter__(self):
        caps = []
        try:
            for device, side in zip(self.devices, SIDES):
                caps.append(self._open(device, side))
        except BaseException:
            for cap in caps:
                cap.release()
            raise
        self._grabbers = [_Grabber(cap, side) for cap, side in zip(caps, SIDES)]
        for g in self._grabbers:
            g.start()
        return self

    def __exit__(self, *exc) -> None:
        for g in self._grabbers:
            g.running = False
        for g in self._grabbers:
            g.join(timeout=1.0)
            g.cap.release()
            self._overruns_closed += g.overruns
        self._grabbers = []

    def read(self) -> FramePair | None:
        if not self._grabbers:
            raise InputError(f"{self.name}: not open (use it in a with-block)")
        tol = self.settings.pair_tolerance_s
        while True:
            now = time.monotonic()
            for g, side, device in zip(self._grabbers, SIDES, self.devices):
                if g.error:
                    raise SourceFault(f"{self.name}: the {side} camera ({device}) failed: {g.error}")
                if not g.frames and now - g.last_frame_s > self.settings.timeout_s:
                    raise SourceFault(f"{self.name}: the {side} camera ({device}) stopped delivering frames "
                                      f"(nothing for {now - g.last_frame_s:.1f} s, after {g.count} frames)")
            if self.settings.newest:
                for g in self._grabbers:
                    g.skip_to_newest(2)
            heads = [g.take_oldest() for g in self._grabbers]
            if heads[0] is None or heads[1] is None:
                time.sleep(0.001)
                continue
            (tl, fl), (tr, fr) = heads
            if abs(tl - tr) <= tol:
                self._grabbers[0].pop()
                self._grabbers[1].pop()
                break
            # the older frame has no partner: the other camera's next frame is later still
            self._grabbers[0 if tl < tr else 1].pop()
            self.dropped_pairs += 1
        t = 0.5 * (tl + tr)
        if self._t0 is None:
            self._t0 = t
        n = self._n
        self._n += 1
        return FramePair(n, t - self._t0, _grey(fl, f"{self.devices[0]} frame"), _grey(fr, f"{self.devices[1]} frame"),
                         skew_s=abs(tl - tr))

"""Where frame pairs come from while teaching: the :class:`StereoSource` protocol and its
implementations, equals behind one interface.

- :class:`CameraSource` — two live ``cv2.VideoCapture`` devices (indices or URLs), each
  read by its own thread, frames timed by the driver's timestamp (else on arrival);
  each left frame is paired with the nearest right frame, and frames that find none
  within ``pair_tolerance_s`` are dropped and counted.
- :class:`VideoSource` — two video files, frames timed by each container, paired by time.
- :class:`ImageFolderSource` — two image folders (glob patterns), frames timed by
  nanosecond file names, a ``times.csv`` or their order, paired by time.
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

def _stamps_from_names(files: list[str]) -> np.ndarray | None:
    """Frame times [s] from file names that are integer nanoseconds (the EuRoC / bag-export
    convention, ``1403636579763555584.png``); None when the names are not such stamps
    (not all integers, or steps under 0.1 ms: frame numbers)."""
    stems = [Path(f).stem for f in files]
    if not all(s.isdigit() for s in stems):
        return None
    ns = np.array([int(s) for s in stems], dtype=np.int64)
    if len(ns) > 1 and np.median(np.diff(np.sort(ns))) < 100_000:
        return None
    return (ns // 1000).astype(np.float64) * 1e-6 + (ns % 1000).astype(np.float64) * 1e-9


def _stamps_from_csv(files: list[str], side: str) -> np.ndarray | None:
    """Frame times [s] from ``times.csv`` beside the images (lines ``file,t_s``: the file's
    name and its time in seconds; a header line ``file,t_s`` is allowed); None when there
    is no such file."""
    import csv
    path = Path(files[0]).parent / "times.csv"
    if not path.is_file():
        return None
    table: dict[str, float] = {}
    with open(path, newline="") as fh:
        for n, row in enumerate(csv.reader(fh), 1):
            if not row or (n == 1 and row[0].strip() == "file"):
                continue
            try:
                table[row[0].strip()] = float(row[1])
            except (IndexError, ValueError):
                raise InputError(f"{path}: line {n}: expected 'file,t_s' (a file name and its time in seconds), "
                                 f"got {','.join(row)!r}") from None
    missing = [Path(f).name for f in files if Path(f).name not in table]
    if missing:
        raise InputError(f"{path}: no time for the {side} image {missing[0]!r} ({len(missing)} images without one)")
    return np.array([table[Path(f).name] for f in files])


def pair_by_time(t_left: np.ndarray, t_right: np.ndarray, tolerance_s: float,
                 time_offset_s: float = 0.0) -> list[tuple[int, int]]:
    """(left index, right index) pairs: each left frame with the right frame nearest in
    time (right stamps less ``time_offset_s``), when they are within ``tolerance_s``;
    each right frame in one pair at most. Times (N,), (M,) [s], increasing."""
    t_r = np.asarray(t_right, dtype=np.float64) - time_offset_s
    out, used = [], set()
    for i, t in enumerate(np.asarray(t_left, dtype=np.float64)):
        j = int(np.searchsorted(t_r, t))
        cands = [k for k in (j - 1, j) if 0 <= k < len(t_r)]
        if not cands:
            continue
        k = min(cands, key=lambda k: abs(t_r[k] - t))
        if abs(t_r[k] - t) <= tolerance_s and k not in used:
            out.append((i, k))
            used.add(k)
    return out


class ImageFolderSource:
    """Pairs from two image folders, e.g. ``ImageFolderSource('L/*.png', 'R/*.png')``.

    Frame times: file names that are integer nanoseconds give them (``t = ns / 1e9`` [s]);
    otherwise a ``times.csv`` beside a camera's images (``file,t_s``); otherwise the n-th
    file of the sorted pattern is at ``n / fps`` [s]. Each left frame is paired with the
    right frame nearest in time (right times less ``time_offset_s``) within
    ``pair_tolerance_s`` (default: half the left frames' median interval); left frames
    without one are dropped and counted. Two folders whose times do not overlap are
    refused. When one camera's frames end before the other's, :meth:`read` raises
    SourceFault naming that camera. ``timing`` says in words how the frames were timed."""

    def __init__(self, left_pattern: str, right_pattern: str, fps: float = 30.0, *,
                 pair_tolerance_s: float | None = None, time_offset_s: float = 0.0):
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
        times, how = [], []
        for side, files in zip(SIDES, self.files):
            t = _stamps_from_names(files)
            what = "file names (nanoseconds)"
            if t is None:
                t = _stamps_from_csv(files, side)
                what = "times.csv"
            if t is None:
                t = np.arange(len(files)) / self.fps
                what = f"file order at {self.fps:g} fps"
            order = np.argsort(t, kind="stable")
            if np.any(np.diff(t[order]) <= 0):
                raise InputError(f"image folders: two {side} images have the same time ({what})")
            times.append(t[order])
            how.append(what)
            self.files = tuple(list(np.array(f)[order]) if s == side else f for s, f in zip(SIDES, self.files))
        self.times = tuple(times)
        self.timing = (f"frame times from the {how[0]}" if how[0] == how[1]
                       else f"left frame times from the {how[0]}, right from the {how[1]}")
        (l0, l1), (r0, r1) = ((t[0], t[-1]) for t in self.times)
        step = float(np.median(np.diff(self.times[0]))) if len(self.times[0]) > 1 else 1.0 / self.fps
        self.pair_tolerance_s = 0.5 * step + 1e-6 if pair_tolerance_s is None else float(pair_tolerance_s)
        r0, r1 = r0 - time_offset_s, r1 - time_offset_s
        if l1 < r0 - self.pair_tolerance_s or r1 < l0 - self.pair_tolerance_s:
            raise InputError(f"image folders: the left images span t = {l0:.3f} .. {l1:.3f} s but the right ones "
                             f"{r0:.3f} .. {r1:.3f} s ({self.timing}): their times do not overlap, so no frame can "
                             "be paired (not the same recording, or the cameras' clocks differ)")
        self.pairs = pair_by_time(self.times[0], self.times[1], self.pair_tolerance_s, time_offset_s)
        self._offset = float(time_offset_s)

    def __enter__(self):
        self._next = 0
        self.dropped_pairs = 0
        return self

    def __exit__(self, *exc) -> None:
        pass

    def __len__(self) -> int:
        return len(self.pairs)

    def read(self) -> FramePair | None:
        n = self._next
        if n >= len(self.pairs):
            if n > len(self.pairs):
                return None
            self._next += 1
            # after the last pair: did one camera go on alone?
            t_left_end, t_right_end = self.times[0][-1], self.times[1][-1] - self._offset
            if t_left_end > t_right_end + self.pair_tolerance_s:
                gone, k = "right", 1
            elif t_right_end > t_left_end + self.pair_tolerance_s:
                gone, k = "left", 0
            else:
                return None
            raise SourceFault(f"{self.name}: the {gone} camera stopped delivering frames after frame {n - 1} "
                              f"(its folder {self.patterns[k]!r} has {len(self.files[k])} images, the "
                              f"{SIDES[1 - k]} one {len(self.files[1 - k])})")
        i, j = self.pairs[n]
        prev_i = self.pairs[n - 1][0] if n else -1
        self.dropped_pairs += i - prev_i - 1
        left, right = read_grey(self.files[0][i]), read_grey(self.files[1][j])
        self._next += 1
        return FramePair(n, float(self.times[0][i]), left, right, t_right_s=float(self.times[1][j]))


# ------------------------------------------------------------------------------ videos

class VideoSource:
    """Pairs from two video files. Each frame's time is its video's own timestamp (the
    container's, ``CAP_PROP_POS_MSEC``; frame number / fps when it gives none) plus that
    video's ``start_s`` (when each recording began, on a common clock [s]). Each left
    frame is paired with the right frame nearest in time (right times less
    ``time_offset_s``) within ``pair_tolerance_s`` (default: half a frame period); left
    frames without one are dropped and counted. When one video ends before the other,
    :meth:`read` raises SourceFault naming that camera."""

    def __init__(self, left_path: str | os.PathLike, right_path: str | os.PathLike,
                 capture_factory: Callable[[str], Any] = cv2.VideoCapture, *, start_s: tuple[float, float] = (0.0, 0.0),
                 pair_tolerance_s: float | None = None, time_offset_s: float = 0.0):
        self.paths = (str(left_path), str(right_path))
        for side, p in zip(SIDES, self.paths):
            if not Path(p).is_file():
                raise InputError(f"{p}: {side} video not found")
        self.name = f"video {self.paths[0]} {self.paths[1]}"
        self.dropped_pairs = 0
        self.start_s = tuple(float(x) for x in start_s)
        self.time_offset_s = float(time_offset_s)
        self._tolerance = pair_tolerance_s
        self._factory = capture_factory
        self._caps: list = []
        self._counts = [0, 0]
        self._fps = [30.0, 30.0]
        self._stamped = [False, False]
        self._right: collections.deque = collections.deque()
        self._right_ended = False
        self._n = 0
        self.timing = ""

    def __enter__(self):
        self._n = 0
        self._counts = [0, 0]
        self._right.clear()
        self._right_ended = False
        self.dropped_pairs = 0
        for side, p in zip(SIDES, self.paths):
            cap = self._factory(p)
            if cap is None or not cap.isOpened():
                self.__exit__()
                raise InputError(f"{p}: cannot open the {side} video (not a video OpenCV can read)")
            self._caps.append(cap)
        for c, cap in enumerate(self._caps):
            fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            self._fps[c] = fps if 0 < fps < 1000 else 30.0
        self.pair_tolerance_s = 0.5 / self._fps[0] + 1e-6 if self._tolerance is None else float(self._tolerance)
        return self

    def __exit__(self, *exc) -> None:
        for cap in self._caps:
            cap.release()
        self._caps = []

    def _read(self, c: int):
        """(t [s], frame) of video c's next frame, or None at its end."""
        ok, frame = self._caps[c].read()
        if not ok or frame is None:
            return None
        n = self._counts[c]
        self._counts[c] += 1
        ms = float(self._caps[c].get(cv2.CAP_PROP_POS_MSEC) or 0.0)
        if ms > 0:
            self._stamped[c] = True
        t = ms * 1e-3 if (ms > 0 or self._stamped[c]) else n / self._fps[c]
        self.timing = ("frame times from the videos' timestamps" if all(self._stamped)
                       else "frame times from the frame numbers and the videos' frame rates"
                       if not any(self._stamped) else "frame times from the left/right video's timestamps where given")
        return t + self.start_s[c], _grey(frame, f"{self.paths[c]} frame {n}")

    def read(self) -> FramePair | None:
        if not self._caps:
            raise InputError(f"{self.name}: not open (use it in a with-block)")
        while True:
            got = self._read(0)
            if got is None:
                more = self._right or (not self._right_ended and self._read_right())
                if more:
                    raise SourceFault(f"{self.name}: the left video ended (or broke) at frame {self._counts[0]} "
                                      "while the other still has frames")
                return None
            t_l, left = got
            while not self._right_ended and (not self._right or self._right[-1][0] - self.time_offset_s < t_l):
                if not self._read_right():
                    break
            while len(self._right) > 2:
                self._right.popleft()
            if not self._right:
                raise SourceFault(f"{self.name}: the right video ended (or broke) at frame {self._counts[1]} while "
                                  "the other still has frames")
            k = min(range(len(self._right)), key=lambda k: abs(self._right[k][0] - self.time_offset_s - t_l))
            t_r, right = self._right[k]
            if abs(t_r - self.time_offset_s - t_l) > self.pair_tolerance_s:
                if self._right_ended and t_l > self._right[-1][0] - self.time_offset_s:
                    raise SourceFault(f"{self.name}: the right video ended (or broke) at frame {self._counts[1]} "
                                      "while the other still has frames")
                self.dropped_pairs += 1
                continue
            for _ in range(k + 1):
                self._right.popleft()
            n = self._n
            self._n += 1
            return FramePair(n, t_l, left, right, t_right_s=t_r)

    def _read_right(self) -> bool:
        got = self._read(1)
        if got is None:
            self._right_ended = True
            return False
        self._right.append(got)
        return True


# ------------------------------------------------------------------------------ live cameras

@dataclass(frozen=True)
class CameraSettings:
    """Capture settings; None leaves the driver's value.

    width, height : frame size [px]; fps : frame rate [1/s]
    exposure : the driver's CAP_PROP_EXPOSURE value (units are the driver's: log2 s for
        V4L2/DirectShow, e.g. -6 = 1/64 s); auto_exposure : False turns auto exposure off
    gain : the driver's CAP_PROP_GAIN value (units are the driver's)
    pair_tolerance_s : a left frame is paired with the right frame nearest in time; further
        apart than this, it is dropped [s] (free-running 30 fps cameras are up to 16.7 ms apart)
    time_offset_s : the right camera's stamps run this much ahead of the left one's [s]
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
    pair_tolerance_s: float = 0.025
    time_offset_s: float = 0.0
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
        self.stamped = 0          # frames timed by the driver's timestamp (the others: arrival)

    def run(self) -> None:
        while self.running:
            try:
                ok, frame = self.cap.read()
            except Exception as e:           # a driver error: report it, stop this camera
                self.error = f"{type(e).__name__}: {e}"
                return
            now = time.monotonic()
            if ok and frame is not None:
                stamp = self._driver_time(now)
                with self.lock:
                    if len(self.frames) == self.frames.maxlen:
                        self.overruns += 1
                    self.frames.append((now if stamp is None else stamp, frame))
                    self.last_frame_s = now
                    self.count += 1
                self.failures = 0
            else:
                self.failures += 1
                time.sleep(0.002)

    def _driver_time(self, arrival_s: float) -> float | None:
        """The driver's capture timestamp of the frame just read (V4L2 gives the buffer's
        time on the monotonic clock as CAP_PROP_POS_MSEC), when it is one: on the same
        clock, at most a second before the arrival. None: use the arrival time."""
        try:
            ms = float(self.cap.get(cv2.CAP_PROP_POS_MSEC) or 0.0)
        except Exception:
            return None
        t = ms * 1e-3
        if 0.0 <= arrival_s - t < 1.0:
            self.stamped += 1
            return t
        return None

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

    def snapshot(self) -> list:
        with self.lock:
            return list(self.frames)

    def drop_through(self, k: int) -> None:
        """Drop the k + 1 oldest frames."""
        with self.lock:
            for _ in range(min(k + 1, len(self.frames))):
                self.frames.popleft()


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
        self.timing = "frame times on arrival"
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
            if self.settings.newest:
                for g in self._grabbers:
                    g.skip_to_newest(2)
            left_head = self._grabbers[0].take_oldest()
            rights = self._grabbers[1].snapshot()
            off = self.settings.time_offset_s
            for g, side, device in zip(self._grabbers, SIDES, self.devices):
                if g.error:
                    raise SourceFault(f"{self.name}: the {side} camera ({device}) failed: {g.error}")
                # stalled, with nothing left that could still be paired
                pending = (left_head is not None if g is self._grabbers[0] else
                           bool(rights) and (left_head is None or left_head[0] <= rights[-1][0] - off + tol))
                if not pending and now - g.last_frame_s > self.settings.timeout_s:
                    raise SourceFault(f"{self.name}: the {side} camera ({device}) stopped delivering frames "
                                      f"(nothing for {now - g.last_frame_s:.1f} s, after {g.count} frames)")
            if left_head is None or not rights:
                time.sleep(0.001)
                continue
            tl, fl = left_head
            if rights[-1][0] - off < tl and now - rights[-1][0] < self.settings.timeout_s:
                time.sleep(0.001)          # a right frame nearer to this left one may still come
                continue
            k = min(range(len(rights)), key=lambda k: abs(rights[k][0] - off - tl))
            tr, fr = rights[k]
            self._grabbers[0].pop()
            if abs(tr - off - tl) <= tol:
                self._grabbers[1].drop_through(k)
                break
            self.dropped_pairs += 1        # no right frame near this left one
        if self._t0 is None:
            self._t0 = tl
        n = self._n
        self._n += 1
        g = self._grabbers
        self.timing = (f"frame times from the cameras' driver timestamps" if g[0].stamped and g[1].stamped
                       else "frame times on arrival (the driver gives no timestamps)"
                       if not (g[0].stamped or g[1].stamped) else "frame times from one camera's driver timestamps, "
                       "the other's on arrival")
        return FramePair(n, tl - self._t0, _grey(fl, f"{self.devices[0]} frame"), _grey(fr, f"{self.devices[1]} frame"),
                         t_right_s=tr - self._t0)


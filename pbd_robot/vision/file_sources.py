"""Recorded frame pairs: :class:`ImageFolderSource` (two image folders) and
:class:`VideoSource` (two video files), each frame timed by its recording and the two
cameras' frames paired by time (the :class:`~.sources.StereoSource` protocol)."""

from __future__ import annotations

import collections
import glob
import os
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from ..errors import InputError
from .images import read_grey
from .sources import SIDES, FramePair, SourceFault, grey_frame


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
        return t + self.start_s[c], grey_frame(frame, f"{self.paths[c]} frame {n}")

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

"""The live view of a recording: the cameras' newest frame pair with the tracker's newest
result drawn on it, JPEG-encoded for the page on demand, and the reachability light.

The image stream does not wait for the tracker. :class:`LiveFeed` reads the source in a
thread of its own, as a pair of live cameras delivers (no faster than the frames' times,
as fast as the source renders them), and hands every pair to the :class:`LiveView`; the
teach loop takes the newest pair it has not had, as it does from cameras when the tracker
falls behind (the pairs it skipped are counted as ``overruns``). The teach loop publishes
each tracking result (:meth:`LiveView.publish_track`); a viewer
(:meth:`LiveView.wait_frame`, each from its own thread) gets the newest pair drawn with
the newest result: the outlines the tracker found and the tool model's markers with their
ids, from the pair it tracked last (``overlay_frame`` in the meta; the image's status line
says how many frames before the one shown it was). A frame is drawn and
encoded once, when the first viewer asks for it (JPEG quality 70: a few ms), so
a station nobody watches spends nothing on it and a slow viewer skips frames.

:class:`ReachLight` is the reachability check of ``teach --robot`` (IK of the TCP pose
for the selected robot) with a margin: the light turns red while the pose is still
reachable but a pose ``margin_m`` further out from the shoulder, or where the tool will
be in ``lookahead_s`` at its current speed, is not.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from ..errors import UnreachableError

JPEG_QUALITY = 70


@dataclass(frozen=True)
class Reach:
    """state : "ok" (green), "edge" (red: reachable, but not ``margin`` further out or
    where the tool is heading), "out" (red: not reachable), "unknown" (no pose);
    reason : why not ok"""
    state: str
    reason: str = ""


class ReachLight:
    """robot : RobotModel (with the TCP); T_base_cam (4, 4) [m]; margin_m [m]; lookahead_s [s]."""

    def __init__(self, robot, T_base_cam: np.ndarray, margin_m: float = 0.03, lookahead_s: float = 0.3):
        self.robot = robot
        self.T_base_cam = np.asarray(T_base_cam, dtype=float)
        self.margin_m = float(margin_m)
        self.lookahead_s = float(lookahead_s)
        self._q = None
        self._last: tuple[float, np.ndarray] | None = None
        self._p_shoulder = np.array([0.0, 0.0, _shoulder_height(robot)])    # on the base axis for any q

    def _ik(self, T_base_tcp, seed):
        try:
            return self.robot.ik(T_base_tcp, seed), ""
        except UnreachableError as e:
            return None, str(getattr(e, "reason", "") or e)

    def __call__(self, t_s: float, T_cam_tool: np.ndarray | None) -> Reach:
        if T_cam_tool is None:
            self._last = None
            return Reach("unknown", "the tool is not tracked")
        T = self.T_base_cam @ np.asarray(T_cam_tool, dtype=float)
        U, _, Vt = np.linalg.svd(T[:3, :3])          # the nearest rotation (a time-interpolated pose
        T[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt   # may be off it by rounding)
        q, why = self._ik(T, self._q)
        p = T[:3, 3]
        v = np.zeros(3)
        if self._last is not None and t_s > self._last[0]:
            v = (p - self._last[1]) / (t_s - self._last[0])
        self._last = (t_s, p.copy())
        if q is None:
            return Reach("out", why)
        self._q = q
        out = p - self._p_shoulder
        n = np.linalg.norm(out)
        probes = []
        if n > 1e-6:
            probes.append(("within %.0f mm of the edge of reach" % (self.margin_m * 1e3), out / n * self.margin_m))
        step = v * self.lookahead_s
        if np.linalg.norm(step) > 1e-4:
            probes.append(("heading out of reach (%.1f s ahead)" % self.lookahead_s, step))
        for text, d in probes:
            T2 = T.copy()
            T2[:3, 3] = p + d
            if self._ik(T2, q)[0] is None:
                return Reach("edge", text)
        return Reach("ok")


def _shoulder_height(robot) -> float:
    """Height of the shoulder joint above the base [m] (the first joint's axis meets the
    second's there)."""
    import pinocchio as pin
    pin.forwardKinematics(robot.model, robot.data, np.zeros(robot.model.nq))
    return float(robot.data.oMi[2].translation[2])


class LiveView:
    """The newest frame pair and the newest tracking result. ``render(pair, pose, details,
    status_line)`` draws them (the teach preview's drawing,
    :meth:`pbd_robot.preview.PreviewWriter.render`)."""

    def __init__(self, render: Callable):
        self._render = render
        self._cond = threading.Condition()
        self._index = 0
        self._frame = None          # (pair, {frame, frame_t_s, read_unix_s})
        self._track = None          # (pose, details, line, meta)
        self._jpeg: tuple[int, dict, bytes] | None = None
        self.closed = False

    def publish_frame(self, pair, read_unix_s: float) -> None:
        """A pair as the source delivered it (``read_unix_s``: when, wall clock [s])."""
        with self._cond:
            self._index += 1
            self._frame = (pair, {"frame": self._index, "frame_index": pair.index, "frame_t_s": pair.t_s,
                                  "read_unix_s": read_unix_s})
            self._cond.notify_all()

    def publish_track(self, pair, pose, details, line: str, meta: dict) -> None:
        """The tracker's result for ``pair`` (a ToolPose and its details) with the status
        ``meta`` for the page (tip, quality, reachability, ...)."""
        with self._cond:
            self._track = (pose, details, line, dict(meta, overlay_frame=pair.index, overlay_t_s=pair.t_s))

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    @property
    def meta(self) -> dict | None:
        """The newest tracking meta (None before the first result)."""
        with self._cond:
            return None if self._track is None else dict(self._track[3])

    def wait_frame(self, after: int, timeout_s: float = 1.0) -> tuple[int, dict, bytes] | None:
        """The newest frame after frame number ``after``: (number, meta, JPEG bytes), or
        None when none came within ``timeout_s`` [s] or the view closed."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._index <= after and not self.closed:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            if self._index <= after:
                return None
            if self._jpeg is not None and self._jpeg[0] == self._index:
                return self._jpeg
            pair, frame_meta = self._frame
            pose, details, line, track_meta = self._track or (_NOT_YET, None, "waiting for the tracker", {})
            index = self._index
        age = pair.index - track_meta["overlay_frame"] if "overlay_frame" in track_meta else 0
        if age > 0:          # the outlines are where the tool was in the pair tracked last: say so
            line = f"{line} | outlines {age} frames old"
        image = self._render(pair, pose, details, line)
        ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        meta = {**track_meta, **frame_meta, "encoded_unix_s": time.time()}
        if "overlay_frame" in meta:
            meta["overlay_age_frames"] = age
        frame = (index, meta, data.tobytes() if ok else b"")
        with self._cond:
            if self._jpeg is None or self._jpeg[0] < index:
                self._jpeg = frame
        return frame


class _NotYet:
    """The pose drawn before the tracker's first result: none."""
    valid = False
    T_cam_tool = None


_NOT_YET = _NotYet()


class LiveFeed:
    """``source`` (a StereoSource) as live cameras for ``teach`` (a StereoSource itself).

    A thread reads ``source`` as fast as it delivers, but no faster than its frames' times
    (from the first pair on, as cameras run at their frame rate; a source slower than that
    sets the pace), and publishes every pair to ``view`` with the wall time it arrived. The
    source renders its frames (the synthetic rig: they exist only once made), so the thread
    reads at most ``ahead`` pairs beyond the last one :meth:`read` returned: the view shows
    pairs as they are rendered, up to ``ahead`` before the tracker, and a slow tracker is not
    starved by a rig rendering pairs it never takes. :meth:`read` returns the newest pair not
    yet read, waiting for one; the pairs it never returned are counted in ``overruns`` (the
    tracker was slower than the source; at most ``ahead - 1`` between two it took). With
    ``every_pair`` (``teach --source sim`` records every pair) :meth:`read` returns every
    pair in order instead, so the view runs at the tracker's rate. Once ``stop``
    is set :meth:`read` returns None (the recording ends). A fault of the source
    (SourceFault) is raised by :meth:`read` after the pairs before it.
    """

    def __init__(self, source, view: LiveView, stop: threading.Event, every_pair: bool = False, ahead: int = 4):
        self.source, self.view, self.stop = source, view, stop
        self.every_pair, self.ahead = bool(every_pair), int(ahead)
        self._queue: list = []
        self.name = source.name
        self.timing = getattr(source, "timing", "")
        self.overruns = 0
        self.read_unix_s = 0.0          # when the pair read() returned last arrived (wall clock)
        self._cond = threading.Condition()
        self._newest = None             # (pair, arrival wall time, number)
        self._delivered = 0
        self._taken = 0
        self._ended = False
        self._error: BaseException | None = None
        self._closing = False
        self._thread: threading.Thread | None = None

    @property
    def dropped_pairs(self) -> int:
        return self.source.dropped_pairs

    def __enter__(self):
        self.source.__enter__()
        self._thread = threading.Thread(target=self._run, name="live-feed", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join()
        self.source.__exit__(*exc)

    def _run(self) -> None:
        t0 = first_t = None
        try:
            while not (self._closing or self.stop.is_set()):
                pair = self.source.read()
                if pair is None:
                    break
                now = time.monotonic()
                if t0 is None:
                    t0, first_t = now, pair.t_s
                due = t0 + (pair.t_s - first_t)
                if due > now:
                    self.stop.wait(due - now)
                elif now - due > 0.1:           # the source is slower than its frame rate: its pace
                    t0 = now - (pair.t_s - first_t)
                arrived = time.time()
                self.view.publish_frame(pair, arrived)
                with self._cond:
                    self._delivered += 1
                    self._newest = (pair, arrived, self._delivered)
                    if self.every_pair:
                        self._queue.append(self._newest)
                    self._cond.notify_all()
                    while self._delivered - self._taken >= self.ahead and not (self._closing or self.stop.is_set()):
                        self._cond.wait(0.1)
        except BaseException as e:          # handed to the teach loop by read()
            with self._cond:
                self._error = e
        finally:
            with self._cond:
                self._ended = True
                self._cond.notify_all()

    def read(self):
        with self._cond:
            while True:
                if self.stop.is_set():
                    return None
                if self.every_pair and self._queue:
                    pair, arrived, self._taken = self._queue.pop(0)
                    self.read_unix_s = arrived
                    self._cond.notify_all()
                    return pair
                if not self.every_pair and self._newest is not None and self._newest[2] > self._taken:
                    pair, arrived, number = self._newest
                    self.overruns += number - self._taken - 1
                    self._taken = number
                    self.read_unix_s = arrived
                    self._cond.notify_all()
                    return pair
                if self._ended:
                    if self._error is not None:
                        raise self._error
                    return None
                self._cond.wait(0.1)

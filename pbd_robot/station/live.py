"""The live view: the newest frame pair of a recording, annotated and JPEG-encoded for
the page on demand, and the reachability light.

:class:`LiveView` is fed by the teach loop (one :meth:`LiveView.publish` per pair, from
the recording thread) and read by any number of viewers (:meth:`LiveView.wait_frame`,
each from its own thread): a frame is drawn and encoded once, when the first viewer asks
for it, so a station nobody watches spends nothing on it and one that is watched never
holds up the recording (a viewer that is slower skips frames).

:class:`ReachLight` is the reachability check of ``teach --robot`` (IK of the TCP pose
for the selected robot) with a margin: the light turns red while the pose is still
reachable but a pose ``margin_m`` further out from the shoulder, or where the tool will
be in ``lookahead_s`` at its current speed, is not.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import UnreachableError

JPEG_QUALITY = 75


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
    """The newest annotated frame pair. ``render(pair, pose, details, status_line)`` draws
    it (the teach preview's drawing, :meth:`pbd_robot.teach.PreviewWriter.render`)."""

    def __init__(self, render):
        self._render = render
        self._cond = threading.Condition()
        self._index = 0
        self._raw = None            # (pair, pose, details, line, meta)
        self._jpeg: tuple[int, dict, bytes] | None = None
        self.closed = False

    def publish(self, pair, pose, details, line: str, meta: dict) -> None:
        with self._cond:
            self._index += 1
            self._raw = (pair, pose, details, line, dict(meta, frame=self._index))
            self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    @property
    def meta(self) -> dict | None:
        with self._cond:
            return None if self._raw is None else dict(self._raw[4])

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
            pair, pose, details, line, meta = self._raw
            index = self._index
        image = self._render(pair, pose, details, line)
        ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        frame = (index, dict(meta, encoded_unix_s=time.time()), data.tobytes() if ok else b"")
        with self._cond:
            if self._jpeg is None or self._jpeg[0] < index:
                self._jpeg = frame
        return frame

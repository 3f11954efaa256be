"""The teach preview: the left and right frames side by side with what the tracker found,
the tool model at the pose and the tip path so far, rewritten as one PNG (for a terminal
user, and drawn smaller for the station's live view), and the worker thread that draws it
off the tracking loop, always from the newest pair."""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from .errors import InputError
from .geometry import transform_points
from .tracker import ToolPose
from .vision.sources import FramePair


def _write_png_atomic(path: Path, image: np.ndarray) -> None:
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise InputError(f"{path}: cannot encode the preview image")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data.tobytes())
    os.replace(tmp, path)


class PreviewWriter:
    """Rewrites ``DIR/preview.png``: the left and right frames side by side (half size),
    the circles the tracker found (green: used for the pose, orange: not), the tool
    model's markers at the pose (blue crosses), the tip path so far in the left frame
    (yellow) and the status line."""

    def __init__(self, folder: str | os.PathLike, rig, tool, scale: float = 0.5, max_path: int = 5000):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / "preview.png"
        self.rig, self.tool, self.scale = rig, tool, float(scale)
        self._tips: list[np.ndarray] = []
        self.max_path = max_path
        self.writes = 0

    def add_tip(self, p_cam: np.ndarray) -> None:
        self._tips.append(np.asarray(p_cam, dtype=np.float64))
        if len(self._tips) > self.max_path:
            del self._tips[: len(self._tips) - self.max_path]

    def write(self, pair: FramePair, pose: ToolPose, details, status_line: str) -> Path:
        _write_png_atomic(self.path, self.render(pair, pose, details, status_line))
        self.writes += 1
        return self.path

    def render(self, pair: FramePair, pose: ToolPose, details, status_line: str) -> np.ndarray:
        """The preview image (BGR, uint8): both frames, outlines, markers with their ids, path, status."""
        s = self.scale
        views = []
        T_cams = [np.eye(4), self.rig.T_cam2_cam]
        for c, img in enumerate((pair.left, pair.right)):
            im = cv2.cvtColor(cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA), cv2.COLOR_GRAY2BGR)
            cam = self.rig.camera(c)
            if details is not None:
                for circ in details.circles[c]:
                    u, v = circ.uv
                    cv2.circle(im, (int(round(u * s)), int(round(v * s))), max(int(round(circ.radius_px * s)), 2),
                               (0, 200, 0) if pose.valid else (0, 140, 255), 1, cv2.LINE_AA)
            if pose.valid:
                P = transform_points(T_cams[c] @ pose.T_cam_tool, self.tool.P_tool)
                for (u, v), mid in zip(cam.project(P), self.tool.ids):
                    at = (int(round(u * s)), int(round(v * s)))
                    cv2.drawMarker(im, at, (255, 120, 0), cv2.MARKER_CROSS, 8, 1)
                    cv2.putText(im, str(mid), (at[0] + 6, at[1] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 200, 0), 1,
                                cv2.LINE_AA)
            tips = list(self._tips)          # a copy: the teach loop adds tips while this draws
            if c == 0 and len(tips) >= 2:
                uv = cam.project(np.array(tips)) * s
                cv2.polylines(im, [np.round(uv).astype(np.int32).reshape(-1, 1, 2)], False, (0, 230, 230), 1,
                              cv2.LINE_AA)
            cv2.putText(im, "left" if c == 0 else "right", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1)
            views.append(im)
        canvas = np.hstack(views)
        bar = np.zeros((28, canvas.shape[1], 3), np.uint8)
        cv2.putText(bar, status_line[:200], (8, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (255, 255, 255) if pose.valid else (60, 60, 255), 1, cv2.LINE_AA)
        return np.vstack([canvas, bar])


class _LatestWorker:
    """Runs ``fn(*job)`` in its own thread for the newest job submitted; a job submitted
    while another waits replaces it (the preview shows the latest pair, and drawing and
    encoding it never holds up tracking). ``close`` finishes the job waiting, stops the
    thread and returns the first error a job raised (None)."""

    def __init__(self, fn: Callable[..., Any]):
        self._fn = fn
        self._job: tuple | None = None
        self._cv = threading.Condition()
        self._closing = False
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="preview writer", daemon=True)
        self._thread.start()

    def submit(self, *job) -> None:
        with self._cv:
            self._job = job
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._job is None and not self._closing:
                    self._cv.wait()
                job, self._job = self._job, None
                if job is None:
                    return
            try:
                self._fn(*job)
            except Exception as e:          # reported by close(); the recording goes on
                self.error = self.error or e

    def close(self) -> BaseException | None:
        with self._cv:
            self._closing = True
            self._cv.notify()
        self._thread.join()
        return self.error


# ------------------------------------------------------------------------------ the loop

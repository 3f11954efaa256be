"""Camera and stereo-rig models (OpenCV conventions) and the stereo calibration file.

Pixel coordinates follow OpenCV: the centre of the top-left pixel is (0, 0).
``cam`` is the left camera's optical frame (x right, y down, z forward), ``cam2`` the
right one's; the extrinsics are OpenCV's: ``X_cam2 = R @ X_cam + T``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..geometry import make_T

# 12 fixed-point iterations leave < 1e-9 px for lens distortion of the usual size (the
# default 5 leave ~1e-4 px and more near the corners).
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 12, 1e-15)


def _undistort(uv: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    # OpenCV 4 names the iterative variant undistortPointsIter; OpenCV 5 folds it into
    # undistortPoints. Both iterate to _UNDISTORT_CRITERIA.
    if hasattr(cv2, "undistortPointsIter"):
        return cv2.undistortPointsIter(uv, K, dist, np.eye(3), np.eye(3), _UNDISTORT_CRITERIA)
    return cv2.undistortPoints(uv, K, dist, None, np.eye(3), np.eye(3), _UNDISTORT_CRITERIA)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera with OpenCV distortion.

    K : (3, 3) intrinsic matrix [px]
    dist : (n,) OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]])
    width, height : image size [px]
    """

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) [px]."""
        return (self.width, self.height)

    @property
    def f_px(self) -> float:
        """Mean focal length [px]."""
        return float((self.K[0, 0] + self.K[1, 1]) / 2)

    def project(self, P_cam: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of points P_cam (N, 3) in this camera's frame [m] (distortion applied)."""
        P_cam = np.asarray(P_cam, dtype=np.float64).reshape(-1, 3)
        uv, _ = cv2.projectPoints(P_cam, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of normalized image coordinates xy (N, 2) (x/z, y/z)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        P = np.column_stack([xy, np.ones(len(xy))])
        return self.project(P)

    def normalized(self, uv: np.ndarray) -> np.ndarray:
        """Undistorted normalized coordinates (N, 2) (x/z, y/z) of pixels uv (N, 2)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        if len(uv) == 0:
            return np.zeros((0, 2))
        return _undistort(uv, self.K, self.dist).reshape(-1, 2)

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """Unit viewing directions (N, 3) in this camera's frame through pixels uv (N, 2)."""
        xy = self.normalized(uv)
        d = np.column_stack([xy, np.ones(len(xy))])
        return d / np.linalg.norm(d, axis=1, keepdims=True)


@dataclass(frozen=True)
class StereoRig:
    """Two calibrated cameras. ``R``, ``T``: X_cam2 = R @ X_cam + T, T in metres."""

    left: Camera
    right: Camera
    R: np.ndarray
    T: np.ndarray
    rms_px: float = float("nan")
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def T_cam2_cam(self) -> np.ndarray:
        """(4, 4) pose of the left camera frame in the right camera frame."""
        return make_T(self.R, self.T)

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T))

    def camera(self, index: int) -> Camera:
        return self.left if index == 0 else self.right

    def projection_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """(3, 4) projection matrices of the left and right cameras in normalized
        (undistorted, K-free) coordinates, both referred to the left camera frame."""
        return np.hstack([np.eye(3), np.zeros((3, 1))]), np.hstack([self.R, self.T.reshape(3, 1)])

    def fundamental(self) -> np.ndarray:
        """(3, 3) fundamental matrix F (x2^T F x1 = 0) between undistorted pixels."""
        t = self.T
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        E = tx @ self.R
        return np.linalg.inv(self.right.K).T @ E @ np.linalg.inv(self.left.K)

    def essential(self) -> np.ndarray:
        """(3, 3) essential matrix E (x2^T E x1 = 0) between normalized coordinates."""
        t = self.T
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        return tx @ self.R


# ---------------------------------------------------------------------------- files
_NODES = ("image_width", "image_height", "K1", "D1", "K2", "D2", "R", "T")
#: optional nodes: the right camera's clock offset, the rolling shutter's line delay and the exposure [s]
_TIMING_NODES = ("time_offset_s", "line_delay_s", "exposure_s")


def save_stereo(rig: StereoRig, path: str | os.PathLike, comment: str | None = None, method: str = "chessboard") -> Path:
    """Write ``rig`` as OpenCV FileStorage YAML (nodes method, image_width, image_height, K1,
    D1, K2, D2, R, T [m], rms_px, and ``rig.extra``: e.g. time_offset_s, line_delay_s [s]),
    atomically. ``method``: how it was made ("chessboard": ``calibrate stereo``;
    "synthetic-truth": the synthetic rig's truth, the shipped file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix or '.yaml'}")
    fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise InputError(f"{path}: cannot write the stereo calibration")
    try:
        fs.write("format", "pbd-robot.stereo")
        fs.write("version", 1)
        fs.write("method", str(method))
        fs.write("image_width", int(rig.left.width))
        fs.write("image_height", int(rig.left.height))
        fs.write("K1", np.asarray(rig.left.K, np.float64))
        fs.write("D1", np.asarray(rig.left.dist, np.float64).reshape(1, -1))
        fs.write("K2", np.asarray(rig.right.K, np.float64))
        fs.write("D2", np.asarray(rig.right.dist, np.float64).reshape(1, -1))
        fs.write("R", np.asarray(rig.R, np.float64))
        fs.write("T", np.asarray(rig.T, np.float64).reshape(3, 1))
        fs.write("rms_px", float(rig.rms_px))
        for key, value in rig.extra.items():
            fs.write(key, value)
        if comment:
            fs.writeComment(comment)
    finally:
        fs.release()
    os.replace(tmp, path)
    return path


def load_stereo(path: str | os.PathLike) -> StereoRig:
    """Read a stereo calibration written by :func:`save_stereo` (or any OpenCV
    FileStorage file with the same nodes). Bad files raise :class:`InputError` naming
    the node and what was expected."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: stereo calibration not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:   # OpenCV's parser error can surface as either
        raise InputError(f"{path}: not a readable OpenCV FileStorage file ({str(e).strip().splitlines()[-1]})") from None
    if not fs.isOpened():
        raise InputError(f"{path}: not a readable OpenCV FileStorage file")
    try:
        def node(name: str):
            n = fs.getNode(name)
            if n.empty() or n.isNone():
                raise InputError(f"{path}: missing node {name!r} (a stereo calibration has {', '.join(_NODES)})")
            return n

        def matrix(name: str, shape: tuple[int, ...] | None = None, sizes: tuple[int, ...] = ()) -> np.ndarray:
            n = node(name)
            m = n.mat() if n.isMap() else None
            if m is None and n.isSeq():
                m = np.array([n.at(i).real() for i in range(n.size())])
            if m is None:
                raise InputError(f"{path}: node {name!r} must be a matrix")
            m = np.asarray(m, dtype=np.float64)
            if shape is not None and m.shape != shape:
                raise InputError(f"{path}: {name} must be {'x'.join(map(str, shape))}, got {'x'.join(map(str, m.shape))}")
            if sizes:
                m = m.reshape(-1)
                if m.size not in sizes:
                    raise InputError(f"{path}: {name} must have {' or '.join(map(str, sizes))} coefficients, got {m.size}")
            if not np.all(np.isfinite(m)):
                raise InputError(f"{path}: {name} contains NaN or infinite values")
            return m

        def integer(name: str) -> int:
            v = node(name).real()
            if not (v > 0 and float(v).is_integer()):
                raise InputError(f"{path}: {name} must be a positive integer, got {v}")
            return int(v)

        width, height = integer("image_width"), integer("image_height")
        K1, K2 = matrix("K1", (3, 3)), matrix("K2", (3, 3))
        D1, D2 = matrix("D1", sizes=(4, 5, 8, 12, 14)), matrix("D2", sizes=(4, 5, 8, 12, 14))
        R = matrix("R", (3, 3))
        T = matrix("T", sizes=(3,))
        rms_node = fs.getNode("rms_px")
        rms = float(rms_node.real()) if not rms_node.empty() else float("nan")
        extra = {}
        for name in _TIMING_NODES:          # optional: the temporal calibration (vision.timing)
            n = fs.getNode(name)
            if not n.empty():
                if not n.isReal() and not n.isInt():
                    raise InputError(f"{path}: {name} must be a number of seconds")
                extra[name] = float(n.real())
    finally:
        fs.release()
    for name, K in (("K1", K1), ("K2", K2)):
        if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
            raise InputError(f"{path}: {name} is not a camera matrix (needs fx, fy > 0 and last row 0 0 1)")
    if not (np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0):
        raise InputError(f"{path}: R is not a rotation matrix")
    baseline = float(np.linalg.norm(T))
    if not 1e-3 < baseline < 10.0:
        raise InputError(f"{path}: baseline |T| = {baseline:.4g} m is implausible; T must be in metres (expected 0.001..10)")
    rig = StereoRig(Camera(K1, D1, width, height), Camera(K2, D2, width, height), R, T, rms, extra)
    if extra:
        from .timing import CameraTiming
        try:
            CameraTiming.from_rig(rig)
        except InputError as e:
            raise InputError(f"{path}: {e}") from None
    return rig


class RayLookup:
    """Fast undistortion for a camera: the normalized coordinates of every pixel are
    computed once (exactly, as :meth:`Camera.normalized`) and sub-pixel positions are
    interpolated bilinearly (the map is smooth: error < 1e-4 px). Offers the same
    ``rays``/``normalized``/``project``/``f_px`` as :class:`Camera`, so detection can use either."""

    def __init__(self, camera: Camera):
        self.camera = camera
        u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
        xy = camera.normalized(np.column_stack([u.ravel(), v.ravel()]))
        self._map = xy.reshape(camera.height, camera.width, 2)
        self._map.setflags(write=False)

    @property
    def f_px(self) -> float:
        return self.camera.f_px

    def grid(self) -> np.ndarray:
        """(H, W, 2) undistorted normalized coordinates of every pixel centre (read-only)."""
        return self._map

    def project(self, P_cam: np.ndarray) -> np.ndarray:
        return self.camera.project(P_cam)

    def normalized(self, uv: np.ndarray) -> np.ndarray:
        # Bilinear in float64 (cv2.remap would quantise positions to 1/32 px).
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        u = np.clip(uv[:, 0], 0, self.camera.width - 1.000001)
        v = np.clip(uv[:, 1], 0, self.camera.height - 1.000001)
        u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
        a, b = (u - u0)[:, None], (v - v0)[:, None]
        m = self._map
        return ((1 - a) * (1 - b) * m[v0, u0] + a * (1 - b) * m[v0, u0 + 1]
                + (1 - a) * b * m[v0 + 1, u0] + a * b * m[v0 + 1, u0 + 1])

    def rays(self, uv: np.ndarray) -> np.ndarray:
        xy = self.normalized(uv)
        d = np.column_stack([xy, np.ones(len(xy))])
        return d / np.linalg.norm(d, axis=1, keepdims=True)

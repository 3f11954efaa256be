"""Calibration boards in images: chessboards (inner corners, sub-pixel) and ChArUco boards.

Chessboard frame: origin at the first inner corner, x along the rows of ``inner[0]``
corners, y along the columns, z = 0 on the board; corner (i, j) is at
``(i, j, 0) * square_m``. ChArUco frame: OpenCV's (origin at the board's outer corner).
Pixel coordinates follow OpenCV (centre of the top-left pixel at (0, 0)).
:mod:`.calibrate` calibrates stereo rigs from what these find.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3)
# Largest cornerSubPix half-window [px] and the fraction of the smallest corner spacing
# it may use: a window that reaches a neighbouring corner pulls the estimate towards
# it (on OpenCV's 640x480 samples an 11 px half-window moves corners by up to 6 px).
_SUBPIX_MAX_HALF = 11
_SUBPIX_SPACING_FRACTION = 0.3

#: A view of a board: (ids (M,) int indices into the board's points, uv (M, 2) pixels).
View = tuple[np.ndarray, np.ndarray]

# Fewest board points two images of a pair must share to be used (a homography and a
# pose need 4; a few more keep the pair's error estimate meaningful).
_MIN_COMMON_POINTS = 6


def _as_grey(image: np.ndarray, name: str) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] in (3, 4):
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if image.ndim != 2 or image.size == 0:
        raise InputError(f"{name}: expected a grey (H, W) or colour (H, W, 3) image, got shape {image.shape}")
    if image.dtype != np.uint8:
        if np.issubdtype(image.dtype, np.floating) and image.max(initial=0) <= 1.0:
            image = image * 255.0
        image = np.clip(image, 0, 255).astype(np.uint8)
    return image


def _check_inner(inner) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in inner)
    except (TypeError, ValueError):
        raise InputError(f"board inner corners must be two integers (columns, rows), got {inner!r}") from None
    if cols < 2 or rows < 2 or (cols, rows) != tuple(inner):
        raise InputError(f"board inner corners must be integers >= 2, got {inner!r}")
    return cols, rows


def _min_spacing_px(corners: np.ndarray, inner: tuple[int, int]) -> float:
    grid = corners.reshape(inner[1], inner[0], 2)
    along = np.linalg.norm(np.diff(grid, axis=1), axis=2)
    across = np.linalg.norm(np.diff(grid, axis=0), axis=2)
    return float(min(along.min(), across.min()))


def find_board(image: np.ndarray, inner: tuple[int, int] = (9, 6), subpix_half_window: int | None = None) -> np.ndarray | None:
    """Inner corners of a chessboard in ``image``, or None if the board is not found.

    image : (H, W) grey or (H, W, 3) BGR image
    inner : inner corners (columns, rows), e.g. (9, 6)
    subpix_half_window : ``cornerSubPix`` half-window [px]; default: 0.3 x the smallest
        corner spacing in the image, clipped to 2..11 (a window reaching the neighbouring
        corners biases the result)
    Returns (columns * rows, 2) float64 pixel coordinates, row by row, in OpenCV's
    pixel convention (centre of the top-left pixel at (0, 0)).
    """
    inner = _check_inner(inner)
    grey = _as_grey(image, "image")
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(grey, inner, flags=flags)
    if found:
        corners = corners.reshape(-1, 1, 2).astype(np.float32)
        half = subpix_half_window
        if half is None:
            spacing = _min_spacing_px(corners.reshape(-1, 2), inner)
            half = int(np.clip(round(_SUBPIX_SPACING_FRACTION * spacing), 2, _SUBPIX_MAX_HALF))
        corners = cv2.cornerSubPix(grey, corners, (int(half), int(half)), (-1, -1), _SUBPIX_CRITERIA)
        return corners.reshape(-1, 2).astype(np.float64)
    # The sector-based detector finds boards the classic one misses (blur, low
    # contrast) and is sub-pixel accurate on its own.
    found, corners = cv2.findChessboardCornersSB(
        grey, inner, flags=cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
    if found:
        return corners.reshape(-1, 2).astype(np.float64)
    return None


def board_points(inner: tuple[int, int], square_m: float) -> np.ndarray:
    """(columns * rows, 3) inner-corner positions in the board frame [m], in the order
    :func:`find_board` returns them."""
    cols, rows = _check_inner(inner)
    P = np.zeros((rows * cols, 3))
    P[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * float(square_m)
    return P


def _grid_orderings(inner: tuple[int, int]) -> list[np.ndarray]:
    """Index permutations that map the corner list onto itself under the board's
    symmetries: identity and 180 deg (and +-90 deg for square grids)."""
    cols, rows = inner
    idx = np.arange(cols * rows).reshape(rows, cols)
    out = [idx.ravel(), idx[::-1, ::-1].ravel()]
    if cols == rows:
        out += [np.rot90(idx, 1).ravel(), np.rot90(idx, -1).ravel()]
    return out


def align_board_order(reference: np.ndarray, corners: np.ndarray, inner: tuple[int, int]) -> np.ndarray:
    """``corners`` (N, 2) re-ordered so that they number the board as ``reference`` (N, 2)
    does. A chessboard looks the same turned by 180 deg, so two cameras can number it
    in opposite directions; the ordering whose row and column directions in the image
    agree best with the reference's is kept (for cameras of a stereo rig, which see the
    board the same way up)."""
    cols, rows = inner

    def directions(c):
        g = c.reshape(rows, cols, 2)
        u = (g[:, -1] - g[:, 0]).sum(axis=0)
        v = (g[-1, :] - g[0, :]).sum(axis=0)
        return u / (np.linalg.norm(u) + 1e-12), v / (np.linalg.norm(v) + 1e-12)

    ru, rv = directions(reference)
    best, best_score = corners, -np.inf
    for perm in _grid_orderings(inner):
        c = corners[perm]
        u, v = directions(c)
        score = float(u @ ru + v @ rv)
        if score > best_score:
            best, best_score = c, score
    return best


def _check_square(square_m, what: str = "square size") -> float:
    try:
        value = float(square_m)
    except (TypeError, ValueError):
        value = float("nan")
    if not (np.isfinite(value) and value > 0):
        raise InputError(f"{what} must be a positive number of metres, got {square_m!r}")
    return value


# ---------------------------------------------------------------------------- ChArUco
@dataclass(frozen=True)
class CharucoBoard:
    """A ChArUco board (OpenCV's ``cv2.aruco.CharucoBoard``).

    squares : number of chessboard squares (columns, rows)
    square_m, marker_m : square and marker side [m], marker_m < square_m
    dictionary : name of an OpenCV predefined dictionary, e.g. "DICT_5X5_100"
    legacy : the pre-4.6 layout of boards with an even number of rows (calib.io and
        other generators use it)
    Board points (ChArUco corners) are the inner chessboard corners, id = row * (columns - 1) + column.
    """

    squares: tuple[int, int]
    square_m: float
    marker_m: float
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    def __post_init__(self):
        cols, rows = _check_inner(self.squares)
        if cols < 3 or rows < 3:
            raise InputError(f"a ChArUco board needs at least 3x3 squares, got {cols}x{rows}")
        square = _check_square(self.square_m)
        marker = _check_square(self.marker_m, "marker size")
        if marker >= square:
            raise InputError(f"ChArUco marker size {marker * 1e3:g} mm must be smaller than the square size {square * 1e3:g} mm")
        if not isinstance(self.dictionary, str) or not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise InputError(f"unknown ArUco dictionary {self.dictionary!r} (expected an OpenCV name such as DICT_5X5_100)")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        needed = (cols * rows) // 2
        available = dictionary.bytesList.shape[0]
        if needed > available:
            raise InputError(f"a {cols}x{rows} ChArUco board needs {needed} markers, {self.dictionary} has {available}")

    def cv_board(self):
        """The OpenCV board object."""
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard(tuple(int(v) for v in self.squares), float(self.square_m), float(self.marker_m), dictionary)
        if self.legacy:
            board.setLegacyPattern(True)
        return board

    def points(self) -> np.ndarray:
        """(N, 3) ChArUco corner positions in the board frame [m], by id."""
        return np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def describe(self) -> str:
        return (f"ChArUco {self.squares[0]}x{self.squares[1]} squares, {self.square_m * 1e3:g} mm squares, "
                f"{self.marker_m * 1e3:g} mm {self.dictionary} markers")


def find_charuco(image: np.ndarray, board: CharucoBoard, detector=None, min_corners: int = _MIN_COMMON_POINTS) -> View | None:
    """ChArUco corners in ``image``: (ids (M,), uv (M, 2) [px]) or None if fewer than
    ``min_corners`` are found. ``detector``: a ``cv2.aruco.CharucoDetector`` for
    ``board`` to reuse across images (made here if None)."""
    grey = _as_grey(image, "image")
    if detector is None:
        detector = cv2.aruco.CharucoDetector(board.cv_board())
    corners, ids, _, _ = detector.detectBoard(grey)
    if ids is None or corners is None or len(ids) < min_corners:
        return None
    return np.asarray(ids, dtype=np.int64).reshape(-1), np.asarray(corners, dtype=np.float64).reshape(-1, 2)

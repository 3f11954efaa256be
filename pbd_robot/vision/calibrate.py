"""Stereo calibration from chessboard or ChArUco image pairs (OpenCV conventions).

Pipeline, each step a plain function:

1. :func:`~pbd_robot.vision.images.read_grey` / :func:`~pbd_robot.vision.boards.find_board`
   -- load an image, find the chessboard's inner corners (classic detector +
   ``cornerSubPix`` with a window sized to the board's square size in the image, falling
   back to ``findChessboardCornersSB``); :func:`~pbd_robot.vision.boards.find_charuco`
   for ChArUco boards (any subset of the corners);
2. :func:`calibrate_stereo_views` -- mono ``calibrateCamera`` per camera (with
   iterative rejection of outlier views), then ``stereoCalibrate`` with
   ``CALIB_FIX_INTRINSIC``, iterative rejection of outlier pairs, both cameras
   recalibrated without the dropped pairs, then (by default) a joint refinement of
   everything (``CALIB_USE_INTRINSIC_GUESS``); :func:`calibrate_stereo_corners` feeds it
   whole chessboards;
3. :func:`calibrate_stereo` / :func:`calibrate_stereo_charuco` -- both steps from images.

The result is a :class:`StereoCalibration`: the :class:`~pbd_robot.vision.camera.StereoRig`
(``X_cam2 = R @ X_cam + T``, T in metres) plus every figure needed to judge it: per-pair
RMS reprojection errors [px], which pairs were used, which were dropped and why, and
the mono RMS of each camera.

Chessboard frame: origin at the first inner corner, x along the rows of ``inner[0]``
corners, y along the columns, z = 0 on the board; corner (i, j) is at
``(i, j, 0) * square_m``. ChArUco frame: OpenCV's (origin at the board's outer corner).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Callable, Sequence, Union

import cv2
import numpy as np

from ..errors import CalibrationError, InputError
from .boards import (_MIN_COMMON_POINTS, CharucoBoard, View, _as_grey, _check_inner, _check_square, align_board_order,
                     board_points, find_board, find_charuco)
from .camera import Camera, StereoRig
from .images import read_grey

ImageLike = Union[str, os.PathLike, np.ndarray]
#: ``progress(done, total, what)``, called after each image is processed.
ProgressFn = Callable[[int, int, str], None]

_CALIB_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)
# A joint refinement that moves a focal length or the principal point by more than this
# fraction of the image size has wandered off (too few or too similar views): not kept.
_MAX_REFINE_DRIFT = 0.02


# ---------------------------------------------------------------------------- results
@dataclass(frozen=True)
class PairResult:
    """One image pair and what calibration made of it.

    index : position of the pair in the input lists (0-based)
    left_name, right_name : file names (or ``left[i]``/``right[i]`` for arrays)
    found_left, found_right : whether the board was found in each image
    used : whether the pair is part of the final stereo calibration
    rms_px : stereo RMS reprojection error of the pair over both images [px], from the
        last stereo solve the pair took part in (NaN if it never did)
    left_rms_px, right_rms_px : the same per image [px]
    reason : why the pair was dropped ("" if used)
    n_points : board points seen in both images (0 where the board was not found in both)
    """

    index: int
    left_name: str
    right_name: str
    found_left: bool
    found_right: bool
    used: bool
    rms_px: float
    left_rms_px: float
    right_rms_px: float
    reason: str = ""
    n_points: int = 0


@dataclass(frozen=True)
class StereoCalibration:
    """Result of :func:`calibrate_stereo`.

    rig : the calibrated stereo rig (``rig.rms_px`` is the final stereo RMS [px])
    pairs : one :class:`PairResult` per input pair, in input order
    mono_rms_px : (left, right) RMS reprojection error of the mono calibrations [px]
    board : what board it was calibrated with (type, size, square size)
    refined : True if the final step refined intrinsics and extrinsics jointly (False:
        intrinsics are the mono calibrations', only R, T were solved for)
    warnings : things an operator should know (e.g. outliers kept to keep enough pairs)
    """

    rig: StereoRig
    pairs: tuple[PairResult, ...]
    mono_rms_px: tuple[float, float]
    board: str
    refined: bool = False
    warnings: tuple[str, ...] = ()

    @property
    def rms_px(self) -> float:
        """Final stereo RMS reprojection error [px]."""
        return float(self.rig.rms_px)

    @property
    def baseline_m(self) -> float:
        """Distance between the two optical centres [m]."""
        return self.rig.baseline_m

    @property
    def used(self) -> tuple[int, ...]:
        """Indices of the pairs in the final calibration."""
        return tuple(p.index for p in self.pairs if p.used)

    @property
    def dropped(self) -> tuple[PairResult, ...]:
        """Pairs left out, each with its reason."""
        return tuple(p for p in self.pairs if not p.used)


# ---------------------------------------------------------------------------- calibration
def _per_view_rms(obj, img, rvecs, tvecs, K, dist) -> np.ndarray:
    out = []
    for P, uv, r, t in zip(obj, img, rvecs, tvecs):
        proj, _ = cv2.projectPoints(P, r, t, K, dist)
        out.append(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - uv.reshape(-1, 2)) ** 2, axis=1))))
    return np.asarray(out)


def _intrinsics_drift(K_new: np.ndarray, K_old: np.ndarray, size: tuple[int, int]) -> float:
    """Largest change of fx, fy, cx, cy as a fraction of the image width/height."""
    w, h = size
    return float(max(abs(K_new[0, 0] - K_old[0, 0]) / w, abs(K_new[1, 1] - K_old[1, 1]) / h,
                     abs(K_new[0, 2] - K_old[0, 2]) / w, abs(K_new[1, 2] - K_old[1, 2]) / h))


def _outlier(errors: np.ndarray, factor: float, floor_px: float) -> tuple[int, float, float] | None:
    """(index, threshold, median) of the worst error if it is an outlier, else None."""
    med = float(np.median(errors))
    threshold = max(factor * med, floor_px)
    worst = int(np.argmax(errors))
    return (worst, threshold, med) if errors[worst] > threshold else None


def _calibrate_mono(obj_pts: dict, img_pts: dict, views: list[int], size, label: str, min_views: int,
                    outlier_factor: float, outlier_floor_px: float, flags: int):
    """Mono calibration with iterative outlier-view rejection.
    obj_pts, img_pts : view index -> (M, 3) board points [m], (M, 2) pixels
    Returns (rms, K, dist, kept views, {view: reason})."""
    views = list(views)
    dropped: dict[int, str] = {}
    if len(views) < 3:
        raise CalibrationError(f"{label} camera: the board was found in only {len(views)} images, need at least 3")
    while True:
        try:
            rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
                [obj_pts[i].astype(np.float32) for i in views], [img_pts[i].astype(np.float32) for i in views],
                size, None, None, flags=flags, criteria=_CALIB_CRITERIA)
        except cv2.error as e:
            raise CalibrationError(f"{label} camera: calibrateCamera failed on {len(views)} views "
                                   f"({str(e).strip().splitlines()[-1]})") from None
        errors = _per_view_rms([obj_pts[i] for i in views], [img_pts[i] for i in views], rvecs, tvecs, K, dist)
        hit = _outlier(errors, outlier_factor, outlier_floor_px)
        if hit is None or len(views) <= min_views:
            return float(rms), K, dist.reshape(-1), views, dropped
        worst, threshold, med = hit
        dropped[views[worst]] = (f"{label} image: mono reprojection error {errors[worst]:.2f} px "
                                 f"> {threshold:.2f} px (max of {outlier_factor:g} x median {med:.2f} px, {outlier_floor_px:g} px)")
        del views[worst]


def _stereo(obj, img1, img2, K1, D1, K2, D2, size, flags):
    """stereoCalibrate; returns (rms, K1, D1, K2, D2, R, T, per-view errors (n, 2))."""
    try:
        out = cv2.stereoCalibrateExtended(
            [o.astype(np.float32) for o in obj], [p.astype(np.float32) for p in img1],
            [p.astype(np.float32) for p in img2], K1.copy(), D1.copy(), K2.copy(), D2.copy(), size,
            None, None, flags=flags, criteria=_CALIB_CRITERIA)
    except cv2.error as e:
        raise CalibrationError(f"stereoCalibrate failed on {len(obj)} pairs ({str(e).strip().splitlines()[-1]})") from None
    rms, K1, D1, K2, D2, R, T = out[:7]
    per_view = np.asarray(out[-1], dtype=np.float64).reshape(len(obj), 2)
    return float(rms), K1, D1.reshape(-1), K2, D2.reshape(-1), R, T.reshape(3), per_view


def _check_options(min_pairs: int, outlier_factor: float, outlier_floor_px: float) -> None:
    if int(min_pairs) != min_pairs or min_pairs < 3:
        raise InputError(f"min_pairs must be an integer >= 3, got {min_pairs!r}")
    if not outlier_factor > 1.0:
        raise InputError(f"outlier_factor must be > 1, got {outlier_factor!r}")
    if not outlier_floor_px >= 0.0:
        raise InputError(f"outlier_floor_px must be >= 0, got {outlier_floor_px!r}")


def calibrate_stereo_corners(
    corners_left: Sequence[np.ndarray | None],
    corners_right: Sequence[np.ndarray | None],
    image_size: tuple[int, int],
    inner: tuple[int, int],
    square_m: float,
    *,
    names: Sequence[tuple[str, str]] | None = None,
    **options,
) -> StereoCalibration:
    """Stereo calibration from detected chessboard corners.

    corners_left, corners_right : per pair, (N, 2) inner corners [px] as from
        :func:`find_board` (N = columns * rows), or None where the board was not found
    image_size : (width, height) [px] of every image
    inner : inner corners (columns, rows); square_m : square size [m], > 0
    names : per pair (left name, right name) for reports; default ``left[i]``/``right[i]``
    options : see :func:`calibrate_stereo_views` (min_pairs, outlier_factor,
        outlier_floor_px, refine, mono_flags)
    """
    inner = _check_inner(inner)
    square_m = _check_square(square_m)
    n_pts = inner[0] * inner[1]
    if len(corners_left) != len(corners_right):
        raise InputError(f"{len(corners_left)} left and {len(corners_right)} right views: expected the same number (one pair each)")
    n = len(corners_left)
    names = _pair_names(names, n)

    def check(c, name):
        if c is None:
            return None
        c = np.asarray(c, dtype=np.float64)
        if c.shape != (n_pts, 2) or not np.all(np.isfinite(c)):
            raise InputError(f"{name}: expected {n_pts}x2 finite corners for a {inner[0]}x{inner[1]} board, got shape {c.shape}")
        return c

    cl = [check(c, names[i][0]) for i, c in enumerate(corners_left)]
    cr = [check(c, names[i][1]) for i, c in enumerate(corners_right)]
    # Right corners numbered as the left ones (the board may be numbered from the other end).
    cr = [align_board_order(a, b, inner) if a is not None and b is not None else b for a, b in zip(cl, cr)]
    ids = np.arange(n_pts)
    return calibrate_stereo_views(
        [None if c is None else (ids, c) for c in cl], [None if c is None else (ids, c) for c in cr],
        image_size, board_points(inner, square_m), names=names,
        board=f"chessboard {inner[0]}x{inner[1]} inner corners, {square_m * 1e3:g} mm squares", **options)


def _pair_names(names, n: int) -> list[tuple[str, str]]:
    if names is None:
        return [(f"left[{i}]", f"right[{i}]") for i in range(n)]
    names = [tuple(map(str, pair)) for pair in names]
    if len(names) != n:
        raise InputError(f"{len(names)} pair names for {n} pairs")
    return names


def _spans_board(P_board: np.ndarray) -> bool:
    """True if board points (M, 3) are not (nearly) on one line: a pose from a line of
    points is undetermined, and one such view makes calibrateCamera fail."""
    if len(P_board) < _MIN_COMMON_POINTS:
        return False
    s = np.linalg.svd(P_board[:, :2] - P_board[:, :2].mean(axis=0), compute_uv=False)
    return bool(s[1] > 0.05 * s[0])


def calibrate_stereo_views(
    views_left: Sequence[View | None],
    views_right: Sequence[View | None],
    image_size: tuple[int, int],
    board_points_m: np.ndarray,
    *,
    names: Sequence[tuple[str, str]] | None = None,
    board: str = "board",
    min_pairs: int = 5,
    outlier_factor: float = 3.0,
    outlier_floor_px: float = 0.5,
    refine: bool = True,
    mono_flags: int = 0,
) -> StereoCalibration:
    """Stereo calibration from board views that may show only part of the board (ChArUco).

    views_left, views_right : per pair, (ids (M,), uv (M, 2) [px]) or None where the
        board was not found; ``ids`` index ``board_points_m``. A pair is calibrated on
        the points both images show.
    image_size : (width, height) [px] of every image
    board_points_m : (N, 3) board points in the board frame [m] (z = 0)
    names : per pair (left name, right name) for reports
    board : description of the board for reports
    min_pairs : fewest pairs to calibrate from; outliers are not dropped below it
    outlier_factor, outlier_floor_px : a view/pair is an outlier if its RMS error exceeds
        max(outlier_factor x median, outlier_floor_px); the worst is dropped, the rest
        recalibrated, until none is left. Both cameras are calibrated again without the
        pairs the stereo step dropped (which of their images is wrong is unknown).
    refine : after the fixed-intrinsics solve, refine intrinsics and extrinsics jointly
        (``CALIB_USE_INTRINSIC_GUESS``); kept only if it lowers the RMS and moves no
        focal length or principal point by more than 2 % of the image size. On noisy
        synthetic corners it cuts the rotation error about threefold (errors of the mono
        principal points otherwise go into R); on OpenCV's sample pairs it changes the
        RMS by -0.001 px and the baseline by -0.02 mm.
    mono_flags : extra ``cv2.CALIB_*`` flags for the mono calibrations
    """
    _check_options(min_pairs, outlier_factor, outlier_floor_px)
    P_board = np.asarray(board_points_m, dtype=np.float64)
    if P_board.ndim != 2 or P_board.shape[1] != 3 or len(P_board) < 4:
        raise InputError(f"board points must be (N, 3) with N >= 4, got shape {P_board.shape}")
    if len(views_left) != len(views_right):
        raise InputError(f"{len(views_left)} left and {len(views_right)} right views: expected the same number (one pair each)")
    n = len(views_left)
    names = _pair_names(names, n)
    try:
        width, height = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise InputError(f"image size must be (width, height) in pixels, got {image_size!r}") from None
    if width <= 0 or height <= 0:
        raise InputError(f"image size must be positive, got {width}x{height}")
    size = (width, height)

    def check(view, name):
        if view is None:
            return None
        ids, uv = np.asarray(view[0]).astype(np.int64).reshape(-1), np.asarray(view[1], dtype=np.float64)
        if uv.shape != (len(ids), 2) or not np.all(np.isfinite(uv)):
            raise InputError(f"{name}: expected {len(ids)}x2 finite pixel coordinates for {len(ids)} board points, got shape {uv.shape}")
        if ids.size and (ids.min() < 0 or ids.max() >= len(P_board) or len(np.unique(ids)) != len(ids)):
            raise InputError(f"{name}: board point ids must be distinct and in 0..{len(P_board) - 1}")
        return ids, uv

    vl = [check(v, names[i][0]) for i, v in enumerate(views_left)]
    vr = [check(v, names[i][1]) for i, v in enumerate(views_right)]

    reasons: dict[int, str] = {}
    common: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # pair -> (points, uv left, uv right)
    for i in range(n):
        missing = [side for side, v in (("left", vl[i]), ("right", vr[i])) if v is None]
        if missing:
            reasons[i] = f"board not found in {' and '.join(missing)} image"
            continue
        shared, il, ir = np.intersect1d(vl[i][0], vr[i][0], assume_unique=True, return_indices=True)
        if len(shared) < _MIN_COMMON_POINTS:
            reasons[i] = f"only {len(shared)} board points seen in both images, need {_MIN_COMMON_POINTS}"
            continue
        if not _spans_board(P_board[shared]):
            reasons[i] = f"the {len(shared)} board points seen in both images lie on one line"
            continue
        common[i] = (P_board[shared], vl[i][1][il], vr[i][1][ir])
    both = sorted(common)
    if len(both) < min_pairs:
        raise CalibrationError(f"only {len(both)} of {n} pairs show the {board} in both images, "
                               f"need at least {min_pairs}" + _failure_summary(names, vl, vr, reasons))

    def mono_calibrations(exclude: set[int]):
        out = {}
        for label, views in (("left", vl), ("right", vr)):
            usable = [i for i in range(n) if views[i] is not None and i not in exclude and _spans_board(P_board[views[i][0]])]
            obj = {i: P_board[views[i][0]] for i in usable}
            img = {i: views[i][1] for i in usable}
            rms, K, D, _, dropped = _calibrate_mono(obj, img, usable, size, label, min_pairs,
                                                    outlier_factor, outlier_floor_px, mono_flags)
            out[label] = (rms, K, D)
            for i, why in dropped.items():
                if i in common:
                    reasons.setdefault(i, why)
        return out

    mono = mono_calibrations(set())
    used = [i for i in both if i not in reasons]
    if len(used) < min_pairs:
        raise CalibrationError(f"only {len(used)} pairs left after dropping mono outliers, need at least {min_pairs}")

    errors: dict[int, np.ndarray] = {}
    warnings: list[str] = []

    def stereo(K1, D1, K2, D2, flags):
        result = _stereo([common[i][0] for i in used], [common[i][1] for i in used], [common[i][2] for i in used],
                         K1, D1, K2, D2, size, flags)
        for k, i in enumerate(used):
            errors[i] = result[-1][k]
        return result

    (_, K1, D1), (_, K2, D2) = mono["left"], mono["right"]
    stereo_dropped: set[int] = set()
    while True:
        rms, _, _, _, _, R, T, per_view = stereo(K1, D1, K2, D2, cv2.CALIB_FIX_INTRINSIC)
        pair_rms = np.sqrt(np.mean(per_view ** 2, axis=1))
        hit = _outlier(pair_rms, outlier_factor, outlier_floor_px)
        if hit is None:
            break
        worst, threshold, med = hit
        i = used[worst]
        if len(used) <= min_pairs:
            warnings.append(f"pair {i + 1} ({names[i][0]}, {names[i][1]}): stereo reprojection error "
                            f"{pair_rms[worst]:.2f} px is an outlier but kept, to keep {min_pairs} pairs")
            break
        reasons[i] = (f"stereo reprojection error {pair_rms[worst]:.2f} px > {threshold:.2f} px "
                      f"(max of {outlier_factor:g} x median {med:.2f} px, {outlier_floor_px:g} px)")
        stereo_dropped.add(i)
        del used[worst]
    if stereo_dropped:
        # Which image of a dropped pair is wrong is unknown: calibrate both cameras again
        # without either, then the extrinsics.
        mono = mono_calibrations(stereo_dropped)
        (_, K1, D1), (_, K2, D2) = mono["left"], mono["right"]
        rms, _, _, _, _, R, T, _ = stereo(K1, D1, K2, D2, cv2.CALIB_FIX_INTRINSIC)

    refined = False
    if refine:
        fixed = (rms, K1, D1, K2, D2, R, T, {i: errors[i] for i in used})
        rms_j, K1_j, D1_j, K2_j, D2_j, R_j, T_j, _ = stereo(K1, D1, K2, D2, cv2.CALIB_USE_INTRINSIC_GUESS)
        drift = max(_intrinsics_drift(K1_j, K1, size), _intrinsics_drift(K2_j, K2, size))
        if rms_j <= rms + 1e-9 and drift <= _MAX_REFINE_DRIFT:
            rms, K1, D1, K2, D2, R, T, refined = rms_j, K1_j, D1_j, K2_j, D2_j, R_j, T_j, True
        else:
            errors.update(fixed[-1])
            warnings.append(f"joint refinement not kept (RMS {rms_j:.3f} px vs {rms:.3f} px, intrinsics moved by "
                            f"{100 * drift:.1f} % of the image size); intrinsics are the mono calibrations'")
            rms, K1, D1, K2, D2, R, T = fixed[:7]

    rig = StereoRig(Camera(np.asarray(K1, np.float64), np.asarray(D1, np.float64).reshape(-1), width, height),
                    Camera(np.asarray(K2, np.float64), np.asarray(D2, np.float64).reshape(-1), width, height),
                    np.asarray(R, np.float64), np.asarray(T, np.float64).reshape(3), float(rms))
    nan = float("nan")
    pairs = []
    for i in range(n):
        e = errors.get(i)
        pairs.append(PairResult(
            index=i, left_name=names[i][0], right_name=names[i][1],
            found_left=vl[i] is not None, found_right=vr[i] is not None, used=i in used,
            rms_px=float(np.sqrt(np.mean(e ** 2))) if e is not None else nan,
            left_rms_px=float(e[0]) if e is not None else nan, right_rms_px=float(e[1]) if e is not None else nan,
            reason=reasons.get(i, ""), n_points=len(common[i][0]) if i in common else 0))
    return StereoCalibration(rig=rig, pairs=tuple(pairs), mono_rms_px=(mono["left"][0], mono["right"][0]),
                             board=board, refined=refined, warnings=tuple(warnings))


def _failure_summary(names, vl, vr, reasons, limit: int = 6) -> str:
    not_found = [names[i][k] for i in range(len(names)) for k, v in ((0, vl[i]), (1, vr[i])) if v is None]
    other = [f"pair {i + 1} ({names[i][0]}, {names[i][1]}): {r}" for i, r in reasons.items()
             if vl[i] is not None and vr[i] is not None]
    parts = []
    if not_found:
        shown = ", ".join(not_found[:limit]) + (f" and {len(not_found) - limit} more" if len(not_found) > limit else "")
        parts.append(f"board not found in {shown}")
    if other:
        parts.append("; ".join(other[:limit]) + (f" and {len(other) - limit} more" if len(other) > limit else ""))
    return f" ({'; '.join(parts)})" if parts else ""


# ---------------------------------------------------------------------------- from images
def _image_name(image: ImageLike, side: str, i: int) -> str:
    return str(image) if isinstance(image, (str, os.PathLike)) else f"{side}[{i}]"


def _detect_pairs(left_images, right_images, detect, progress):
    """Run ``detect(grey)`` on every image. Returns (left results, right results, names, (w, h))."""
    left_images, right_images = list(left_images), list(right_images)
    if len(left_images) != len(right_images):
        raise InputError(f"{len(left_images)} left images and {len(right_images)} right images: "
                         "expected the same number (one pair each)")
    if not left_images:
        raise InputError("no image pairs given")
    n = len(left_images)
    names = [(_image_name(a, "left", i), _image_name(b, "right", i)) for i, (a, b) in enumerate(zip(left_images, right_images))]
    found: dict[str, list] = {"left": [], "right": []}
    size = first = None
    done = 0
    for i in range(n):
        for k, (side, images) in enumerate((("left", left_images), ("right", right_images))):
            image, name = images[i], names[i][k]
            grey = read_grey(image) if isinstance(image, (str, os.PathLike)) else _as_grey(image, name)
            h, w = grey.shape
            if size is None:
                size, first = (w, h), name
            elif (w, h) != size:
                raise InputError(f"{name}: image is {w}x{h}, expected {size[0]}x{size[1]} like {first} "
                                 "(all images must come from the same two cameras at the same resolution)")
            found[side].append(detect(grey))
            done += 1
            if progress is not None:
                progress(done, 2 * n, name)
    return found["left"], found["right"], names, size


def calibrate_stereo(
    left_images: Sequence[ImageLike],
    right_images: Sequence[ImageLike],
    inner: tuple[int, int],
    square_m: float,
    *,
    subpix_half_window: int | None = None,
    progress: ProgressFn | None = None,
    **options,
) -> StereoCalibration:
    """Calibrate a stereo rig from chessboard image pairs.

    left_images, right_images : equally long sequences of image paths or arrays
        ((H, W) grey / (H, W, 3) BGR), paired in order; all images the same size
    inner : inner corners (columns, rows), e.g. (9, 6)
    square_m : square size [m], > 0
    subpix_half_window : see :func:`find_board`
    progress : optional ``progress(done, total, what)`` callback, once per image
    options : see :func:`calibrate_stereo_views` (min_pairs, outlier_factor,
        outlier_floor_px, refine, mono_flags)
    Raises :class:`InputError` for unreadable images, different sizes, unequal counts or
    a bad square size, :class:`CalibrationError` if too few pairs are usable.
    """
    inner = _check_inner(inner)
    square_m = _check_square(square_m)
    _check_options(options.get("min_pairs", 5), options.get("outlier_factor", 3.0), options.get("outlier_floor_px", 0.5))
    cl, cr, names, size = _detect_pairs(left_images, right_images,
                                        lambda grey: find_board(grey, inner, subpix_half_window), progress)
    return calibrate_stereo_corners(cl, cr, size, inner, square_m, names=names, **options)


def calibrate_stereo_charuco(
    left_images: Sequence[ImageLike],
    right_images: Sequence[ImageLike],
    board: CharucoBoard,
    *,
    progress: ProgressFn | None = None,
    **options,
) -> StereoCalibration:
    """As :func:`calibrate_stereo`, from ChArUco board image pairs (the board may be
    partly out of view or occluded; each pair is calibrated on the corners both images
    show). ``options``: see :func:`calibrate_stereo_views`."""
    _check_options(options.get("min_pairs", 5), options.get("outlier_factor", 3.0), options.get("outlier_floor_px", 0.5))
    detector = cv2.aruco.CharucoDetector(board.cv_board())
    vl, vr, names, size = _detect_pairs(left_images, right_images, lambda grey: find_charuco(grey, board, detector), progress)
    return calibrate_stereo_views(vl, vr, size, board.points(), names=names, board=board.describe(), **options)

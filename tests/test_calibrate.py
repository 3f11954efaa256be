"""Stereo calibration: OpenCV's sample pairs (external reference figures in
tests/data/opencv_stereo/README_PROVENANCE_AND_EXPECTED.txt), synthetic ground truth
with noise, outlier pairs, and bad input through the CLI."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from pbd_robot.cli import main
from pbd_robot.errors import CalibrationError, InputError
from pbd_robot.geometry import make_T, random_rotation, rotation_angle
from pbd_robot.vision.boards import align_board_order, board_points, find_board
from pbd_robot.vision.calibrate import calibrate_stereo, calibrate_stereo_corners
from pbd_robot.vision.images import read_grey
from pbd_robot.vision.camera import Camera, StereoRig, load_stereo

DATA = Path(__file__).parent / "data" / "opencv_stereo"
INNER = (9, 6)
SQUARE_M = 0.025


def _pairs():
    left = sorted(DATA.glob("left*.jpg"))
    right = sorted(DATA.glob("right*.jpg"))
    assert len(left) == len(right) == 13
    return left, right


@pytest.fixture(scope="module")
def opencv_corners():
    """Detected corners of the 13 OpenCV pairs: (left list, right list, names, size)."""
    left, right = _pairs()
    cl = [find_board(read_grey(p), INNER) for p in left]
    cr = [find_board(read_grey(p), INNER) for p in right]
    names = [(str(a), str(b)) for a, b in zip(left, right)]
    return cl, cr, names, (640, 480)


@pytest.fixture(scope="module")
def opencv_calibration():
    left, right = _pairs()
    return calibrate_stereo(left, right, INNER, SQUARE_M)


# ------------------------------------------------------------------ OpenCV sample pairs
def test_opencv_pairs_rms_and_baseline(opencv_calibration):
    c = opencv_calibration
    assert len(c.pairs) == 13
    assert all(p.found_left and p.found_right for p in c.pairs)
    assert c.rms_px <= 0.5
    assert abs(c.baseline_m * 1e3 - 83.6) <= 1.0
    # The rig is a side-by-side pair: the right camera is 83 mm to the left camera's +x.
    assert c.rig.T[0] < -0.08 and abs(c.rig.T[1]) < 0.005 and abs(c.rig.T[2]) < 0.005
    assert np.degrees(rotation_angle(c.rig.R)) < 1.0
    # Focal lengths within 1 % of OpenCV's own left_intrinsics.yml (fx = 535.9 px).
    assert abs(c.rig.left.K[0, 0] - 535.9) < 5.4
    assert max(c.mono_rms_px) <= 0.5
    used = [p for p in c.pairs if p.used]
    assert len(used) >= 12
    assert all(0 < p.rms_px <= 0.5 for p in used)


def test_opencv_reference_settings_reproduce_reference(opencv_corners):
    """OpenCV's tutorial settings (cornerSubPix half-window 11, no rejection) give the
    reference RMS 0.447 px and |T| 83.6 mm; with outlier rejection the pair whose small
    squares the 11 px window cannot resolve (left02/right02) is dropped and named."""
    left, right = _pairs()
    cl = [find_board(read_grey(p), INNER, subpix_half_window=11) for p in left]
    cr = [find_board(read_grey(p), INNER, subpix_half_window=11) for p in right]
    names = [(str(a), str(b)) for a, b in zip(left, right)]
    ref = calibrate_stereo_corners(cl, cr, (640, 480), INNER, SQUARE_M, names=names, outlier_floor_px=100.0,
                                   refine=False)
    assert abs(ref.rms_px - 0.447) < 0.005
    assert abs(ref.baseline_m * 1e3 - 83.6) < 0.1
    assert not ref.dropped
    robust = calibrate_stereo_corners(cl, cr, (640, 480), INNER, SQUARE_M, names=names, refine=False)
    dropped = {Path(p.right_name).name: p.reason for p in robust.dropped}
    assert "right02.jpg" in dropped and "reprojection error" in dropped["right02.jpg"]
    assert robust.rms_px < ref.rms_px


def test_joint_refinement_does_not_make_opencv_figures_worse(opencv_corners, opencv_calibration):
    cl, cr, names, size = opencv_corners
    fixed = calibrate_stereo_corners(cl, cr, size, INNER, SQUARE_M, names=names, refine=False)
    refined = opencv_calibration  # the default
    assert refined.refined and not fixed.refined
    assert fixed.rms_px <= 0.5 and abs(fixed.baseline_m * 1e3 - 83.6) <= 1.0
    assert refined.rms_px <= fixed.rms_px + 1e-9
    assert abs(refined.baseline_m - fixed.baseline_m) < 0.2e-3
    assert abs(refined.rig.left.f_px - fixed.rig.left.f_px) / fixed.rig.left.f_px < 0.005
    assert np.degrees(rotation_angle(refined.rig.R.T @ fixed.rig.R)) < 0.1
    assert not np.allclose(refined.rig.left.K, fixed.rig.left.K)  # the refinement did refine


def test_swapped_right_image_is_dropped_and_named(tmp_path, opencv_calibration):
    left, right = _pairs()
    right = list(right)
    right[4] = right[7]  # pair 5 gets pair 8's right image: both boards are found, the pair is wrong
    c = calibrate_stereo(left, right, INNER, SQUARE_M)
    assert [p.index for p in c.dropped] == [4]
    bad = c.dropped[0]
    assert bad.left_name.endswith("left05.jpg") and bad.right_name.endswith("right08.jpg")
    assert "stereo reprojection error" in bad.reason and bad.rms_px > 5.0
    assert c.rms_px <= 0.5
    assert abs(c.baseline_m - opencv_calibration.baseline_m) < 0.5e-3


def test_perturbed_corners_are_dropped(opencv_corners, rng):
    cl, cr, names, size = opencv_corners
    cr = list(cr)
    cr[2] = cr[2] + rng.normal(0.0, 2.0, cr[2].shape)  # 2 px noise on one image's corners
    c = calibrate_stereo_corners(cl, cr, size, INNER, SQUARE_M, names=names)
    assert [p.index for p in c.dropped] == [2]
    assert "right image" in c.dropped[0].reason or "stereo" in c.dropped[0].reason
    assert c.rms_px <= 0.5 and abs(c.baseline_m * 1e3 - 83.6) <= 1.0


def test_board_missing_in_one_image_is_reported(opencv_corners):
    cl, cr, names, size = opencv_corners
    cl = list(cl)
    cl[0] = None
    c = calibrate_stereo_corners(cl, cr, size, INNER, SQUARE_M, names=names)
    assert not c.pairs[0].used and not c.pairs[0].found_left and c.pairs[0].found_right
    assert c.pairs[0].reason == "board not found in left image"
    assert 0 not in c.used and len(c.used) >= 11


def test_partial_views_use_the_common_points(opencv_corners):
    from pbd_robot.vision.calibrate import calibrate_stereo_views

    cl, cr, names, size = opencv_corners
    ids = np.arange(54)
    vl = [(ids, c) for c in cl]
    vr = [(ids, c) for c in cr]
    vr[0] = (ids[:9], cr[0][:9])            # one row only: no pose from it
    vr[1] = (ids[27:], cr[1][27:])          # the lower half: fine
    vl[2] = (ids[::2], cl[2][::2])          # every other point, shuffled order
    perm = np.random.default_rng(3).permutation(len(vl[2][0]))
    vl[2] = (vl[2][0][perm], vl[2][1][perm])
    c = calibrate_stereo_views(vl, vr, size, board_points(INNER, SQUARE_M), names=names)
    assert not c.pairs[0].used and "lie on one line" in c.pairs[0].reason
    assert c.pairs[1].used and c.pairs[1].n_points == 27
    assert c.pairs[2].used and c.pairs[2].n_points == 27 and c.pairs[2].rms_px < 0.5
    assert c.rms_px <= 0.5 and abs(c.baseline_m * 1e3 - 83.6) <= 1.0


def test_too_few_pairs_names_them(opencv_corners):
    cl, cr, names, size = opencv_corners
    cl = [c if i < 4 else None for i, c in enumerate(cl)]
    with pytest.raises(CalibrationError, match=r"only 4 of 13 pairs.*need at least 5.*left05\.jpg"):
        calibrate_stereo_corners(cl, cr, size, INNER, SQUARE_M, names=names)


# ------------------------------------------------------------------ detection
def test_find_board_none_on_blank_and_order_alignment(opencv_corners):
    assert find_board(np.full((480, 640), 128, np.uint8), INNER) is None
    cl, cr, _, _ = opencv_corners
    c = cl[0]
    assert c.shape == (54, 2) and c.dtype == np.float64
    # Numbered from the other end (as the detectors may do), re-aligned to the reference.
    assert np.array_equal(align_board_order(c, c[::-1], INNER), c)
    assert np.array_equal(align_board_order(cr[0], cr[0][::-1], INNER), cr[0])
    # A colour image gives the same corners as the grey one.
    grey = read_grey(DATA / "left01.jpg")
    colour = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    assert np.allclose(find_board(colour, INNER), c, atol=1e-6)


# ------------------------------------------------------------------ synthetic ground truth (corners)
def _synthetic_rig():
    K1 = np.array([[1400.0, 0, 965.0], [0, 1398.0, 538.0], [0, 0, 1]])
    K2 = np.array([[1410.0, 0, 950.0], [0, 1409.0, 545.0], [0, 0, 1]])
    D1 = np.array([-0.12, 0.08, 0.0005, -0.0003, 0.0])
    D2 = np.array([-0.10, 0.06, -0.0004, 0.0002, 0.0])
    # Right camera 150 mm to the right, toed in by 4 deg about y, small roll.
    R = cv2.Rodrigues(np.radians([0.3, -4.0, 0.5]))[0]
    C2 = np.array([0.15, 0.002, -0.004])  # right optical centre in the left frame [m]
    T = -R @ C2
    return StereoRig(Camera(K1, D1, 1920, 1080), Camera(K2, D2, 1920, 1080), R, T)


def _synthetic_corners(rig, n, rng, noise_px, square_m=0.05):
    """n pairs of projected board corners, board seen whole by both cameras, 0.5..0.9 m
    away, spread over the field of view, tilted up to 50 deg; Gaussian pixel noise."""
    P_board = board_points(INNER, square_m)
    centre = P_board.mean(axis=0)
    cl, cr = [], []
    while len(cl) < n:
        z = rng.uniform(0.5, 0.9)
        target = np.array([0.075 + rng.uniform(-0.35, 0.35) * z, rng.uniform(-0.2, 0.2) * z, z])
        R_cam_board = random_rotation(rng, np.radians(50))  # board z along cam z, tilted
        P_cam = (P_board - centre) @ R_cam_board.T + target
        P_cam2 = P_cam @ rig.R.T + rig.T
        uv1, uv2 = rig.left.project(P_cam), rig.right.project(P_cam2)
        if not all(np.all((uv >= 5) & (uv <= [1914, 1074])) for uv in (uv1, uv2)):
            continue
        cl.append(uv1 + rng.normal(0, noise_px, uv1.shape))
        cr.append(uv2 + rng.normal(0, noise_px, uv2.shape))
    return cl, cr


def _errors(rig_est, rig_true):
    f_err = max(abs(rig_est.camera(i).K[k, k] - rig_true.camera(i).K[k, k]) / rig_true.camera(i).K[k, k]
                for i in (0, 1) for k in (0, 1))
    baseline_err = abs(rig_est.baseline_m - rig_true.baseline_m)
    t_err = float(np.linalg.norm(rig_est.T - rig_true.T))
    r_err = np.degrees(rotation_angle(rig_est.R.T @ rig_true.R))
    return f_err, baseline_err, t_err, r_err


# Measured over seeds 0..11 (20 pairs, 0.2 px noise): worst focal error 0.05 %, baseline
# 0.06 mm, rotation 0.05 deg with the joint refinement; 0.09 %, 0.16 mm, 0.10 deg without.
@pytest.mark.parametrize("refine, f_max, b_max_m, r_max_deg", [(True, 0.002, 0.3e-3, 0.08), (False, 0.002, 0.5e-3, 0.2)])
def test_synthetic_corners_ground_truth(rng, refine, f_max, b_max_m, r_max_deg):
    rig = _synthetic_rig()
    cl, cr = _synthetic_corners(rig, 20, rng, noise_px=0.2)
    c = calibrate_stereo_corners(cl, cr, (1920, 1080), INNER, 0.05, refine=refine)
    assert not c.dropped and c.refined == refine
    f_err, b_err, t_err, r_err = _errors(c.rig, rig)
    assert 0.2 < c.rms_px < 0.35  # 0.2 px noise per coordinate: 2-D RMS about 0.28 px
    assert f_err < f_max
    assert b_err < b_max_m and t_err < 3 * b_max_m
    assert r_err < r_max_deg


def test_synthetic_outlier_pair_dropped(rng):
    rig = _synthetic_rig()
    cl, cr = _synthetic_corners(rig, 12, rng, noise_px=0.2)
    cr[5] = cr[5] + np.array([4.0, -3.0])  # one right image's corners shifted by 5 px
    c = calibrate_stereo_corners(cl, cr, (1920, 1080), INNER, 0.05)
    assert [p.index for p in c.dropped] == [5]
    assert c.dropped[0].reason.startswith("stereo reprojection error")
    assert c.pairs[5].rms_px > 1.0 and all(p.rms_px < 0.5 for p in c.pairs if p.used)
    f_err, b_err, _, r_err = _errors(c.rig, rig)
    assert f_err < 0.003 and b_err < 0.5e-3 and r_err < 0.15


# ------------------------------------------------------------------ library input errors
def test_library_input_errors(opencv_corners, tmp_path):
    cl, cr, names, size = opencv_corners
    with pytest.raises(InputError, match="square size must be a positive"):
        calibrate_stereo_corners(cl, cr, size, INNER, 0.0)
    with pytest.raises(InputError, match="square size must be a positive"):
        calibrate_stereo([DATA / "left01.jpg"], [DATA / "right01.jpg"], INNER, -0.025)
    with pytest.raises(InputError, match="13 left and 12 right"):
        calibrate_stereo_corners(cl, cr[:12], size, INNER, SQUARE_M)
    with pytest.raises(InputError, match=r"right\[1\]: expected 54x2"):
        calibrate_stereo_corners(cl[:2], [cr[0], cr[1][:40]], size, INNER, SQUARE_M)
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.resize(read_grey(DATA / "right03.jpg"), (320, 240)))
    left, right = _pairs()
    right = list(right)
    right[2] = small
    with pytest.raises(InputError, match=r"small\.png: image is 320x240, expected 640x480"):
        calibrate_stereo(left, right, INNER, SQUARE_M)


# ------------------------------------------------------------------ CLI
def _cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_end_to_end_writes_file_load_stereo_reads_back(tmp_path, capsys, opencv_calibration):
    out_file = tmp_path / "calib" / "stereo.yaml"
    code, out, err = _cli(capsys, "calibrate", "stereo", "--left", str(DATA / "left*.jpg"),
                          "--right", str(DATA / "right*.jpg"), "--board", "9x6", "--square-mm", "25",
                          "--out", str(out_file))
    assert code == 0, err
    m = re.search(r"stereo RMS (\d+\.\d+) px over 13 of 13 pairs", out)
    assert m and float(m.group(1)) <= 0.5, out
    m = re.search(r"baseline (\d+\.\d+) mm", out)
    assert m and abs(float(m.group(1)) - 83.6) <= 1.0, out
    assert "left01.jpg" in out and "right14.jpg" in out
    rig = load_stereo(out_file)
    ref = opencv_calibration.rig
    assert (rig.left.width, rig.left.height) == (640, 480)
    for a, b in ((rig.left.K, ref.left.K), (rig.left.dist, ref.left.dist), (rig.right.K, ref.right.K),
                 (rig.right.dist, ref.right.dist), (rig.R, ref.R), (rig.T, ref.T)):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-12)
    assert rig.rms_px == pytest.approx(ref.rms_px, rel=1e-12)


def test_cli_explicit_file_lists_and_dropped_pair_reported(tmp_path, capsys):
    left, right = _pairs()
    right = list(right)
    right[4] = right[7]
    code, out, err = _cli(capsys, "calibrate", "stereo", "--left", *map(str, left), "--right", *map(str, right),
                          "--square-mm", "25", "--out", str(tmp_path / "s.yaml"))
    assert code == 0, err
    assert "dropped pair 5 (left05.jpg, right08.jpg): stereo reprojection error" in out
    assert (tmp_path / "s.yaml").is_file()


def _assert_one_line_error(code, err, *fragments):
    assert code != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("pbd-robot: error: ") and "Traceback" not in err
    for f in fragments:
        assert f in lines[0], lines[0]


def test_cli_bad_inputs(tmp_path, capsys):
    out = str(tmp_path / "s.yaml")
    left = str(DATA / "left*.jpg")
    right = str(DATA / "right*.jpg")
    # glob matching nothing
    code, _, err = _cli(capsys, "calibrate", "stereo", "--left", str(tmp_path / "none*.jpg"), "--right", right,
                        "--square-mm", "25", "--out", out)
    _assert_one_line_error(code, err, "none*.jpg", "no files match")
    # missing file
    code, _, err = _cli(capsys, "calibrate", "stereo", "--left", str(tmp_path / "gone.jpg"), "--right", right,
                        "--square-mm", "25", "--out", out)
    _assert_one_line_error(code, err, "gone.jpg", "no such image file")
    # mismatched counts
    code, _, err = _cli(capsys, "calibrate", "stereo", "--left", left, "--right", str(DATA / "right0*.jpg"),
                        "--square-mm", "25", "--out", out)
    _assert_one_line_error(code, err, "13 left images and 9 right images")
    # corrupt image
    folder = tmp_path / "pairs"
    folder.mkdir()
    for p in sorted(DATA.glob("*0[1-6].jpg")):
        shutil.copy(p, folder / p.name)
    (folder / "right04.jpg").write_bytes(np.random.default_rng(7).integers(0, 256, 2000, dtype=np.uint8).tobytes())
    code, _, err = _cli(capsys, "calibrate", "stereo", "--left", str(folder / "left*.jpg"),
                        "--right", str(folder / "right*.jpg"), "--square-mm", "25", "--out", out)
    _assert_one_line_error(code, err, "right04.jpg", "cannot decode image")
    # too few pairs
    code, _, err = _cli(capsys, "calibrate", "stereo", "--left", str(DATA / "left0[1-3].jpg"),
                        "--right", str(DATA / "right0[1-3].jpg"), "--square-mm", "25", "--out", out)
    _assert_one_line_error(code, err, "only 3 of 3 pairs", "need at least 5")
    # square size not positive
    code, _, err = _cli(capsys, "calibrate", "stereo", "--left", left, "--right", right, "--square-mm", "0",
                        "--out", out)
    _assert_one_line_error(code, err, "--square-mm must be a positive")
    assert not Path(out).exists()


def test_cli_square_mm_required(capsys):
    with pytest.raises(SystemExit) as e:
        main(["calibrate", "stereo", "--left", str(DATA / "left*.jpg"), "--right", str(DATA / "right*.jpg")])
    assert e.value.code != 0
    assert "--square-mm" in capsys.readouterr().err


# ------------------------------------------------------------------ synthetic ground truth (rendered images)
def test_rendered_pairs_recover_the_true_rig():
    """15 rendered 1920x1080 pairs of the synthetic rig (sensor noise, blur, anti-aliased
    edges), detected and calibrated like real images. Measured (seeds 0, 1, 2, 12345):
    focal error <= 0.009 %, baseline error <= 0.06 mm, R error <= 0.03 deg; without the
    joint refinement the R error reaches 0.11 deg."""
    from pbd_robot.sim.stereo_rig import default_rig
    from pbd_robot.sim.chessboard import random_board_poses, render_chessboard

    rng = np.random.default_rng(12345)
    truth = default_rig()
    poses = random_board_poses(rng, 15, truth, INNER, 0.025)
    assert len(poses) == 15
    pairs = [render_chessboard(truth, T, rng, INNER, 0.025) for T in poses]
    c = calibrate_stereo([a for a, _ in pairs], [b for _, b in pairs], INNER, 0.025)
    assert len(c.used) == 15 and c.refined
    f_err, b_err, t_err, r_err = _errors(c.rig, truth)
    assert c.rms_px < 0.15
    assert f_err < 0.002
    assert b_err < 0.5e-3 and t_err < 1e-3
    assert r_err < 0.05


# ------------------------------------------------------------------ ChArUco (rendered planar texture)
def _charuco_scene(n, rng, occluded=3):
    """n rendered 1280x720 pairs of a 7x5 ChArUco board (60 mm squares, 45 mm markers)
    seen by a distortion-free copy of the synthetic rig (2x supersampled, blurred, noisy).
    In the first ``occluded`` pairs a grey card hides part of the board in the right image.
    Returns (left images, right images, board, true rig)."""
    from pbd_robot.sim.stereo_rig import default_rig
    from pbd_robot.sim.chessboard import random_board_poses
    from pbd_robot.vision.boards import CharucoBoard

    full = default_rig()

    def scaled(c):  # same field of view at 2/3 of the resolution (OpenCV pixel centres)
        K = c.K.copy()
        K[:2, :2] *= 2 / 3
        K[:2, 2] = (K[:2, 2] + 0.5) * 2 / 3 - 0.5
        return Camera(K, np.zeros(5), 1280, 720)

    truth = StereoRig(scaled(full.left), scaled(full.right), full.R, full.T)
    board = CharucoBoard((7, 5), 0.06, 0.045)
    ppm = 3000.0  # texture pixels per metre
    texture = board.cv_board().generateImage((int(7 * 0.06 * ppm), int(5 * 0.06 * ppm)), marginSize=0, borderBits=1)
    S = np.array([[2.0, 0, 0.5], [0, 2.0, 0.5], [0, 0, 1]])  # pixel -> 2x supersampled pixel
    A = np.array([[1 / ppm, 0, 0.5 / ppm], [0, 1 / ppm, 0.5 / ppm], [0, 0, 1]])  # texture pixel -> board [m]

    def render(camera, T_c_board):
        H = S @ camera.K @ T_c_board[:3][:, [0, 1, 3]] @ A
        hi = cv2.warpPerspective(texture, H, (2560, 1440), flags=cv2.INTER_LINEAR, borderValue=110)
        img = cv2.resize(hi, (1280, 720), interpolation=cv2.INTER_AREA).astype(np.float64) * 0.8 + 20
        img = cv2.GaussianBlur(img, (0, 0), 0.6) + rng.normal(0, 2.0, img.shape)
        return np.clip(np.round(img), 0, 255).astype(np.uint8)

    # random_board_poses places a 6x4-inner-corner chessboard with a one-square border:
    # the ChArUco board's outline; its frame starts one square further out.
    shift = make_T(np.eye(3), [-0.06, -0.06, 0.0])
    left, right = [], []
    for k, T in enumerate(random_board_poses(rng, n, full, (6, 4), 0.06)):
        T_cam_board = T @ shift
        T_cam2_board = truth.T_cam2_cam @ T_cam_board
        left.append(render(truth.left, T_cam_board))
        img = render(truth.right, T_cam2_board)
        if k < occluded:
            uv = truth.right.project(board.points() @ T_cam2_board[:3, :3].T + T_cam2_board[:3, 3])
            (x0, y0), (x1, y1) = uv.min(axis=0).astype(int), uv.max(axis=0).astype(int)
            img[max(y0 - 40, 0):y1 + 40, (x0 + x1) // 2:x1 + 60] = 110
        right.append(img)
    return left, right, board, truth


def test_charuco_partial_views_recover_the_true_rig(rng):
    from pbd_robot.vision.boards import find_charuco
    from pbd_robot.vision.calibrate import calibrate_stereo_charuco

    left, right, board, truth = _charuco_scene(10, rng)
    ids, uv = find_charuco(left[0], board)
    assert len(ids) == 24 and uv.shape == (24, 2)
    c = calibrate_stereo_charuco(left, right, board)
    assert len(c.used) == 10 and c.board.startswith("ChArUco 7x5")
    assert all(p.n_points < 24 for p in c.pairs[:3]) and all(p.n_points == 24 for p in c.pairs[3:])
    # Measured (seeds 0..3, 12345): focal error <= 0.15 %, baseline <= 0.43 mm, |dT| <= 1.2 mm,
    # R <= 0.15 deg (24 interpolated corners a view at 1280x720: less than the chessboard's 54).
    f_err, b_err, t_err, r_err = _errors(c.rig, truth)
    assert c.rms_px < 0.2
    assert f_err < 0.003 and b_err < 1.0e-3 and t_err < 2.5e-3 and r_err < 0.3


def test_cli_charuco(tmp_path, capsys, rng):
    left, right, board, truth = _charuco_scene(6, rng, occluded=0)
    for i, (a, b) in enumerate(zip(left, right)):
        cv2.imwrite(str(tmp_path / f"cam0_{i:02d}.png"), a)
        cv2.imwrite(str(tmp_path / f"cam1_{i:02d}.png"), b)
    out_file = tmp_path / "stereo.yaml"
    code, out, err = _cli(capsys, "calibrate", "stereo", "--left", str(tmp_path / "cam0_*.png"),
                          "--right", str(tmp_path / "cam1_*.png"), "--charuco", "7x5", "--square-mm", "60",
                          "--marker-mm", "45", "--out", str(out_file))
    assert code == 0, err
    assert "ChArUco 7x5 squares" in out
    rig = load_stereo(out_file)
    assert abs(rig.baseline_m - truth.baseline_m) < 1e-3
    code, _, err = _cli(capsys, "calibrate", "stereo", "--left", str(tmp_path / "cam0_*.png"),
                        "--right", str(tmp_path / "cam1_*.png"), "--charuco", "7x5", "--square-mm", "60",
                        "--out", str(out_file))
    _assert_one_line_error(code, err, "--charuco needs --marker-mm")

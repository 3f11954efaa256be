"""The synthetic stereo rig: exactness of the ray caster against independent analytic
ground truth, chessboards, occlusion, lighting, sensor noise, determinism, random poses.

Exactness checks render *without* blur or noise and with flat (ambient only) lighting, so
that grey level = background + coverage x (sphere - background) and the image can be read
back as area coverage; the reference is computed by a different route than the renderer
(forward projection of the analytic outline, or the analytic cone/image-plane conic),
never by re-running the renderer's own code.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from pbd_robot.geometry import make_T, transform_points
from pbd_robot.sim import render as R
from pbd_robot.sim.chessboard import chessboard_points, random_board_poses, render_chessboard
from pbd_robot.sim.random_scenes import random_distractors, random_tool_pose
from pbd_robot.sim.stereo_rig import (
    LIGHTING_CONDITIONS,
    WORK_AXES_CAM,
    WORK_CENTER_CAM,
    WORK_SIZE_M,
    Distractor,
    Lighting,
    Occluder,
    Scene,
    T_cami_cam,
    camera_centers,
    default_rig,
    project_markers,
    render_stereo,
    render_view,
    sphere_outline,
    polygon_area_centroid,
)
from pbd_robot.resources import packaged_file
from pbd_robot.tool import Marker, Tool, load_tool
from pbd_robot.vision.camera import Camera, StereoRig, load_stereo



@pytest.fixture(scope="module")
def rig() -> StereoRig:
    return default_rig()


# ------------------------------------------------------------------ calibration file


def test_calib_file_is_the_default_rig(rig):
    stored = load_stereo(packaged_file("calib", "stereo.yaml"))
    for a, b in ((stored.left, rig.left), (stored.right, rig.right)):
        assert (a.width, a.height) == (b.width, b.height) == (1920, 1080)
        np.testing.assert_allclose(a.K, b.K, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.dist, b.dist, rtol=0, atol=1e-15)
    np.testing.assert_allclose(stored.R, rig.R, rtol=0, atol=1e-14)
    np.testing.assert_allclose(stored.T, rig.T, rtol=0, atol=1e-14)
    assert "synthetic" in (packaged_file("calib", "stereo.yaml")).read_text().lower()


def test_default_rig_geometry(rig):
    assert rig.baseline_m == pytest.approx(0.4, abs=1e-9)
    assert abs(rig.left.K[0, 0] - rig.right.K[0, 0]) > 1.0          # two different cameras
    centers = camera_centers(rig)
    # both optical axes pass within 2 cm of the working volume's centre, ~1 m away
    assert 0.95 < np.linalg.norm(WORK_CENTER_CAM) < 1.05
    for i in (0, 1):
        axis = T_cami_cam(rig, i)[:3, :3].T @ np.array([0.0, 0.0, 1.0])   # optical axis in cam
        rel = WORK_CENTER_CAM - centers[i]
        miss = np.linalg.norm(rel - (rel @ axis) * axis)
        assert miss < 0.02
    np.testing.assert_allclose(WORK_AXES_CAM.T @ WORK_AXES_CAM, np.eye(3), atol=1e-12)


# ------------------------------------------------------------------------ chessboard


def test_chessboard_corners_match_projection(rig):
    rng = np.random.default_rng(7)
    # a moderately tilted board at 0.9 m, turned a little in its plane
    from scipy.spatial.transform import Rotation
    Rb = Rotation.from_euler("xyz", [18.0, -22.0, 8.0], degrees=True).as_matrix()
    T_cam_board = make_T(Rb, WORK_CENTER_CAM + np.array([-0.12, -0.05, -0.1]))
    left, right = render_chessboard(rig, T_cam_board, rng)
    assert left.dtype == np.uint8 and left.shape == (1080, 1920)
    P_board = chessboard_points((9, 6), 0.025)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    for i, img in enumerate((left, right)):
        found, corners = cv2.findChessboardCorners(img, (9, 6))
        assert found, f"camera {i}: board not found"
        corners = cv2.cornerSubPix(img, corners, (7, 7), (-1, -1), criteria).reshape(-1, 2)
        truth = rig.camera(i).project(transform_points(T_cami_cam(rig, i) @ T_cam_board, P_board))
        # OpenCV may start from either end of a 9x6 board: match each found corner to its nearest truth
        d = np.linalg.norm(corners[:, None, :] - truth[None, :, :], axis=2)
        assert len(set(d.argmin(axis=1))) == 54
        rms = np.sqrt(np.mean(d.min(axis=1) ** 2))
        assert rms < 0.1, f"camera {i}: corner RMS {rms:.3f} px"


def test_chessboard_black_area_and_centroid_are_exact(rig):
    """Ambient light with the background as bright as the white squares: the darkness read
    back from the image is the black squares' area; it equals the area of their outlines
    forward-projected through the lens (edges sampled finely, so their curvature counts)."""
    from scipy.spatial.transform import Rotation
    white = 0.85
    light = Lighting(direction=(0.0, 0.0, -1.0), intensity=0.0, ambient=1.0, specular=0.0, noise_sigma=0.0,
                     blur_sigma=0.0, background=2 * white)
    T = make_T(Rotation.from_euler("xyz", [25.0, 15.0, 10.0], degrees=True).as_matrix(),
               np.array([-0.25, -0.15, 0.75]))
    left, _ = render_chessboard(rig, T, np.random.default_rng(0), (9, 6), 0.025, lighting=light,
                                background_seed=None)
    W, B = np.median(left[left > 128]), np.median(left[left < 64])     # the two levels, as rounded
    dark = np.clip((W - left.astype(float)) / (W - B), 0.0, 1.0)
    vv, uu = np.mgrid[0:1080, 0:1920]
    area = dark.sum()
    centroid = np.array([(dark * uu).sum(), (dark * vv).sum()]) / area
    s = 0.025
    ref_area, ref_moment = 0.0, np.zeros(2)
    edge = np.linspace(0.0, 1.0, 64, endpoint=False)[:, None]
    for j in range(-1, 6):
        for i in range(-1, 9):
            if (i + j) % 2:
                continue                                        # black squares: (i + j) even
            sq = np.array([[i, j], [i + 1, j], [i + 1, j + 1], [i, j + 1]], float) * s
            pts = np.vstack([sq[k] + edge * (sq[(k + 1) % 4] - sq[k]) for k in range(4)])
            uv = rig.left.project(transform_points(T, np.column_stack([pts, np.zeros(len(pts))])))
            a, c = polygon_area_centroid(uv)
            ref_area += a
            ref_moment += a * c
    assert abs(area - ref_area) / ref_area < 0.001, f"black area {area:.1f} vs {ref_area:.1f} px^2"
    assert np.linalg.norm(centroid - ref_moment / ref_area) < 0.01


def test_random_board_poses_visible_and_diverse(rig):
    rng = np.random.default_rng(3)
    poses = random_board_poses(rng, 15)
    outline = np.array([[-0.05, -0.05, 0], [0.25, -0.05, 0], [0.25, 0.175, 0], [-0.05, 0.175, 0]])
    normals = []
    for T in poses:
        for i in (0, 1):
            uv = rig.camera(i).project(transform_points(T_cami_cam(rig, i) @ T, outline))
            assert uv.min() >= 0 and uv[:, 0].max() < 1920 and uv[:, 1].max() < 1080
        normals.append(T[:3, 2])
    normals = np.array(normals)
    tilt = np.degrees(np.arccos(np.clip(normals @ (WORK_CENTER_CAM / np.linalg.norm(WORK_CENTER_CAM)), -1, 1)))
    assert tilt.max() > 25.0 and np.std(normals[:, 0]) > 0.1 and np.std(normals[:, 1]) > 0.1


# ------------------------------------------------------------------------ exactness

#: ambient-only light, no blur, no noise: grey = 255 * (background + coverage * (sphere - background))
FLAT = Lighting(direction=(0.0, 0.0, -1.0), intensity=0.0, ambient=1.0, specular=0.0, gain=1.0,
                noise_sigma=0.0, blur_sigma=0.0, background=0.4)
BG_GREY = 255 * 0.4 * 0.5                     # plain background 0.5 x brightness 0.4 = 51.0 exactly


def _single_sphere_tool(radius_m: float, offset_m=(0.0, 0.0, 0.0)) -> Tool:
    return Tool((Marker(1, radius_m, np.asarray(offset_m, float)),), "one sphere")


def _mono_rig(camera: Camera) -> StereoRig:
    """Two copies of ``camera``, the right one 3 cm to the right of the left one."""
    return StereoRig(camera, camera, np.eye(3), np.array([-0.03, 0.0, 0.0]))


def _small_camera() -> Camera:
    """A 640 x 480 pinhole without distortion (its ray map is quick to build)."""
    K = np.array([[1400.0, 0.0, 320.3], [0.0, 1400.0, 239.8], [0.0, 0.0, 1.0]])
    return Camera(K, np.zeros(5), 640, 480)


def _coverage(img: np.ndarray) -> np.ndarray:
    """Per-pixel coverage read back from a FLAT render (interior level measured, not assumed)."""
    img = img.astype(np.float64)
    fg = np.median(img[img > 0.5 * (img.max() + BG_GREY)])
    return np.clip((img - BG_GREY) / (fg - BG_GREY), 0.0, 1.0)


def _conic_ellipse(K: np.ndarray, c: np.ndarray, r: float) -> tuple[float, np.ndarray]:
    """Area [px^2] and centre (2,) of a sphere's image under an undistorted pinhole K: the
    image plane cut through the cone tangent to the sphere, x^T C x = 0 with
    C = K^-T (c c^T - (|c|^2 - r^2) I) K^-1."""
    Ki = np.linalg.inv(K)
    C = Ki.T @ (np.outer(c, c) - (c @ c - r * r) * np.eye(3)) @ Ki
    A, b, c0 = C[:2, :2], C[:2, 2], C[2, 2]
    center = -np.linalg.solve(A, b)
    k = c0 - b @ np.linalg.solve(A, b)
    M = -A / k
    return float(np.pi / np.sqrt(np.linalg.det(M))), center


@pytest.mark.parametrize("distorted", [False, True])
def test_sphere_outline_area_and_centroid_are_exact(rig, distorted):
    """A 20 mm sphere 0.5 m away, off-axis: the coverage read back from the image has
    the area and the centroid of the analytic outline; the outline's centre is NOT the
    projection of the sphere's centre (they differ by > 0.3 px here)."""
    if distorted:
        camera = rig.left                                     # real distortion, 1920 x 1080
        c = np.array([0.17, 0.095, 0.5])                      # near the image corner: strong distortion
    else:
        camera = _small_camera()
        c = np.array([0.065, 0.045, 0.5])
    radius = 0.02
    scene = Scene(make_T(np.eye(3), c), tool=_single_sphere_tool(radius), lighting=FLAT,
                  background_seed=None, body=False)
    img = render_view(_mono_rig(camera), scene, 0, np.random.default_rng(0))
    cov = _coverage(img)
    vv, uu = np.mgrid[0:cov.shape[0], 0:cov.shape[1]]
    area = cov.sum()
    centroid = np.array([(cov * uu).sum(), (cov * vv).sum()]) / area

    # reference 1: forward projection (cv2.projectPoints, distortion applied) of the circle
    # where the cone from the camera centre touches the sphere, as a fine polygon
    ref_area, ref_centroid = polygon_area_centroid(sphere_outline(camera, c, radius, 4096))
    if not distorted:
        # reference 2 (no distortion): the analytic conic agrees with the polygon
        conic_area, conic_center = _conic_ellipse(camera.K, c, radius)
        assert abs(conic_area - ref_area) / conic_area < 1e-5
        assert np.linalg.norm(conic_center - ref_centroid) < 1e-4
    assert abs(area - ref_area) / ref_area < 0.001, f"area {area:.2f} vs {ref_area:.2f} px^2"
    assert np.linalg.norm(centroid - ref_centroid) < 0.02, f"centroid {centroid} vs {ref_centroid}"
    # the test can tell the outline centre from the projected sphere centre
    assert np.linalg.norm(camera.project(c)[0] - ref_centroid) > 0.3
    assert np.linalg.norm(centroid - camera.project(c)[0]) > 0.25


def test_bilinear_ray_map_matches_exact_undistortion(rig):
    """Subsample rays come from bilinear interpolation of the per-pixel map; they agree
    with Camera.normalized at the same sub-pixel positions to << 1e-3 px."""
    rng = np.random.default_rng(5)
    uv = np.column_stack([rng.uniform(0, 1919, 400), rng.uniform(0, 1079, 400)])
    xy_interp = R.interpolate_rays(R.ray_map(rig.left), uv)
    back = rig.left.distort_normalized(xy_interp)
    assert np.abs(back - uv).max() < 1e-3


def test_supersampling_is_symmetric_about_the_pixel_centre():
    for n in (4, 8):
        o = R.subsample_offsets(n)
        assert len(o) == n * n and np.abs(o).max() < 0.5
        np.testing.assert_allclose(np.sort(o, axis=0), np.sort(-o, axis=0), atol=1e-15)
        np.testing.assert_allclose(o.mean(axis=0), 0.0, atol=1e-15)


# ------------------------------------------------------------------------ occlusion


def _clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Intersection of two convex polygons (Sutherland-Hodgman), either orientation."""
    sign = np.sign(np.sum(clip[:, 0] * np.roll(clip[:, 1], -1) - np.roll(clip[:, 0], -1) * clip[:, 1]))
    out = subject
    for a, b in zip(clip, np.roll(clip, -1, axis=0)):
        if len(out) == 0:
            break
        e = b - a
        side = sign * (e[0] * (out[:, 1] - a[1]) - e[1] * (out[:, 0] - a[0]))
        pts = []
        for i in range(len(out)):
            j = (i + 1) % len(out)
            if side[i] >= 0:
                pts.append(out[i])
            if (side[i] >= 0) != (side[j] >= 0):
                t = side[i] / (side[i] - side[j])
                pts.append(out[i] + t * (out[j] - out[i]))
        out = np.array(pts)
    return out


def _lambert_grey(camera: Camera, uv: np.ndarray, center: np.ndarray, radius: float, L: Lighting) -> np.ndarray:
    """Expected grey level of a white (albedo 0.85) sphere at pixel centres uv (N, 2):
    ray through the pixel (pinhole, no distortion), nearest hit, Lambert + ambient."""
    d = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(camera.K).T
    b = d @ center
    a = np.sum(d * d, axis=1)
    t = (b - np.sqrt(b * b - a * (center @ center - radius ** 2))) / a
    n = (t[:, None] * d - center) / radius
    return 255 * L.gain * 0.85 * (L.ambient + L.intensity * np.maximum(n @ L.direction_cam, 0))


def test_sphere_behind_another_is_hidden_where_expected():
    camera = _small_camera()
    front, back = np.array([0.0, 0.0, 0.5]), np.array([0.025, 0.01, 0.7])
    tool = Tool((Marker(1, 0.02, front), Marker(2, 0.03, back)), "two spheres")
    light = Lighting(direction=(0.5, -0.3, -0.8), intensity=0.8, ambient=0.1, specular=0.0, noise_sigma=0.0,
                     blur_sigma=0.0, background=0.4)
    scene = Scene(np.eye(4), tool=tool, lighting=light, background_seed=None, body=False)
    rig = _mono_rig(camera)
    img = render_view(rig, scene, 0, np.random.default_rng(0)).astype(float)
    out_f, out_b = sphere_outline(camera, front, 0.02, 2048), sphere_outline(camera, back, 0.03, 2048)
    # pixel centres (every other one) well inside both discs: 2 px from either outline
    u0, v0 = np.floor(out_f.min(axis=0)).astype(int)
    u1, v1 = np.ceil(out_f.max(axis=0)).astype(int)
    vv, uu = np.mgrid[v0:v1:2, u0:u1:2]
    uv = np.column_stack([uu.ravel(), vv.ravel()]).astype(float)
    inside = np.ones(len(uv), bool)
    for poly in (out_f, out_b):
        contour = poly.astype(np.float32).reshape(-1, 1, 2)
        inside &= np.array([cv2.pointPolygonTest(contour, (float(u), float(v)), True) > 2.0 for u, v in uv])
    uv = uv[inside]
    g_front = _lambert_grey(camera, uv, front, 0.02, light)
    g_back = _lambert_grey(camera, uv, back, 0.03, light)
    telling = np.abs(g_front - g_back) > 8.0               # pixels where the two spheres look different
    assert telling.sum() > 50
    seen = img[uv[telling, 1].astype(int), uv[telling, 0].astype(int)]
    assert np.abs(seen - g_front[telling]).max() <= 1.0    # the front sphere, to rounding
    # ground truth: the back sphere's visible share = 1 - overlap / its area
    truth = project_markers(rig, scene)[0]
    a_back = polygon_area_centroid(out_b)[0]
    overlap = polygon_area_centroid(_clip_convex(out_b[::8], out_f[::8]))[0]     # 256-gons: area to 1e-4
    assert truth[1].visible and truth[1].visible_fraction == 1.0
    assert not truth[2].visible
    assert truth[2].visible_fraction == pytest.approx(1 - overlap / a_back, abs=0.005)


@pytest.mark.parametrize("fraction, angle_deg", [(0.25, 30.0), (0.6, 200.0), (1.0, 90.0)])
def test_occluder_hides_that_fraction_of_the_disc(fraction, angle_deg):
    camera = _small_camera()
    c = np.array([0.03, -0.02, 0.5])
    # the patch has the background's radiance (0.2 x ambient 1 = 0.4 x 0.5), so the image
    # reads back as sphere coverage alone
    occ = Occluder(camera=0, marker_id=1, fraction=fraction, angle_deg=angle_deg, albedo=0.2)
    scene = Scene(make_T(np.eye(3), c), tool=_single_sphere_tool(0.02), lighting=FLAT, background_seed=None,
                  body=False, occluders=(occ,))
    rig = _mono_rig(camera)
    img = render_view(rig, scene, 0, np.random.default_rng(0))
    ref_area = polygon_area_centroid(sphere_outline(camera, c, 0.02, 4096))[0]
    fg = 255 * 0.85
    seen = np.clip((img.astype(float) - BG_GREY) / (fg - BG_GREY), 0, 1).sum()
    assert seen / ref_area == pytest.approx(1 - fraction, abs=0.003)
    truth = project_markers(rig, scene)
    assert truth[0][1].visible_fraction == pytest.approx(1 - fraction, abs=0.005)
    assert not truth[0][1].visible
    assert truth[1][1].visible and truth[1][1].visible_fraction == 1.0   # the other image is not occluded
    if fraction < 1:
        # the patch comes from direction angle_deg: the visible part's centroid lies opposite
        vv, uu = np.mgrid[0:480, 0:640]
        cov = np.clip((img.astype(float) - BG_GREY) / (fg - BG_GREY), 0, 1)
        centroid = np.array([(cov * uu).sum(), (cov * vv).sum()]) / cov.sum()
        n = np.array([np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))])
        assert (centroid - camera.project(c)[0]) @ n < -1.0


def test_tool_body_hides_markers_from_some_views(rig):
    """Seen from the side, the shaft, hub and rods sometimes hide part of a marker: the same
    pose without the body shows that marker whole."""
    rng = np.random.default_rng(11)
    tool = load_tool()
    found = 0
    for _ in range(60):
        T = random_tool_pose(rng, max_tilt_deg=90.0)
        with_body = project_markers(rig, Scene(T, tool=tool))
        for cam in (0, 1):
            for mid, t in with_body[cam].items():
                if t.visible_fraction < 0.97:
                    bare = project_markers(rig, Scene(T, tool=tool, body=False))[cam][mid]
                    if bare.visible_fraction == 1.0:
                        found += 1
        if found >= 2:
            break
    assert found >= 2


# ------------------------------------------------------------------- lighting, noise


def _disc_profile(light: Lighting, c=np.array([0.0, 0.0, 0.5]), radius=0.02):
    camera = _small_camera()
    scene = Scene(make_T(np.eye(3), c), tool=_single_sphere_tool(radius), lighting=light, background_seed=None,
                  body=False)
    img = render_view(_mono_rig(camera), scene, 0, np.random.default_rng(1)).astype(float)
    u0, v0 = camera.project(c)[0]
    r_px = camera.f_px * radius / c[2]
    rows = img[int(round(v0)) - 3:int(round(v0)) + 4]                  # 7 rows through the centre
    u = np.arange(img.shape[1])
    part = lambda a, b: rows[:, (u >= u0 + a * r_px) & (u <= u0 + b * r_px)].mean()
    return part(-0.85, -0.45), part(0.45, 0.85), img


def test_side_light_gives_a_dark_limb():
    side = LIGHTING_CONDITIONS["side_left"]          # light from the left (-x)
    left, right, _ = _disc_profile(side)
    dark = 255 * side.gain * 0.85 * side.ambient       # the unlit limb shows only ambient light
    assert left > right + 60.0
    assert right == pytest.approx(dark, abs=8.0)
    mirrored = dataclasses.replace(side, direction=(0.95, -0.1, -0.3))
    left_m, right_m, _ = _disc_profile(mirrored)
    assert right_m > left_m + 60.0
    l_f, r_f, _ = _disc_profile(LIGHTING_CONDITIONS["frontal"])
    assert abs(l_f - r_f) < 4.0                        # frontal light: symmetric


def test_backlit_sphere_is_mostly_dark():
    back = LIGHTING_CONDITIONS["backlit"]
    assert back.direction_cam[2] > 0.5                 # the light is behind the spheres
    _, _, img = _disc_profile(back)
    _, _, img_front = _disc_profile(LIGHTING_CONDITIONS["frontal"])
    centre = img[237:243, 317:323].mean()
    assert centre == pytest.approx(255 * back.gain * 0.85 * back.ambient, abs=6.0)
    assert img_front[237:243, 317:323].mean() > centre + 80.0


def test_lighting_conditions():
    assert len(LIGHTING_CONDITIONS) == 13 and "office" in LIGHTING_CONDITIONS
    for name, L in LIGHTING_CONDITIONS.items():
        assert np.linalg.norm(L.direction_cam) == pytest.approx(1.0), name
    sigmas = [L.noise_sigma for L in LIGHTING_CONDITIONS.values()]
    assert 4.0 <= max(sigmas) <= 6.0 and LIGHTING_CONDITIONS["dim_noisy"].gain < 0.5
    with pytest.raises(Exception, match="direction"):
        Lighting(direction=(0.0, 0.0, 0.0))


@pytest.mark.parametrize("name", sorted(LIGHTING_CONDITIONS))
def test_noise_on_a_flat_region_matches_the_setting(name):
    """Std of a flat background patch = sqrt(read^2 + shot x mean + 1/12 rounding)."""
    L = LIGHTING_CONDITIONS[name]
    camera = _small_camera()
    scene = Scene(make_T(np.eye(3), [0.03, 0.02, 0.5]), tool=_single_sphere_tool(0.01), lighting=L,
                  background_seed=None, body=False)
    img = render_view(_mono_rig(camera), scene, 0, np.random.default_rng(2)).astype(float)
    flat = img[:160, :220]                              # far from the sphere
    level = 255 * L.gain * 0.5 * L.background
    assert flat.mean() == pytest.approx(level, abs=0.3)
    expected = np.sqrt(L.noise_sigma ** 2 + L.shot_noise * level + 1 / 12)
    assert flat.std() == pytest.approx(expected, rel=0.04)


@pytest.mark.parametrize("name", ["office", "dim_noisy", "dim_contrast1.5"])
def test_opencv_noise_matches_the_setting(name):
    """The station's cheaper sensor noise (OpenCV's generator) has the setting's statistics,
    as numpy's has (test above), and follows its seed."""
    L = LIGHTING_CONDITIONS[name]
    camera = _small_camera()
    scene = Scene(make_T(np.eye(3), [0.03, 0.02, 0.5]), tool=_single_sphere_tool(0.01), lighting=L,
                  background_seed=None, body=False)
    render = lambda seed: render_view(_mono_rig(camera), scene, 0, R.OpenCVNormal(np.random.default_rng(seed)))  # noqa: E731
    img = render(2).astype(float)
    flat = img[:160, :220]
    level = 255 * L.gain * 0.5 * L.background
    assert flat.mean() == pytest.approx(level, abs=0.3)
    expected = np.sqrt(L.noise_sigma ** 2 + L.shot_noise * level + 1 / 12)
    assert flat.std() == pytest.approx(expected, rel=0.04)
    assert np.array_equal(render(2), render(2)) and not np.array_equal(render(2), render(3))


def test_opencv_normal_is_standard_normal_to_the_tails():
    z = R.OpenCVNormal(np.random.default_rng(5)).standard_normal((2000, 2000)).astype(np.float64)
    assert abs(z.mean()) < 3e-3 and z.std() == pytest.approx(1.0, abs=3e-3)
    assert np.mean(np.abs(z) > 2.0) == pytest.approx(0.0455, rel=0.03)
    assert np.mean(np.abs(z) > 3.0) == pytest.approx(0.0027, rel=0.08)
    assert np.mean(np.abs(z) > 4.0) == pytest.approx(6.33e-5, rel=0.35)
    assert abs(np.corrcoef(z[:, :-1].ravel(), z[:, 1:].ravel())[0, 1]) < 3e-3     # neighbours independent
    # another frame's noise (another seed) is another window of the field: independent of this one
    z2 = R.OpenCVNormal(np.random.default_rng(6)).standard_normal((2000, 2000)).astype(np.float64)
    assert abs(np.corrcoef(z.ravel(), z2.ravel())[0, 1]) < 3e-3
    with pytest.raises(TypeError):
        R.OpenCVNormal(np.random.default_rng(5)).standard_normal((2, 2), dtype=np.float64)


# ------------------------------------------------------------------- determinism


def test_same_seed_same_images(rig):
    rng = np.random.default_rng(21)
    T = random_tool_pose(rng)
    scene = Scene(T, distractors=random_distractors(rng, 3, T), lighting=LIGHTING_CONDITIONS["dim_noisy"],
                  background_seed=4, occluders=(Occluder(1, 3, 0.5, 45.0),))
    a = render_stereo(rig, scene, np.random.default_rng(99))
    b = render_stereo(rig, scene, np.random.default_rng(99))
    c = render_stereo(rig, scene, np.random.default_rng(100))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0], c[0])                  # the noise follows the rng
    d = render_stereo(rig, dataclasses.replace(scene, background_seed=5), np.random.default_rng(99))
    assert np.abs(d[0].astype(int) - a[0]).mean() > 5.0    # another background
    assert not np.array_equal(a[0], a[1])


# ------------------------------------------------------------------- random poses


def test_random_tool_pose_in_volume_tilt_and_visible(rig):
    rng = np.random.default_rng(8)
    tool = load_tool()
    mid = camera_centers(rig).mean(axis=0)
    tilts, local = [], []
    for _ in range(200):
        T = random_tool_pose(rng, margin_px=None)          # the raw distribution, no redraws
        tip = T[:3, 3]
        q = WORK_AXES_CAM.T @ (tip - WORK_CENTER_CAM)
        assert np.all(np.abs(q) <= np.array(WORK_SIZE_M) / 2 + 1e-12)
        local.append(q)
        up = -T[:3, 2]
        to_cams = (mid - tip) / np.linalg.norm(mid - tip)
        tilts.append(np.degrees(np.arccos(np.clip(up @ to_cams, -1, 1))))
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12) and np.linalg.det(T[:3, :3]) > 0
        for i in (0, 1):
            camera = rig.camera(i)
            P = transform_points(T_cami_cam(rig, i) @ T, tool.P_tool)
            uv = camera.project(P)
            r = camera.f_px * tool.radii_m / P[:, 2]
            margin = 10.0
            assert np.all(uv[:, 0] - r >= margin) and np.all(uv[:, 0] + r <= camera.width - 1 - margin)
            assert np.all(uv[:, 1] - r >= margin) and np.all(uv[:, 1] + r <= camera.height - 1 - margin)
    tilts = np.array(tilts)
    assert tilts.max() <= 45.0 + 1e-9 and tilts.max() > 38.0 and tilts.min() < 10.0
    local = np.array(local)
    assert np.all(local.max(axis=0) - local.min(axis=0) > 0.8 * np.array(WORK_SIZE_M))


# ------------------------------------------------------------------- distractors


def test_distractor_is_a_soft_bright_disc_in_one_image():
    camera = _small_camera()
    d = Distractor(camera=0, center_px=(150.3, 120.7), radius_px=9.0, brightness=0.6, softness_px=1.0)
    scene = Scene(make_T(np.eye(3), [0.05, 0.04, 0.5]), tool=_single_sphere_tool(0.01), lighting=FLAT,
                  background_seed=None, body=False, distractors=(d,))
    rig = _mono_rig(camera)
    left = render_view(rig, scene, 0, np.random.default_rng(0)).astype(float)
    right = render_view(rig, scene, 1, np.random.default_rng(0)).astype(float)
    patch = left[90:150, 120:180] - BG_GREY
    assert patch.max() > 100 and np.all(right[90:150, 120:180] == BG_GREY)
    # soft edge: a ramp of several pixels, not a step; centroid at the given centre
    row = left[121, 130:150]
    assert np.sum((row > BG_GREY + 10) & (row < patch.max() + BG_GREY - 10)) >= 2
    vv, uu = np.mgrid[90:150, 120:180]
    w = np.clip(patch, 0, None)
    centroid = np.array([(w * uu).sum(), (w * vv).sum()]) / w.sum()
    assert np.linalg.norm(centroid - d.center_px) < 0.05
    # the rim (half-height contour of the alpha) encloses about pi r^2
    rim = 255 * (0.6 - 0.2) * 0.5
    assert np.sum(patch > rim) == pytest.approx(np.pi * 9.0 ** 2, rel=0.06)


def test_random_distractors(rig):
    rng = np.random.default_rng(4)
    T = random_tool_pose(rng)
    ds = random_distractors(rng, 6, T, near_tool_prob=1.0)
    assert len(ds) == 12 and sum(d.camera == 0 for d in ds) == 6
    tool = load_tool()
    for d in ds:
        P = transform_points(T_cami_cam(rig, d.camera) @ T, tool.P_tool)
        uv = rig.camera(d.camera).project(P)
        gap = np.linalg.norm(uv - d.center_px, axis=1).min()
        assert gap < 45 + 20 + 30 and 4.0 <= d.radius_px <= 20.0
    far = random_distractors(rng, 40)
    assert all(0 <= d.center_px[0] < 1920 and 0 <= d.center_px[1] < 1080 for d in far)


def test_bad_inputs_raise_typed_errors(rig):
    from pbd_robot.errors import InputError
    with pytest.raises(InputError, match="metres"):
        render_chessboard(rig, np.eye(4), np.random.default_rng(0), square_m=25.0)
    with pytest.raises(InputError, match="marker 9"):
        Scene(np.eye(4), occluders=(Occluder(0, 9, 0.5),))
    with pytest.raises(InputError, match="fraction"):
        Scene(np.eye(4), occluders=(Occluder(0, 1, 1.5),))
    with pytest.raises(InputError, match="4x4"):
        Scene(np.eye(3))
    with pytest.raises(InputError, match="radius_px"):
        Scene(np.eye(4), distractors=(Distractor(0, (10.0, 10.0), 0.0),))

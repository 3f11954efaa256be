"""Camera-to-robot calibration: bounds on noisy synthetic cells with ground truth, outlier
detection, degenerate input, the handeye.yaml round trip and the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from pbd_robot import testing
from pbd_robot.bench import handeye as bench
from pbd_robot.cli import main
from pbd_robot.errors import CalibrationError, InputError
from pbd_robot.geometry import inv_T, make_T, pose_error
from pbd_robot.handeye import (METHOD_ROBOT_HELD, METHOD_TOUCH, calibrate_robot_held, calibrate_touch_points,
                               closed_form_axzb, generate_calibration_poses, pose_diversity)
from pbd_robot.handeye_files import load_handeye, load_pose_pairs, save_handeye

SEEDS = (1, 2, 3, 4, 5)


def cell_and_pairs(seed, outlier=None, noise=True):
    rng = np.random.default_rng(seed)
    cell = testing.random_handeye_truth(rng)
    if noise:
        A, B = testing.simulate_pairs(cell, rng, 15, outlier=outlier)
    else:
        A = np.array(generate_calibration_poses(cell.center_base, 15, T_flange_tool=cell.T_flange_tool))
        B = np.array([inv_T(cell.T_base_cam) @ a @ cell.T_flange_tool for a in A])
    return cell, A, B


def errors_mm_deg(T, T_true):
    dt, dr = pose_error(T, T_true)
    return dt * 1e3, math.degrees(dr)


# ------------------------------------------------------------------ robot-held tool

def test_exact_data_recovered_by_closed_form_and_refinement():
    cell, A, B = cell_and_pairs(7, noise=False)
    X, Z = closed_form_axzb(A, B)
    assert errors_mm_deg(Z, cell.T_base_cam)[0] < 1e-6 and errors_mm_deg(X, cell.T_flange_tool)[0] < 1e-6
    res = calibrate_robot_held(A, B, leave_one_out=False)
    assert errors_mm_deg(res.T_base_cam, cell.T_base_cam)[0] < 1e-5
    assert res.rms_position_m < 1e-8 and not res.dropped


def test_noisy_pairs_error_bounds_and_better_than_opencv():
    ours, best_cv = [], []
    for seed in SEEDS:
        cell, A, B = cell_and_pairs(seed)
        res = calibrate_robot_held(A, B, leave_one_out=False)
        e_mm, e_deg = errors_mm_deg(res.T_base_cam, cell.T_base_cam)
        assert e_mm < 2.5 and e_deg < 0.2, f"seed {seed}: {e_mm:.2f} mm {e_deg:.3f} deg"
        x_mm, x_deg = errors_mm_deg(res.T_flange_tool, cell.T_flange_tool)
        assert x_mm < 1.0 and x_deg < 0.3, f"seed {seed}: T_flange_tool {x_mm:.2f} mm {x_deg:.3f} deg"
        assert not res.dropped, f"seed {seed}: clean pair dropped: {res.dropped}"
        # residuals: 0.3 mm / 0.2 deg per axis tracker noise -> RMS norms near sqrt(3) x that
        assert 0.2e-3 < res.rms_position_m < 0.9e-3 and math.radians(0.15) < res.rms_rotation_rad < math.radians(0.6)
        ours.append(e_mm)
        cv = [errors_mm_deg(bench.opencv_hand_eye(A, B, m), cell.T_base_cam)[0] for _, m in bench.HAND_EYE_METHODS]
        cv += [errors_mm_deg(bench.opencv_robot_world(A, B, m), cell.T_base_cam)[0] for _, m in bench.ROBOT_WORLD_METHODS]
        best_cv.append(min(cv))
    assert np.mean(ours) < 1.5
    assert np.mean(ours) < np.mean(best_cv)


def test_opencv_wrappers_solve_eye_to_hand_exactly():
    cell, A, B = cell_and_pairs(8, noise=False)
    for _, m in bench.HAND_EYE_METHODS:
        assert errors_mm_deg(bench.opencv_hand_eye(A, B, m), cell.T_base_cam)[0] < 0.01
    for _, m in bench.ROBOT_WORLD_METHODS:
        assert errors_mm_deg(bench.opencv_robot_world(A, B, m), cell.T_base_cam)[0] < 0.01


@pytest.mark.parametrize("seed, offset_m, angle_deg", [(11, 10e-3, 2.0), (12, 0.05, 30.0), (13, 3e-3, 0.0)])
def test_outlier_pair_dropped_and_named(seed, offset_m, angle_deg):
    cell, A, B = cell_and_pairs(seed)
    k = 6
    B[k] = testing._gross(B[k], np.random.default_rng(seed), offset_m, math.radians(angle_deg))
    labels = [f"samples.jsonl line {i + 1}" for i in range(len(A))]
    res = calibrate_robot_held(A, B, labels=labels, leave_one_out=True)
    assert [r.index for r in res.dropped] == [k]
    assert res.dropped[0].label == "samples.jsonl line 7" and "disagrees with the fit of the others by" in res.dropped[0].reason
    e_mm, e_deg = errors_mm_deg(res.T_base_cam, cell.T_base_cam)
    assert e_mm < 2.5 and e_deg < 0.2
    assert 0 < res.loo_spread_m < 3e-3 and 0 < res.loo_spread_rad < math.radians(0.2)
    assert res.loo_worst in labels and res.loo_worst != labels[k]


def test_keep_outliers_uses_every_pair():
    cell, A, B = cell_and_pairs(11, outlier=3)
    res = calibrate_robot_held(A, B, drop_outliers=False, leave_one_out=False)
    assert not res.dropped and res.residuals[3].position_m > 3e-3


def test_rotations_about_one_axis_rejected():
    rng = np.random.default_rng(3)
    cell = testing.random_handeye_truth(rng)
    A = np.array([make_T(Rotation.from_rotvec([0, 0, a]).as_matrix() @ np.diag([1.0, -1, -1]),
                         cell.center_base + rng.uniform(-0.1, 0.1, 3)) for a in np.linspace(-1, 1, 12)])
    B = np.array([inv_T(cell.T_base_cam) @ a @ cell.T_flange_tool for a in A])
    with pytest.raises(CalibrationError, match="about one axis"):
        calibrate_robot_held(A, B)
    A_t = np.array([make_T(np.diag([1.0, -1, -1]), cell.center_base + rng.uniform(-0.1, 0.1, 3)) for _ in range(12)])
    B_t = np.array([inv_T(cell.T_base_cam) @ a @ cell.T_flange_tool for a in A_t])
    with pytest.raises(CalibrationError, match="changes by only"):
        calibrate_robot_held(A_t, B_t)


def test_poor_diversity_warned():
    rng = np.random.default_rng(4)
    cell = testing.random_handeye_truth(rng)
    # mostly about z, a little about x: solvable, but the axes are nearly parallel and the range small
    A = np.array([make_T(Rotation.from_rotvec([0.02 * math.sin(3 * a), 0, 0.2 * a]).as_matrix() @ np.diag([1.0, -1, -1]),
                         cell.center_base + rng.uniform(-0.15, 0.15, 3)) for a in np.linspace(-1, 1, 12)])
    B = np.array([inv_T(cell.T_base_cam) @ a @ cell.T_flange_tool for a in A])
    res = calibrate_robot_held(A, B, leave_one_out=False)
    text = " ".join(res.warnings)
    assert "rotation axes nearly parallel" in text and "small rotation range" in text
    rng_rad, spread = pose_diversity(A)
    assert math.degrees(rng_rad) < 30 and math.degrees(spread) < 10
    good = calibrate_robot_held(*cell_and_pairs(5)[1:], leave_one_out=False)
    assert not any("parallel" in w or "range" in w for w in good.warnings)


def test_bad_samples_named():
    cell, A, B = cell_and_pairs(9, noise=False)
    labels = [f"s.jsonl line {i + 1}" for i in range(15)]
    bad = B.copy()
    bad[4, :3, :3] *= 1.01
    with pytest.raises(InputError, match=r"s.jsonl line 5: T_cam_tool is not a rigid transform"):
        calibrate_robot_held(A, bad, labels=labels)
    bad = A.copy()
    bad[2, 0, 3] = np.nan
    with pytest.raises(InputError, match=r"s.jsonl line 3: T_base_flange contains NaN"):
        calibrate_robot_held(bad, B, labels=labels)
    with pytest.raises(InputError, match="same N"):
        calibrate_robot_held(A, B[:-1])
    with pytest.raises(InputError, match=r"\(N, 4, 4\)"):
        calibrate_robot_held(A[:, :3], B[:, :3])
    with pytest.raises(CalibrationError, match="at least 5"):
        calibrate_robot_held(A[:4], B[:4])


# ------------------------------------------------------------------ pose generation

def test_generated_poses_diverse_and_around_centre():
    center = np.array([0.45, 0.1, 0.3])
    X = make_T(np.eye(3), [0.01, 0.0, 0.15])
    poses = generate_calibration_poses(center, 15, T_flange_tool=X)
    assert len(poses) == 15
    rng_rad, spread = pose_diversity(np.array(poses))
    assert math.degrees(rng_rad) > 40 and math.degrees(spread) > 15
    tips = np.array([T @ X for T in poses])[:, :3, 3]
    assert np.all(np.linalg.norm(tips - center, axis=1) <= 0.2 + 1e-9)
    assert np.linalg.norm(tips.mean(axis=0) - center) < 0.08
    # a reachability filter is respected and still leaves a diverse set
    calls = []

    def reachable(T):
        calls.append(1)
        return bool(T[1, 3] < center[1] + 0.05)

    kept = generate_calibration_poses(center, 12, T_flange_tool=X, reachable=reachable)
    assert len(kept) == 12 and all(T[1, 3] < center[1] + 0.05 for T in kept) and len(calls) > 12
    with pytest.raises(CalibrationError, match="reachable"):
        generate_calibration_poses(center, 12, reachable=lambda T: False, max_candidates=100)
    with pytest.raises(InputError, match=">= 12"):
        generate_calibration_poses(center, 8)


# ------------------------------------------------------------------ touch points

def test_touch_points_bound_and_outlier_named():
    errs = []
    for seed in SEEDS:
        rng = np.random.default_rng(seed)
        cell = testing.random_handeye_truth(rng)
        P_base, P_cam = testing.simulate_touch(cell, rng, 8)
        res = calibrate_touch_points(P_base, P_cam)
        assert res.method == METHOD_TOUCH and not res.dropped
        e_mm, e_deg = errors_mm_deg(res.T_base_cam, cell.T_base_cam)
        assert e_mm < 4.0 and e_deg < 0.3, f"seed {seed}: {e_mm:.2f} mm {e_deg:.3f} deg"
        errs.append(e_mm)
        P_base, P_cam = testing.simulate_touch(cell, rng, 8, outlier=2)
        res = calibrate_touch_points(P_base, P_cam, labels=[f"p.jsonl line {i + 1}" for i in range(8)])
        assert [r.label for r in res.dropped] == ["p.jsonl line 3"]
        assert errors_mm_deg(res.T_base_cam, cell.T_base_cam)[0] < 4.0
        assert res.residuals[2].position_m > 5e-3
    assert np.mean(errs) < 2.0


def test_touch_points_geometry_checks():
    rng = np.random.default_rng(21)
    cell = testing.random_handeye_truth(rng)
    line = cell.center_base + np.linspace(-0.2, 0.2, 6)[:, None] * [1.0, 0.5, 0.0]
    with pytest.raises(CalibrationError, match="collinear"):
        calibrate_touch_points(line, (inv_T(cell.T_base_cam) @ np.c_[line, np.ones(6)].T).T[:, :3])
    plane = cell.center_base + np.c_[rng.uniform(-0.2, 0.2, (8, 2)), np.zeros(8)]
    P_cam = (inv_T(cell.T_base_cam) @ np.c_[plane, np.ones(8)].T).T[:, :3] + rng.normal(scale=2e-4, size=(8, 3))
    res = calibrate_touch_points(plane, P_cam)
    assert any("coplanar" in w for w in res.warnings)
    assert errors_mm_deg(res.T_base_cam, cell.T_base_cam)[0] < 4.0
    with pytest.raises(CalibrationError, match="at least 4"):
        calibrate_touch_points(plane[:3], P_cam[:3])
    bad = P_cam.copy()
    bad[5, 1] = np.inf
    with pytest.raises(InputError, match="point 5: p_cam"):
        calibrate_touch_points(plane, bad)


# ------------------------------------------------------------------ file

def test_handeye_file_round_trip(tmp_path):
    cell, A, B = cell_and_pairs(11, outlier=2)
    res = calibrate_robot_held(A, B)
    path = save_handeye(res, tmp_path / "calib" / "handeye.yaml")
    doc = yaml.safe_load(path.read_text())
    assert doc["format"] == "pbd-robot.handeye" and doc["version"] == 1 and doc["method"] == METHOD_ROBOT_HELD
    assert doc["samples"]["dropped_samples"][0]["index"] == 2
    back = load_handeye(path)
    assert np.allclose(back.T_base_cam, res.T_base_cam, atol=1e-12)
    assert np.allclose(back.T_flange_tool, res.T_flange_tool, atol=1e-12)
    assert [r.used for r in back.residuals] == [r.used for r in res.residuals]
    assert np.allclose([r.position_m for r in back.residuals], [r.position_m for r in res.residuals])
    assert back.dropped[0].reason == res.dropped[0].reason
    assert math.isclose(back.loo_spread_m, res.loo_spread_m) and back.date == res.date

    touch = calibrate_touch_points(*testing.simulate_touch(cell, np.random.default_rng(1), 8))
    back = load_handeye(save_handeye(touch, tmp_path / "touch.yaml"))
    assert back.T_flange_tool is None and back.rms_rotation_rad is None
    assert np.allclose(back.T_base_cam, touch.T_base_cam, atol=1e-12)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(version=2), "version 2"),
    (lambda d: d.update(format="other"), "format must be"),
    (lambda d: d["T_base_cam"][0].__setitem__(0, 2.0), "T_base_cam must be a 4x4 rigid"),
    (lambda d: d.update(T_base_cam=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "T_base_cam must have shape 4x4, got 3x3"),
    (lambda d: d.pop("T_flange_tool"), "missing field 'T_flange_tool'"),
    (lambda d: d.update(method="magic"), "method must be one of"),
])
def test_handeye_file_validation(tmp_path, edit, message):
    cell, A, B = cell_and_pairs(5)
    path = save_handeye(calibrate_robot_held(A, B, leave_one_out=False), tmp_path / "h.yaml")
    doc = yaml.safe_load(path.read_text())
    edit(doc)
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(InputError, match=message):
        load_handeye(path)


# ------------------------------------------------------------------ CLI

def write_samples(path, A, B):
    path.write_text("".join(json.dumps({"T_base_flange": a.tolist(), "T_cam_tool": b.tolist()}) + "\n"
                            for a, b in zip(A, B)))


def test_cli_handeye_and_touch(tmp_path, capsys):
    cell, A, B = cell_and_pairs(11, outlier=4)
    samples = tmp_path / "samples.jsonl"
    write_samples(samples, A, B)
    out = tmp_path / "calib" / "handeye.yaml"
    assert main(["calibrate", "handeye", "--samples", str(samples), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"dropped {samples} line 5" in text and "leave-one-out spread" in text and "DROPPED" in text
    assert errors_mm_deg(load_handeye(out).T_base_cam, cell.T_base_cam)[0] < 2.5

    P_base, P_cam = testing.simulate_touch(cell, np.random.default_rng(2), 8)
    points = tmp_path / "points.jsonl"
    points.write_text("".join(json.dumps({"p_base": b.tolist(), "p_cam": c.tolist()}) + "\n\n" for b, c in zip(P_base, P_cam)))
    assert main(["calibrate", "touch", "--points", str(points), "--out", str(out)]) == 0
    assert "RMS" in capsys.readouterr().out
    res = load_handeye(out)
    assert res.method == METHOD_TOUCH and errors_mm_deg(res.T_base_cam, cell.T_base_cam)[0] < 4.0
    assert [r.label for r in res.residuals][:2] == [f"{points} line 1", f"{points} line 3"]


@pytest.mark.parametrize("mangle, message", [
    (lambda lines: lines.__setitem__(2, lines[2][:-5] + "\n"), "line 3: not valid JSON"),
    (lambda lines: lines.__setitem__(-1, lines[-1][:40]), "line 15: truncated last line"),
    (lambda lines: lines.__setitem__(6, json.dumps({"T_base_flange": [[1, 0, 0, 0]] * 3, "T_cam_tool": np.eye(4).tolist()}) + "\n"),
     "line 7: T_base_flange must have shape 4x4, got 3x4"),
    (lambda lines: lines.__setitem__(8, json.dumps({"T_base_flange": np.eye(4).tolist()}) + "\n"), "line 9: missing 'T_cam_tool'"),
    (lambda lines: lines.__setitem__(9, json.dumps({"T_base_flange": (2 * np.eye(4)).tolist(),
                                                    "T_cam_tool": np.eye(4).tolist()}) + "\n"),
     "line 10: T_base_flange is not a rigid transform"),
    (lambda lines: lines.__setitem__(1, "[1, 2]\n"), "line 2: expected a JSON object"),
    (lambda lines: lines.__delitem__(slice(4, None)), "at least 5"),
])
def test_cli_malformed_samples(tmp_path, capsys, mangle, message):
    cell, A, B = cell_and_pairs(6, noise=False)
    samples = tmp_path / "samples.jsonl"
    write_samples(samples, A, B)
    lines = samples.read_text().splitlines(keepends=True)
    mangle(lines)
    samples.write_text("".join(lines))
    out = tmp_path / "h.yaml"
    assert main(["calibrate", "handeye", "--samples", str(samples), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()


def test_cli_malformed_points(tmp_path, capsys):
    points = tmp_path / "points.jsonl"
    points.write_text('{"p_base": [0, 0, 0], "p_cam": [0, 0]}\n')
    assert main(["calibrate", "touch", "--points", str(points)]) == 1
    assert "line 1: p_cam must have shape 3, got 2" in capsys.readouterr().err


def test_load_pose_pairs_skips_blank_lines(tmp_path):
    cell, A, B = cell_and_pairs(6, noise=False)
    path = tmp_path / "s.jsonl"
    write_samples(path, A[:3], B[:3])
    path.write_text("\n" + path.read_text().replace("\n", "\n\n"))
    A2, B2, labels = load_pose_pairs(path)
    assert np.allclose(A2, A[:3]) and np.allclose(B2, B[:3])
    assert labels == [f"{path} line 2", f"{path} line 4", f"{path} line 6"]


def test_bench_smoke(tmp_path):
    results = bench.run(trials=1, seed=3)
    assert set(results["methods"]) >= {"pbd-robot", "cv2.calibrateHandEye TSAI", "cv2.calibrateRobotWorldHandEye LI"}
    ours = results["methods"]["pbd-robot"]["clean"]
    assert ours["median_mm"] < 2.5 and results["pbd_robot"]["outlier_detected_rate"] == 1.0
    # the tracker's noise half and double the solver's prior: reported, and still found
    mm = results["prior_mismatch"]
    assert set(mm) == {"0.5", "2"} and mm["0.5"]["clean"]["median_mm"] < 2.5 and mm["2"]["clean"]["median_mm"] < 5.0


def test_cli_rejects_bad_noise(tmp_path, capsys):
    cell, A, B = cell_and_pairs(6, noise=False)
    samples = tmp_path / "samples.jsonl"
    write_samples(samples, A, B)
    assert main(["calibrate", "handeye", "--samples", str(samples), "--noise-deg", "0", "--out", str(tmp_path / "h.yaml")]) == 1
    assert "--noise-deg must be a positive number" in capsys.readouterr().err

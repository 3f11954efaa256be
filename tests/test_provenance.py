"""The robot's TCP in every plan, and where calibrations come from (provenance records,
the synthetic calibration kept to the synthetic cell)."""

import math
from pathlib import Path

import numpy as np
import pytest

from pbd_robot.testing import synthetic_demo
from pbd_robot.cli import main
from pbd_robot.demonstration import save_demo
from pbd_robot.export import load_trajectory, save_trajectory
from pbd_robot.geometry import closest_on_polyline, make_T, matrix_from_rotvec, transform_points
from pbd_robot.handeye import calibrate_touch_points
from pbd_robot.handeye_files import save_handeye
from pbd_robot.kinematics import load_robot
from pbd_robot.provenance import SYNTHETIC, handeye_record, stereo_record
from pbd_robot.resources import packaged_file
from pbd_robot.tcp import check_active_tcp, parse_tcp
from pbd_robot.trajectory import PlanRequest, plan
from pbd_robot.trajectory.filtering import FilterSettings, smooth_path, tcp_poses
from pbd_robot.trajectory.deviation import rotation_deviation
from scipy.spatial.transform import Rotation


@pytest.fixture(scope="module")
def demo_and_cam():
    sd = synthetic_demo(np.random.default_rng(5), "continuous", n_samples=420)
    return sd.demo, sd.T_base_cam


def _touch_calibration(T_base_cam, path):
    rng = np.random.default_rng(0)
    P_base = rng.uniform([0.3, -0.2, 0.1], [0.6, 0.2, 0.4], (8, 3))
    P_cam = transform_points(np.linalg.inv(T_base_cam), P_base)
    return save_handeye(calibrate_touch_points(P_base, P_cam), path)


@pytest.mark.parametrize("tcp", ["0,0,0.15,0,0,0", "0.02,-0.01,0.12,0.25,-0.2,0.4"])
def test_planned_samples_times_the_tcp_follow_the_smoothed_path(tcp, demo_and_cam):
    """FK(q) of every planned sample times the TCP (computed here from the flange model,
    not the planner's TCP model) stays within 0.5 mm / 0.5 deg of the smoothed path."""
    demo, T_base_cam = demo_and_cam
    T_flange_tcp = parse_tcp(tcp)
    flange = load_robot("ur5e")
    res = plan(PlanRequest(demo=demo, robot=flange.with_tcp(T_flange_tcp), T_base_cam=T_base_cam,
                           tcp_source=f"--tcp {tcp}"))
    tr = res.trajectory
    np.testing.assert_array_equal(tr.provenance.T_flange_tcp, T_flange_tcp)
    T = np.stack([flange.fk(q) for q in tr.q]) @ T_flange_tcp
    f = FilterSettings()
    ref = smooth_path(demo.times, tcp_poses(demo, T_base_cam), f.smooth_window_s, f.smooth_order, f.smooth_rot_window_s)
    dist = closest_on_polyline(T[:, :3, 3], ref[:, :3, 3])[0]
    rot = rotation_deviation(T[:, :3, 3], Rotation.from_matrix(T[:, :3, :3]), ref[:, :3, 3],
                              Rotation.from_matrix(ref[:, :3, :3]))
    assert dist.max() <= 0.5e-3, dist.max()
    assert rot <= math.radians(0.5), math.degrees(rot)
    # the TCP offset matters: the flange itself is far off the path
    assert closest_on_polyline(np.stack([flange.fk(q) for q in tr.q[::50]])[:, :3, 3], ref[:, :3, 3])[0].min() > 0.08
    # the file keeps it, and it is part of the hash
    assert tr.provenance.tcp_source == f"--tcp {tcp}"
    other = plan(PlanRequest(demo=demo, robot=flange.with_tcp(T_flange_tcp), T_base_cam=T_base_cam,
                             tcp_source="elsewhere"))
    assert other.trajectory.trajectory_hash != tr.trajectory_hash


def test_plan_cli_tcp_default_and_provenance(tmp_path, capsys, demo_and_cam):
    demo, T_base_cam = demo_and_cam
    demo_path = save_demo(demo, tmp_path / "d.jsonl")
    he = _touch_calibration(T_base_cam, tmp_path / "he.yaml")
    out = tmp_path / "t.json"
    # touch points: no T_flange_tool, the TCP must be given
    assert main(["plan", str(demo_path), "--handeye", str(he), "--out", str(out)]) == 1
    assert "--tcp x,y,z,rx,ry,rz" in capsys.readouterr().err
    tcp_file = tmp_path / "tcp.yaml"
    tcp_file.write_text("format: pbd-robot.tcp\nversion: 1\nxyz_m: [0, 0, 0.1]\nrotvec_rad: [0, 0, 0.5]\n")
    assert main(["plan", str(demo_path), "--handeye", str(he), "--tcp-file", str(tcp_file), "--out", str(out)]) == 0
    tr = load_trajectory(out)
    np.testing.assert_allclose(tr.provenance.T_flange_tcp, make_T(matrix_from_rotvec([0, 0, 0.5]), [0, 0, 0.1]))
    assert tr.provenance.tcp_source == f"TCP file {tcp_file}"
    (he_rec,) = tr.provenance.calibrations     # the demo records none; the hand-eye file it was planned with
    assert he_rec == handeye_record(he, "touch-points")
    assert save_trajectory(tr, tmp_path / "again.json") and load_trajectory(tmp_path / "again.json").provenance.calibrations == (he_rec,)
    # an edited TCP is refused (hash)
    text = out.read_text().replace('"tcp_source":"TCP file', '"tcp_source":"edited')
    (tmp_path / "edited.json").write_text(text)
    assert main(["dry-run", str(tmp_path / "edited.json")]) == 1
    assert "trajectory_hash does not match" in capsys.readouterr().err


def _demo_from(tmp_path, demo, source_kind, stereo_method):
    """A demonstration file recorded from ``source_kind`` with a stereo calibration of ``stereo_method``."""
    stereo = tmp_path / f"stereo-{stereo_method}.yaml"
    stereo.write_text(packaged_file("calib", "stereo.yaml").read_text().replace(SYNTHETIC, stereo_method))
    meta = {"source_kind": source_kind, "calibrations": [stereo_record(stereo).to_dict()]}
    from pbd_robot.demonstration import Demonstration
    d = Demonstration.from_arrays(demo.times, demo.T_cam_tool, metadata=meta)
    return save_demo(d, tmp_path / f"{source_kind}-{stereo_method}.jsonl")


def test_synthetic_calibration_serves_only_the_synthetic_cell(tmp_path, capsys, demo_and_cam):
    demo, T_base_cam = demo_and_cam
    he_real = _touch_calibration(T_base_cam, tmp_path / "he.yaml")
    # taught from cameras, planned on the shipped (synthetic) hand-eye file: refused
    cams = _demo_from(tmp_path, demo, "cameras", "chessboard")
    assert main(["plan", str(cams), "--tcp", "0,0,0.1,0,0,0", "--out", str(tmp_path / "a.json")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and SYNTHETIC in err and "handeye" in err and "taught from cameras" in err
    # ... or resting on the synthetic stereo calibration: refused, by replay DEMO the same way
    cams_syn = _demo_from(tmp_path, demo, "cameras", SYNTHETIC)
    assert main(["replay", str(cams_syn), "--handeye", str(he_real), "--tcp", "0,0,0.1,0,0,0", "--yes"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and SYNTHETIC in err and "stereo" in err
    assert not (tmp_path / f"cameras-{SYNTHETIC}.trajectory.json").exists()
    # real calibrations: planned
    assert main(["plan", str(cams), "--handeye", str(he_real), "--tcp", "0,0,0.1,0,0,0",
                 "--out", str(tmp_path / "ok.json")]) == 0
    assert [r.method for r in load_trajectory(tmp_path / "ok.json").provenance.calibrations] == ["chessboard",
                                                                                               "touch-points"]
    # the synthetic source on the synthetic calibration: planned, and refused on any UR
    # (the default teach recording: the synthetic rig, the shipped calibrations)
    syn = Path(__file__).parent / "data" / "teach_default.jsonl"
    assert main(["plan", str(syn), "--out", str(tmp_path / "syn.json")]) == 0
    capsys.readouterr()
    tr = load_trajectory(tmp_path / "syn.json")
    assert {r.method for r in tr.provenance.calibrations} == {SYNTHETIC}
    assert main(["replay", str(tmp_path / "syn.json"), "--robot", "ur://127.0.0.9", "--yes"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and SYNTHETIC in err and "ur://127.0.0.9" in err and "cannot connect" not in err


def _samples_file(path, T_base_cam, source_kind, source_name):
    """A samples file as ``calibrate handeye --record`` writes it (header_for, then one pair a
    line), of the synthetic cell's geometry: flange poses from the generator, tool poses
    seen through T_base_cam with the tool 0.15 m out on the flange."""
    import json

    from pbd_robot.handeye import generate_calibration_poses
    from pbd_robot.handeye_files import SAMPLES_FORMAT
    from pbd_robot.handeye_record import header_for
    X = make_T(matrix_from_rotvec(np.array([0.1, -0.2, 0.3])), [0.01, 0.02, 0.15])
    A = generate_calibration_poses(np.array([0.45, 0.1, 0.25]), 14, T_flange_tool=X, seed=3)
    header = {"format": SAMPLES_FORMAT, "version": 1,
              **header_for("sim", "ur5e", "generated", source_name, None, None, source_kind)}
    lines = [json.dumps(header)] + [json.dumps({"T_base_flange": np.asarray(a).tolist(),
                                                "T_cam_tool": (np.linalg.inv(T_base_cam) @ a @ X).tolist()})
                                    for a in A]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_calibration_from_samples_of_the_synthetic_rig_serves_only_the_synthetic_cell(tmp_path, capsys,
                                                                                         demo_and_cam):
    """calibrate handeye --samples of a file recorded with --source sim: method robot-held-tool, but
    the file keeps that its samples are synthetic (samples.source_kind), the trajectory's record
    too, and a replay of it on a UR is refused naming the file; samples from cameras are not."""
    from pbd_robot.handeye_files import load_handeye
    from pbd_robot.provenance import SYNTHETIC_SOURCE, samples_source_kind
    demo, T_base_cam = demo_and_cam
    sim = _samples_file(tmp_path / "sim.jsonl", T_base_cam, SYNTHETIC_SOURCE, "synthetic rig (live)")
    cams = _samples_file(tmp_path / "cams.jsonl", T_base_cam, "cameras", "cameras 0,1")
    assert samples_source_kind(sim) == SYNTHETIC_SOURCE and samples_source_kind(cams) == "cameras"
    # a header written before source_kind was recorded: the synthetic rig by its name
    old = tmp_path / "old.jsonl"
    old.write_text(sim.read_text().replace('"source_kind": "synthetic", ', ""))
    assert '"source_kind"' not in old.read_text().splitlines()[0] and samples_source_kind(old) == SYNTHETIC_SOURCE
    for name in ("sim", "cams"):
        assert main(["calibrate", "handeye", "--samples", str(tmp_path / f"{name}.jsonl"),
                     "--out", str(tmp_path / f"he-{name}.yaml")]) == 0
    capsys.readouterr()
    he_sim = load_handeye(tmp_path / "he-sim.yaml")
    assert he_sim.method == "robot-held-tool" and he_sim.source_kind == SYNTHETIC_SOURCE
    assert load_handeye(tmp_path / "he-cams.yaml").source_kind == "cameras"
    # a demonstration of the synthetic source on a non-synthetic stereo calibration: planned on either
    d = _demo_from(tmp_path, demo, SYNTHETIC_SOURCE, "chessboard")
    for name in ("sim", "cams"):
        assert main(["plan", str(d), "--handeye", str(tmp_path / f"he-{name}.yaml"),
                     "--out", str(tmp_path / f"{name}.json")]) == 0
    capsys.readouterr()
    records = load_trajectory(tmp_path / "sim.json").provenance.calibrations
    assert [(r.method, r.source_kind) for r in records] == [("chessboard", ""), ("robot-held-tool", SYNTHETIC_SOURCE)]
    assert main(["replay", str(tmp_path / "sim.json"), "--robot", "ur://127.0.0.9", "--yes"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "he-sim.yaml" in err and "synthetic rig" in err and "cannot connect" not in err
    # the one from camera samples is not refused for its provenance (it gets as far as connecting)
    assert main(["replay", str(tmp_path / "cams.json"), "--robot", "ur://127.0.0.9", "--yes"]) == 1
    assert "synthetic" not in capsys.readouterr().err
    # and a demonstration taught from cameras is not planned on the synthetic samples' calibration
    real = _demo_from(tmp_path, demo, "cameras", "chessboard")
    assert main(["plan", str(real), "--handeye", str(tmp_path / "he-sim.yaml"), "--out", str(tmp_path / "r.json")]) == 1
    assert "synthetic rig" in capsys.readouterr().err


def test_active_tcp_comparison():
    T = parse_tcp("0,0,0.15,0,0,0")
    assert check_active_tcp(parse_tcp("0,0,0.1504,0,0,0.0017"), T, "ur://x") == ""
    with pytest.raises(Exception, match=r"differs .* by 0\.60 mm .* not moved"):
        check_active_tcp(parse_tcp("0,0,0.1506,0,0,0"), T, "ur://x")
    with pytest.raises(Exception, match=r"0\.11 deg"):
        check_active_tcp(parse_tcp("0,0,0.15,0.002,0,0"), T, "ur://x")
    assert "moving anyway" in check_active_tcp(parse_tcp("0,0,0.1,0,0,0"), T, "ur://x", mismatch_ok=True)
    for bad in ("0,0,0.1", "0,0,a,0,0,0", "0,0,150,0,0,0"):
        with pytest.raises(Exception, match="--tcp"):
            parse_tcp(bad)

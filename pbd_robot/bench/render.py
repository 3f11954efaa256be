"""``pbd-robot bench render``: speed and exactness of the synthetic stereo rig.

Speed: seconds per 1920x1080 stereo pair of the tool (random pose, lighting, stray
reflections, one occluder in a third of the pairs) and per chessboard pair, also as a
ratio to a yardstick measured in the same run (one full-image pass of what any renderer
must do per pair: two 1920x1080 Gaussian noise fields plus two Gaussian blurs).
Exactness: a 20 mm sphere 0.5 m away at several places in the default (distorted) left
camera, rendered without noise and blur under ambient light; its coverage read back from
the 8-bit image against the analytic outline (forward-projected tangent circle): area
error [%] and centroid error [px], and the offset between that centroid and the
projection of the sphere's centre that a naive ground truth would use.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from ..geometry import make_T
from ..sim.chessboard import random_board_poses, render_chessboard
from ..sim.random_scenes import random_distractors, random_tool_pose
from ..sim.stereo_rig import (LIGHTING_CONDITIONS, Lighting, Occluder, Scene, default_rig, polygon_area_centroid,
                              project_markers, render_stereo, render_view, sphere_outline)
from ..tool import Marker, Tool, load_tool
from ..vision.camera import StereoRig
from . import format_table, write_results


def _yardstick(rng: np.random.Generator, width: int, height: int) -> float:
    t0 = time.perf_counter()
    for _ in range(2):
        img = rng.standard_normal((height, width), dtype=np.float32)
        cv2.GaussianBlur(img, (0, 0), 0.7)
    return time.perf_counter() - t0


def _exactness(rig: StereoRig) -> list[dict]:
    camera = rig.left
    flat = Lighting(direction=(0.0, 0.0, -1.0), intensity=0.0, ambient=1.0, specular=0.0, noise_sigma=0.0,
                    blur_sigma=0.0, background=0.4)
    bg = 255 * 0.4 * 0.5
    mono = StereoRig(camera, camera, np.eye(3), np.array([-0.03, 0.0, 0.0]))
    rows = []
    for c in ([0.0, 0.0, 0.5], [0.065, 0.045, 0.5], [0.17, 0.095, 0.5], [-0.15, 0.08, 0.45], [0.25, -0.14, 0.7]):
        c = np.array(c)
        tool = Tool((Marker(1, 0.02, np.zeros(3)),), "one sphere")
        scene = Scene(make_T(np.eye(3), c), tool=tool, lighting=flat, background_seed=None, body=False)
        img = render_view(mono, scene, 0, np.random.default_rng(0)).astype(np.float64)
        fg = np.median(img[img > 0.5 * (img.max() + bg)])
        cov = np.clip((img - bg) / (fg - bg), 0.0, 1.0)
        vv, uu = np.mgrid[0:img.shape[0], 0:img.shape[1]]
        area = cov.sum()
        centroid = np.array([(cov * uu).sum(), (cov * vv).sum()]) / area
        ref_area, ref_c = polygon_area_centroid(sphere_outline(camera, c, 0.02, 4096))
        rows.append({"center_m": c, "radius_px": float(np.sqrt(ref_area / np.pi)),
                     "area_error_pct": float(100 * (area - ref_area) / ref_area),
                     "centroid_error_px": float(np.linalg.norm(centroid - ref_c)),
                     "outline_vs_center_projection_px": float(np.linalg.norm(ref_c - camera.project(c)[0]))})
    return rows


def run(pairs: int = 20, boards: int = 5, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    rig = default_rig()
    tool = load_tool()
    t0 = time.perf_counter()
    render_stereo(rig, Scene(random_tool_pose(rng, 45.0, rig), tool), rng)      # builds the ray maps once
    setup_s = time.perf_counter() - t0
    names = sorted(LIGHTING_CONDITIONS)
    pair_s, truth_s, yard_s = [], [], []
    for i in range(pairs):
        T = random_tool_pose(rng, 45.0, rig)
        occ = (Occluder(int(rng.integers(2)), int(rng.choice(tool.ids)), float(rng.uniform(0.2, 1.0)),
                        float(rng.uniform(0, 360))),) if i % 3 == 0 else ()
        scene = Scene(T, tool, LIGHTING_CONDITIONS[names[i % len(names)]],
                      random_distractors(rng, int(rng.integers(0, 5)), T, rig, tool), occ, background_seed=i % 4)
        t0 = time.perf_counter()
        render_stereo(rig, scene, rng)
        pair_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        project_markers(rig, scene)
        truth_s.append(time.perf_counter() - t0)
        yard_s.append(_yardstick(rng, rig.left.width, rig.left.height))
    board_s = []
    for T in random_board_poses(rng, boards, rig):
        t0 = time.perf_counter()
        render_chessboard(rig, T, rng)
        board_s.append(time.perf_counter() - t0)
    yard = float(np.median(yard_s))
    return {
        "pairs": pairs, "boards": boards, "seed": seed,
        "first_pair_s (ray maps built)": setup_s,
        "tool_pair_s_median": float(np.median(pair_s)), "tool_pair_s_max": float(np.max(pair_s)),
        "ground_truth_s_median": float(np.median(truth_s)),
        "chessboard_pair_s_median": float(np.median(board_s)) if board_s else float("nan"),
        "yardstick_s_median": yard,
        "tool_pair_over_yardstick": float(np.median(pair_s)) / yard,
        "chessboard_pair_over_yardstick": (float(np.median(board_s)) / yard) if board_s else float("nan"),
        "exactness": _exactness(rig),
    }


def report(results: dict) -> str:
    speed = format_table(
        "synthetic rig: speed (1920x1080 stereo pairs)", ["what", "seconds", "x yardstick"],
        [["tool pair (median)", results["tool_pair_s_median"], results["tool_pair_over_yardstick"]],
         ["tool pair (max)", results["tool_pair_s_max"], results["tool_pair_s_max"] / results["yardstick_s_median"]],
         ["ground truth (project_markers)", results["ground_truth_s_median"], ""],
         ["chessboard pair (median)", results["chessboard_pair_s_median"], results["chessboard_pair_over_yardstick"]],
         ["first pair (builds ray maps)", results["first_pair_s (ray maps built)"], ""],
         ["yardstick (2x noise + blur)", results["yardstick_s_median"], 1.0]])
    exact = format_table(
        "exactness: 20 mm sphere, default left camera (distorted), ambient light, no noise/blur",
        ["centre [m]", "radius px", "area err %", "centroid err px", "outline vs centre proj px"],
        [[" ".join(f"{x:+.3f}" for x in r["center_m"]), f"{r['radius_px']:.1f}", f"{r['area_error_pct']:+.4f}",
          f"{r['centroid_error_px']:.4f}", f"{r['outline_vs_center_projection_px']:.3f}"] for r in results["exactness"]])
    return speed + "\n\n" + exact


def main(pairs: int = 20, boards: int = 5, seed: int = 0, out: str | None = None) -> int:
    results = run(pairs, boards, seed)
    print(report(results))
    path = write_results("render", results, out)
    print(f"\nwritten {path}")
    return 0

"""Frame pair -> teaching-tool pose, with quality figures.

From scratch: detect (Hough + sub-pixel outline cones) -> match (epipolar + size) ->
triangulate -> identify (sizes + the tool's distances) -> initial pose (Kabsch) -> the
other markers looked for at their predicted outlines (one image is enough) -> refinement
of the 6 pose parameters on the reprojection error of the sphere centres in both images
-> every outline re-measured with its now known size (removes most of a dark limb's bias),
kept if the tool's geometry fits better -> quality (markers used, fit residual,
reprojection RMS).
With the previous pose the search is local: the outlines are refined from their predicted
places and sizes (no Hough); the whole images are searched only if that fails."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace

import numpy as np

from .geometry import transform_points
from .pose import identify_markers, kabsch, refine_pose
from .tool import Tool
from .vision.camera import RayLookup, StereoRig
from .vision.detect import (Circle, DetectorConfig, adapted_to_noise, estimate_noise, hough_candidates, merge_duplicates,
                            refine_circles, refine_known_size)
from .vision.match import MatchConfig, StereoPoint, match_circles, triangulate
from .errors import TrackingError


@dataclass(frozen=True)
class ToolPose:
    """The tool's pose in one frame pair.

    T_cam_tool : (4, 4) pose of the tool frame (origin at the tip) in the left camera
        frame [m], or None when no pose was found
    markers : ids of the markers the pose rests on
    residual_m : RMS distance between the triangulated marker centres and the tool
        model at the pose [m]
    reproj_px : RMS reprojection error of the marker centres in both images [px]
    """

    T_cam_tool: np.ndarray | None
    markers: tuple[int, ...] = ()
    residual_m: float = float("nan")
    reproj_px: float = float("nan")
    reason: str = ""

    @property
    def valid(self) -> bool:
        return self.T_cam_tool is not None


@dataclass(frozen=True)
class TrackerConfig:
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    distance_tol_m: float = 2.0e-3       # identification: distance between markers vs the tool's
    max_residual_m: float = 1.5e-3       # a pose whose 3-D fit is worse is rejected
    max_reproj_px: float = 1.5           # an observation further off than this is dropped
    min_markers: int = 3
    predict_gate_px: float = 4.0         # a one-image outline within this of its prediction is used
    depth_range_m: tuple[float, float] = (0.3, 3.0)


@dataclass(frozen=True)
class TrackDetails:
    """What the tracker saw, for previews and diagnostics."""

    circles: tuple[list[Circle], list[Circle]]
    matches: list[StereoPoint]
    observations: list[tuple[int, int]]          # (camera, marker index) used in the refinement
    local: bool                                   # found by the local search from the previous pose
    triangulated: dict[int, np.ndarray] = field(default_factory=dict)   # marker index -> p_cam (3,) [m]
    measured: dict[tuple[int, int], Circle] = field(default_factory=dict)  # (camera, marker index) -> the outline the pose used


class Tracker:
    """Tracks the teaching tool in pairs of frames from a calibrated stereo rig."""

    def __init__(self, rig: StereoRig, tool: Tool, config: TrackerConfig | None = None):
        self.rig = rig
        self.tool = tool
        self.config = config or TrackerConfig()
        self._T_cams_cam = [np.eye(4), rig.T_cam2_cam]
        self._f = [rig.left.f_px, rig.right.f_px]
        # The outline radius range of the markers over the working depths.
        z0, z1 = self.config.depth_range_m
        det = self.config.detector
        r_min_px = min(self._f) * tool.radii_m.min() / z1
        r_max_px = max(self._f) * tool.radii_m.max() / z0
        self._detector = DetectorConfig(**{**det.__dict__, "r_min_px": max(det.r_min_px, 0.8 * r_min_px),
                                           "r_max_px": min(det.r_max_px, 1.2 * r_max_px)})
        self._lookup = [RayLookup(rig.left), RayLookup(rig.right)]
        self._configs = [self._detector, self._detector]     # per image, adapted to its noise in track()
        self.last_details: TrackDetails | None = None

    # ------------------------------------------------------------------ public
    def with_right_camera(self, T_cam2_cam: np.ndarray) -> "Tracker":
        """This tracker for one frame pair whose right camera sees the tool from
        ``T_cam2_cam`` (4, 4) instead of the calibration's pose: the tool's motion between
        the two exposures folded into the right camera (see :mod:`pbd_robot.vision.timing`).
        Shares the ray lookups; ``last_details`` is the copy's own."""
        other = copy.copy(self)
        T_cam2_cam = np.asarray(T_cam2_cam, dtype=np.float64)
        other.rig = replace(self.rig, R=T_cam2_cam[:3, :3].copy(), T=T_cam2_cam[:3, 3].copy())
        other._T_cams_cam = [np.eye(4), other.rig.T_cam2_cam]
        return other

    def track(self, left: np.ndarray, right: np.ndarray, previous: ToolPose | None = None) -> ToolPose:
        """Pose of the tool in a frame pair (grey uint8 images of the calibrated size)."""
        self._check_images(left, right)
        self._configs = [adapted_to_noise(self._detector, estimate_noise(img)) for img in (left, right)]
        images = (left, right)
        if previous is not None and previous.valid:
            pose = self._track_local(images, previous.T_cam_tool)
            if pose.valid:
                return pose
        circles = tuple(refine_circles(img, self._lookup[c], hough_candidates(img, self._configs[c]), self._configs[c])
                        for c, img in enumerate(images))
        pose = self._pose_from_circles(circles, images, local=False)
        if pose.valid or not (circles[0] or circles[1]):
            return pose
        # Second look, near what was found: the tool is compact, so its other spheres are
        # within a few hundred pixels. Hough at full resolution there finds the small or
        # faint outlines the reduced image lost.
        circles = tuple(merge_duplicates(circles[c] + self._search_near(img, c, circles[c])) for c, img in enumerate(images))
        return self._pose_from_circles(circles, images, local=False)

    def _search_near(self, image: np.ndarray, c: int, found: list[Circle]) -> list[Circle]:
        if not found:
            return []
        uv = np.array([f.uv for f in found])
        # The tool's size in the image: a found outline of r px is at least as far as the
        # smallest marker would be (z >= f r_min / r), so the tool spans at most
        # extent * r / r_min px; capped for the rare huge stray circle.
        extent_m = 2.0 * np.max(np.linalg.norm(self.tool.P_tool - self.tool.P_tool.mean(axis=0), axis=1))
        r_px = max(f.radius_px for f in found)
        reach = min(600.0, 1.1 * extent_m * r_px / self.tool.radii_m.min())
        h, w = image.shape
        x0, y0 = (np.maximum(uv.min(axis=0) - reach, 0)).astype(int)
        x1, y1 = int(min(uv[:, 0].max() + reach, w)), int(min(uv[:, 1].max() + reach, h))
        cfg = replace(self._configs[c], hough_scale=1.0)
        cand = hough_candidates(image, cfg, roi=(x0, y0, x1, y1))
        new = [q for q in cand if all(np.hypot(q[0] - f.uv[0], q[1] - f.uv[1]) > 0.5 * f.radius_px for f in found)]
        if not new:
            return []
        new = np.array(new)
        extra = refine_circles(image, self._lookup[c], new, cfg)
        # a Hough radius far off the outline: try once more a third larger
        rest = [q for q in new if all(np.hypot(q[0] - e.uv[0], q[1] - e.uv[1]) > 0.5 * e.radius_px for e in extra)]
        if rest:
            bigger = np.array(rest) * [1.0, 1.0, 1.35]
            extra += refine_circles(image, self._lookup[c], bigger, cfg)
        return extra

    # ------------------------------------------------------------------ stages
    def _fit_residual(self, T_cam_tool: np.ndarray, obs: dict, stereo: list[int]) -> tuple[float, np.ndarray]:
        """(RMS distance [m] between the markers seen in both images, triangulated from
        their centre rays, and the tool model at T_cam_tool; those triangulated points
        (len(stereo), 3) in the left camera frame [m])."""
        if not stereo:
            return float("inf"), np.zeros((0, 3))
        x = [np.array([obs[(c, k)].axis[:2] / obs[(c, k)].axis[2] for k in stereo]) for c in range(2)]
        P_tri = triangulate(self.rig, x[0], x[1])
        d = transform_points(T_cam_tool, self.tool.P_tool[stereo]) - P_tri
        return float(np.sqrt(np.mean(np.sum(d ** 2, axis=1)))), P_tri

    def _check_images(self, left: np.ndarray, right: np.ndarray) -> None:
        want = (self.rig.left.height, self.rig.left.width)
        for name, img in (("left", left), ("right", right)):
            if img is None or img.ndim != 2:
                raise TrackingError(f"{name} image must be a grey (H, W) array")
            if img.shape != want:
                raise TrackingError(f"{name} image is {img.shape[1]}x{img.shape[0]} but the calibration is for "
                                    f"{want[1]}x{want[0]}")

    def _predicted_outlines(self, T_cam_tool: np.ndarray) -> list[np.ndarray]:
        """Per camera (K, 3): predicted outline centre and radius [px] of each marker."""
        P_cam = transform_points(T_cam_tool, self.tool.P_tool)
        out = []
        for c in range(2):
            P = transform_points(self._T_cams_cam[c], P_cam)
            uv = self.rig.camera(c).project(P)
            r = self._f[c] * np.arcsin(np.clip(self.tool.radii_m / np.linalg.norm(P, axis=1), 0, 1))
            out.append(np.column_stack([uv, r]))
        return out

    def _track_local(self, images, T_prev) -> ToolPose:
        predicted = self._predicted_outlines(T_prev)
        circles = tuple(refine_circles(img, self._lookup[c], predicted[c], self._configs[c], wide_first=False)
                        for c, img in enumerate(images))
        pose = self._pose_from_circles(circles, images, local=True)
        if pose.valid and len(pose.markers) < min(4, len(self.tool.markers)):
            return ToolPose(None, reason="local search found too few markers")
        return pose

    def _pose_from_circles(self, circles: tuple[list[Circle], list[Circle]], images, local: bool) -> ToolPose:
        cfg = self.config
        tool_P, tool_r = self.tool.P_tool, self.tool.radii_m
        matches = match_circles(self.rig, circles[0], circles[1], tool_r, cfg.match)
        self.last_details = TrackDetails(circles, matches, [], local)
        if len(matches) < cfg.min_markers:
            return ToolPose(None, reason=f"{len(matches)} spheres seen in both images, {cfg.min_markers} needed")
        P = np.array([m.p_cam for m in matches])
        radii = np.array([m.radius_m for m in matches])
        assignment = identify_markers(P, radii, tool_P, tool_r, [(m.left, m.right) for m in matches],
                                      cfg.distance_tol_m, cfg.match.compatible, cfg.min_markers)
        if not assignment:
            return ToolPose(None, reason="no set of spheres matches the tool's geometry")
        ks = sorted(assignment)
        T = kabsch(tool_P[ks], P[[assignment[k] for k in ks]])
        # Observations: both images of every identified marker ...
        obs: dict[tuple[int, int], Circle] = {}
        for k in ks:
            m = matches[assignment[k]]
            obs[(0, k)] = circles[0][m.left]
            obs[(1, k)] = circles[1][m.right]
        # ... plus every other marker at its predicted outline: refined there directly, so
        # a sphere Hough missed, or one seen in one image only, still counts.
        predicted = self._predicted_outlines(T)
        for c in range(2):
            for k in range(len(tool_P)):
                if (c, k) in obs:
                    continue
                u, v, r = predicted[c][k]
                cam = self.rig.camera(c)
                if not (0 <= u < cam.width and 0 <= v < cam.height):
                    continue
                found = refine_circles(images[c], self._lookup[c], np.array([[u, v, r]]), self._configs[c],
                                       wide_first=False)
                if found:
                    circ = found[0]
                    if (np.hypot(*(circ.uv - predicted[c][k, :2])) < cfg.predict_gate_px
                            and 0.65 * r - 1.0 < circ.radius_px < 1.12 * r + 1.0):
                        obs[(c, k)] = circ
        # Refine; drop observations that stay off (a partly hidden outline), refine again.
        keys = list(obs)
        for attempt in range(4):
            observations = [(c, k, obs[(c, k)].axis, obs[(c, k)].sigma_px) for c, k in keys]
            T, res = refine_pose(T, observations, tool_P, self._T_cams_cam, self._f)
            err = np.hypot(res[0::2], res[1::2])
            worst = int(np.argmax(err))
            if err[worst] <= cfg.max_reproj_px or len(keys) <= 2 * cfg.min_markers or attempt == 3:
                break
            keys.pop(worst)
        # Now the markers are known, so is each outline's size (radius and distance): measure
        # every centre again with the size fixed and refine once more; keep whichever set
        # of measurements the tool's geometry fits better in 3-D.
        stereo_now = [k for k in range(len(tool_P)) if (0, k) in keys and (1, k) in keys]
        before = self._fit_residual(T, obs, stereo_now)[0]
        remeasured = dict(obs)
        for c, k in keys:
            P_c = transform_points(self._T_cams_cam[c] @ T, tool_P[k:k + 1])[0]
            alpha = float(np.arcsin(min(1.0, tool_r[k] / np.linalg.norm(P_c))))
            circ = refine_known_size(images[c], self._lookup[c], obs[(c, k)].axis, alpha, self._configs[c])
            if circ is not None:
                remeasured[(c, k)] = circ
        observations = [(c, k, remeasured[(c, k)].axis, remeasured[(c, k)].sigma_px) for c, k in keys]
        T2, res2 = refine_pose(T, observations, tool_P, self._T_cams_cam, self._f)
        if self._fit_residual(T2, remeasured, stereo_now)[0] < before:
            T, res, obs = T2, res2, remeasured
            err = np.hypot(res[0::2], res[1::2])
        markers_used = sorted({k for _, k in keys})
        stereo = [k for k in markers_used if (0, k) in keys and (1, k) in keys]
        if len(markers_used) < cfg.min_markers or len(stereo) < 2:
            return ToolPose(None, reason="too few markers left after refinement")
        residual, P_tri = self._fit_residual(T, obs, stereo)
        reproj = float(np.sqrt(np.mean(err ** 2)))
        self.last_details = TrackDetails(circles, matches, keys, local, dict(zip(stereo, P_tri)),
                                         {key: obs[key] for key in keys})
        max_residual = cfg.max_residual_m if len(stereo) > 3 else 0.6 * cfg.max_residual_m   # 3 points: stricter
        if residual > max_residual:
            return ToolPose(None, reason=f"marker fit residual {residual*1e3:.2f} mm exceeds {max_residual*1e3:.2f} mm")
        ids = tuple(self.tool.markers[k].id for k in markers_used)
        return ToolPose(T, ids, residual, reproj)

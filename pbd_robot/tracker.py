"""Frame pair -> teaching-tool pose, with quality figures.

The per-image measurement is :func:`pbd_robot.vision.outline_fit.measure_markers`: from the
markers' expected outlines (centre ray and size) to measured ones, each fitted with a
model of the sphere's image (exact silhouette, smooth shading, limb contrast of either
sign), reading only the pixels around each expected outline.

With the previous pose (or a prediction of it) the markers are expected where that pose
puts them: measure them in both images, refine the 6 pose parameters on the
reprojection error of the sphere centres (markers seen in one image count too), drop an
observation that stays off, check the tool's geometry in 3-D. Only when that fails, or
without a previous pose, the images are searched (coarse to fine): circle candidates on
the half-resolution image -> stereo matches by the epipolar constraint and size ->
identification by the tool's distances -> a coarse pose (Kabsch) -> the same
measurement and refinement as above from it.
"""

from __future__ import annotations

import copy
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from .geometry import transform_points
from .pose import identify_markers, kabsch, refine_pose
from .tool import Tool
from .vision.camera import RayLookup, StereoRig
from .vision.detect import (Circle, DetectorConfig, adapted_to_noise, estimate_noise, hough_candidates,
                            merge_duplicates, refine_circles, tool_regions)
from .vision.outline_fit import MarkerFit, measure_markers_many, prepare_outline_fit
from .vision.polar import most_coherent, polar_circles, prepare_polar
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
    light : per camera, (markers, 3) the direction towards the light at each marker in
        that camera's frame as the outline fit found it (NaN rows: not measured), or
        None. A pose given as ``previous`` passes it to the next measurement, which then
        fits each outline once with it (a prediction from this pose keeps it:
        ``ToolPose(T_pred, light=pose.light)``); without it the light is fitted anew.
    """

    T_cam_tool: np.ndarray | None
    markers: tuple[int, ...] = ()
    residual_m: float = float("nan")
    reproj_px: float = float("nan")
    reason: str = ""
    light: tuple[np.ndarray, np.ndarray] | None = None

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
    min_sigma_px: float = 0.03           # floor of a centre's uncertainty in the pose fit [px]
    # Each sphere is carried by a rod pointing at the centre of the tool's imaginary
    # sphere (the design of calib/tool.yaml); the outline fit leaves out a strip of this
    # half-width along it [m] (0: the tool has no such rods)
    rod_strip_m: float = 2.5e-3
    min_markers: int = 3
    # from scratch, search first only the regions of each image that may hold the tool
    # (vision.detect.tool_regions); the whole images when that finds no pose
    search_regions: bool = True
    depth_range_m: tuple[float, float] = (0.3, 3.0)


@dataclass(frozen=True)
class TrackDetails:
    """What the tracker saw, for previews and diagnostics.

    circles : per camera, the measured outlines (and, from scratch, the coarse candidates)
    matches : the coarse stereo matches (empty when found from the previous pose)
    observations : (camera, marker index) used in the refinement
    fits : (camera, marker index) -> the model fit of every marker looked for
    """

    circles: tuple[list[Circle], list[Circle]]
    matches: list[StereoPoint]
    observations: list[tuple[int, int]]
    local: bool                                   # found by the local search from the previous pose
    triangulated: dict[int, np.ndarray] = field(default_factory=dict)   # marker index -> p_cam (3,) [m]
    fits: dict[tuple[int, int], MarkerFit] = field(default_factory=dict)
    noise: tuple[float, float] = (float("nan"), float("nan"))     # per image [grey levels]
    thorough: bool = False      # from scratch, the thorough search ran (the fast one found no pose)
    roi: bool = False           # from scratch, posed by the search of the regions that may hold the tool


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
        self._detector = replace(det, r_min_px=max(det.r_min_px, 0.8 * r_min_px), r_max_px=min(det.r_max_px, 1.2 * r_max_px))
        # the full search's first fit, which only brings the outlines from the coarse pose into
        # the narrow fit's reach: without the light's direction, large outlines sparser
        self._detector_unlit = replace(self._detector, fit_light=False,
                                       fit_quarter_radius_px=self.ROUGH_QUARTER_RADIUS_PX)
        self._lookup = [RayLookup(rig.left), RayLookup(rig.right)]
        self._hub_tool = tool.sphere()[0]       # the centre of the sphere the rods point at (tool frame)
        self.last_details: TrackDetails | None = None
        self._turns = None          # per camera (markers, 3): each centre ray's turn over the exposure
        # the second thread (the right image's full search, half of the outline fits; no
        # thread until first used; shared by the copies of with_right_camera / with_motion_blur)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tracker-search")
        prepare_outline_fit()       # the outline fit's compiled code now, not in the first pair (says so if it compiles)
        prepare_polar()             # and the full search's polar check's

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

    def with_motion_blur(self, turns) -> "Tracker":
        """This tracker for one frame pair whose markers moved during the exposure:
        ``turns`` per camera, (markers, 3) how far each marker's centre ray turns over the
        exposure (camera frame; see :mod:`pbd_robot.vision.timing`); the outline fit
        models the streak. None: no motion blur."""
        other = copy.copy(self)
        other._turns = None if turns is None else [np.asarray(t, dtype=np.float64) for t in turns]
        return other

    def track(self, left: np.ndarray, right: np.ndarray, previous: ToolPose | None = None) -> ToolPose:
        """Pose of the tool in a frame pair (grey uint8 images of the calibrated size)."""
        self._check_images(left, right)
        images = (left, right)
        noise = (estimate_noise(left), estimate_noise(right))     # ~0.1 ms each: no second thread
        if previous is not None and previous.valid:
            # near the prediction; then wider around it (a fast move, a poor prediction)
            for coarse in (False, True):
                pose = self._track_from(images, noise, previous.T_cam_tool, local=True, coarse=coarse,
                                        light=previous.light)
                if pose.valid:
                    return self._again_if_moved(images, noise, previous.T_cam_tool, pose, local=True)
        return self._track_from_scratch(images, noise)

    def expected_outlines(self, T_cam_tool: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per camera (axes (K, 3) centre rays in that camera's frame, alphas (K,) outline
        half-angles [rad]) of every marker at the pose T_cam_tool."""
        P_cam = transform_points(T_cam_tool, self.tool.P_tool)
        out = []
        for c in range(2):
            P = transform_points(self._T_cams_cam[c], P_cam)
            dist = np.linalg.norm(P, axis=1)
            out.append((P / dist[:, None], np.arcsin(np.clip(self.tool.radii_m / dist, 0.0, 1.0))))
        return out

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

    def _measure(self, images, noise, T_cam_tool, coarse: bool = False, light=None, lit: bool = True
                 ) -> dict[tuple[int, int], MarkerFit]:
        """Every marker that T_cam_tool puts in view, fitted in both images (one batch);
        ``light``: ToolPose.light of the previous measurement, or None; ``lit`` False:
        without fitting the light's direction (``DetectorConfig.fit_light``, a third of
        the time; up to 0.4 px off in back light)."""
        jobs, which = [], []
        hub_tool = self._hub_tool
        for c, (axes, alphas) in enumerate(self.expected_outlines(T_cam_tool)):
            cam = self.rig.camera(c)
            uv = cam.project(axes / axes[:, 2:3])
            r = alphas * self._f[c]
            seen = np.nonzero((axes[:, 2] > 0) & (uv[:, 0] > -r) & (uv[:, 0] < cam.width + r)
                              & (uv[:, 1] > -r) & (uv[:, 1] < cam.height + r))[0]
            strips = np.zeros((len(axes), 3))
            if self.config.rod_strip_m > 0:
                T = self._T_cams_cam[c] @ T_cam_tool
                hub = transform_points(T, hub_tool[None])
                if hub[0, 2] > 0:
                    towards = cam.project(hub)[0] - uv
                    dist = np.linalg.norm(towards, axis=1)
                    depth = np.linalg.norm(transform_points(T, self.tool.P_tool), axis=1)
                    strips = np.column_stack([towards / np.maximum(dist, 1e-9)[:, None],
                                              np.where(dist > 1.0, self._f[c] * self.config.rod_strip_m / depth, 0.0)])
            jobs.append((images[c], self._lookup[c], axes[seen], alphas[seen], noise[c], strips[seen],
                         None if self._turns is None else self._turns[c][seen],
                         None if light is None else light[c][seen]))
            which.append(seen)
        fits: dict[tuple[int, int], MarkerFit] = {}
        detector = self._detector if lit else self._detector_unlit
        found_all = measure_markers_many(jobs, detector, coarse=coarse, pool=self._pool)   # half in the second thread
        for c, (seen, found) in enumerate(zip(which, found_all)):
            for k, fit in zip(seen, found):
                fits[(c, int(k))] = fit
        return fits

    def _track_from(self, images, noise, T_init: np.ndarray, local: bool, coarse: bool = True,
                    matches: list[StereoPoint] | None = None, candidates=None, light=None,
                    lit: bool = True) -> ToolPose:
        cfg = self.config
        tool_P = self.tool.P_tool
        fits = self._measure(images, noise, T_init, coarse=coarse, light=light, lit=lit)
        obs = {key: f.circle for key, f in fits.items() if f.circle is not None}
        circles = tuple([obs[key] for key in sorted(obs) if key[0] == c] + list((candidates or ([], []))[c])
                        for c in range(2))
        keys = sorted(obs)
        self.last_details = TrackDetails(circles, matches or [], keys, local, {}, fits, noise)
        n_markers = len({k for _, k in keys})
        if n_markers < cfg.min_markers:
            return ToolPose(None, reason=f"{n_markers} markers measured where expected, {cfg.min_markers} needed")
        found = self._resting_pose(T_init, obs, keys, local)
        if found[-1] and not local:
            # From scratch: where two markers' discs overlap in an image, the model fit of
            # each reads the other sphere too (1-5 px off, both, also the one in front) and
            # the pose fails; there the edge of each outline, the other's edges rejected
            # (RANSAC over edge points), measures it to a few tenths of a pixel instead.
            # (Where the edge finds none, the model fit's outline stays, or none: both tried.)
            edges = self._overlapping_by_edges(images, noise, T_init)
            for keep_fits in (False, True):
                obs_e = {key: c for key, c in {**obs, **edges}.items() if c is not None}
                if keep_fits:
                    obs_e.update({key: obs[key] for key, c in edges.items() if c is None and key in obs})
                again = self._resting_pose(T_init, obs_e, sorted(obs_e), local) if edges else found
                if not again[-1]:
                    found, obs = again, obs_e
                    break
        T, keys, err, stereo, residual, P_tri, reason = found
        if P_tri is not None:
            self.last_details = TrackDetails(circles, matches or [], keys, local, dict(zip(stereo, P_tri)), fits, noise)
        if reason:
            return ToolPose(None, reason=reason)
        markers_used = sorted({k for _, k in keys})
        reproj = float(np.sqrt(np.mean(err ** 2)))
        ids = tuple(self.tool.markers[k].id for k in markers_used)
        lights = tuple(np.full((len(tool_P), 3), np.nan) for _ in range(2))
        for (c, k), f in fits.items():
            if f.circle is not None and f.light is not None:
                lights[c][k] = f.light
        return ToolPose(T, ids, residual, reproj, light=lights)

    def _resting_pose(self, T_init: np.ndarray, obs: dict, keys: list, local: bool) -> tuple:
        """The pose refined from T_init on the observations ``keys`` of ``obs`` and checked:
        (T, the keys kept, their reprojection errors [px], the markers seen in both images,
        the 3-D residual [m], those markers triangulated (N, 3) [m] or None, and why it
        fails, "" when it does not)."""
        cfg = self.config
        tool_P = self.tool.P_tool
        T, keys, err, stereo = self._refine(T_init, obs, list(keys))
        if len(stereo) < 3:
            # A wrong outline seen in one image only (a marker half hidden) can pull the pose
            # so that a right one is dropped: refine once more on the markers seen in both.
            seen_both = {k for _, k in obs if (0, k) in obs and (1, k) in obs}
            only_both = [key for key in sorted(obs) if key[1] in seen_both]
            if len(seen_both) >= 3 and len(only_both) < len(obs):
                T, keys, err, stereo = self._refine(T_init, obs, only_both)
        markers_used = sorted({k for _, k in keys})
        # Markers seen in one image only help the fit, but the pose must rest on at least
        # three seen in both: two leave it free to turn about the line between them.
        if len(markers_used) < cfg.min_markers or len(stereo) < 3:
            return T, keys, err, stereo, np.inf, None, f"{len(stereo)} markers seen in both images after refinement, 3 needed"
        if local and len(markers_used) < min(4, len(tool_P)):
            return T, keys, err, stereo, np.inf, None, "local search found too few markers"
        residual, P_tri = self._fit_residual(T, obs, stereo)
        max_residual = cfg.max_residual_m if len(stereo) > 3 else 0.6 * cfg.max_residual_m   # 3 points: stricter
        while residual > max_residual and len(stereo) > 3 and not local:
            # from scratch, one marker fitted wrong in both images alike (an outline
            # overlapping another sphere's), so its observations agree with a wrong point:
            # leave out the marker furthest from the tool model and fit the rest again.
            # (Not from the previous pose: there such a pair is left to the next one; in
            # `demo` the poses so kept put 2.2 mm kinks into the demonstration.)
            worst = stereo[int(np.argmax(np.linalg.norm(transform_points(T, tool_P[stereo]) - P_tri, axis=1)))]
            T, keys, err, stereo = self._refine(T, obs, [key for key in keys if key[1] != worst])
            if len(stereo) < 3:
                return T, keys, err, stereo, residual, None, (f"marker fit residual {residual*1e3:.2f} mm exceeds "
                                                              f"{max_residual*1e3:.2f} mm")
            residual, P_tri = self._fit_residual(T, obs, stereo)
            max_residual = cfg.max_residual_m if len(stereo) > 3 else 0.6 * cfg.max_residual_m
        reason = (f"marker fit residual {residual*1e3:.2f} mm exceeds {max_residual*1e3:.2f} mm"
                  if residual > max_residual else "")
        return T, keys, err, stereo, residual, P_tri, reason

    def _overlapping_by_edges(self, images, noise, T_cam_tool: np.ndarray) -> dict:
        """(camera, marker) -> the outline measured from its edge points
        (:func:`~pbd_robot.vision.detect.refine_circles` from the expected outline, narrow),
        or None where that finds none, of every marker whose disc T_cam_tool puts over
        another marker's disc in that image."""
        out = {}
        for c, (axes, alphas) in enumerate(self.expected_outlines(T_cam_tool)):
            uv = self.rig.camera(c).project(axes / axes[:, 2:3])
            r = alphas * self._f[c]
            near = np.hypot(*(uv[:, None] - uv[None]).transpose(2, 0, 1)) < r[:, None] + r[None] + 1.0
            np.fill_diagonal(near, False)
            cfg = adapted_to_noise(self._detector, noise[c])
            for k in np.nonzero(near.any(axis=1) & (axes[:, 2] > 0))[0]:
                found = refine_circles(images[c], self._lookup[c], np.array([[*uv[k], r[k]]]), cfg, wide_first=False)
                out[(c, int(k))] = found[0] if found else None
        return out

    def _refine(self, T_init: np.ndarray, obs: dict, keys: list) -> tuple:
        """Refine the pose on the observations ``keys`` ((camera, marker) of ``obs``); drop
        the one furthest off while any is more than max_reproj_px off (a partly hidden
        outline) and more than two per needed marker are left, refine again. Returns (T,
        the keys kept, their reprojection errors [px], the markers seen in both images)."""
        cfg = self.config
        T = T_init
        for attempt in range(4):
            observations = [(c, k, obs[(c, k)].axis, max(obs[(c, k)].sigma_px, cfg.min_sigma_px)) for c, k in keys]
            T, res = refine_pose(T, observations, self.tool.P_tool, self._T_cams_cam, self._f)
            err = np.hypot(res[0::2], res[1::2])
            worst = int(np.argmax(err))
            if err[worst] <= cfg.max_reproj_px or len(keys) <= 2 * cfg.min_markers or attempt == 3:
                break
            keys.pop(worst)
        stereo = sorted(k for k in {k for _, k in keys} if (0, k) in keys and (1, k) in keys)
        return T, keys, err, stereo

    def _coarse_circles(self, images, noise, thorough: bool, candidates=None, roi: bool = False
                        ) -> tuple[tuple[list[Circle], list[Circle]], tuple[np.ndarray, np.ndarray]]:
        """Per image, circle candidates of the reduced image (Hough; or ``candidates``,
        per image (M, 3), from the other pass when its Hough settings are these), each
        checked and located by its coherent edge
        (:func:`~pbd_robot.vision.polar.polar_circles`, compiled, all at once) or,
        ``thorough``, refined from its edge one by one (RANSAC over edge points). Returns
        the circles and the candidates, per image. ``roi``: the Hough transform only on
        the regions of the image that may hold the tool
        (:func:`~pbd_robot.vision.detect.tool_regions`). The right image's whole work in the
        tracker's second thread while this one does the left's (OpenCV and the compiled
        check release the GIL)."""
        def one(c: int) -> tuple[list[Circle], np.ndarray]:
            cfg = adapted_to_noise(self._detector, noise[c])
            hcfg = cfg if thorough else replace(cfg, hough_param2=cfg.polar_hough_param2)
            if candidates is not None:
                found = candidates[c]
            elif roi:
                s = cfg.hough_scale
                small = cv2.resize(images[c], None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
                boxes = tool_regions(small, s, noise[c], cfg.r_max_px + self.REGION_MARGIN_PX)
                found = np.vstack([np.zeros((0, 3))] + [hough_candidates(images[c], hcfg, roi=b, scaled=small)
                                                        for b in boxes])
            else:
                found = hough_candidates(images[c], hcfg)
            return (refine_circles(images[c], self._lookup[c], found, cfg) if thorough
                    else polar_circles(images[c], self._lookup[c], found, cfg)), found
        right = self._pool.submit(one, 1)
        left = one(0)
        (l_circles, l_found), (r_circles, r_found) = left, right.result()
        return (l_circles, r_circles), (l_found, r_found)

    def _track_from_scratch(self, images, noise) -> ToolPose:
        """Coarse to fine: the fast check of the circle candidates of the regions that may
        hold the tool first (``TrackerConfig.search_regions``; most of a cluttered image is
        not searched: ~2 ms less per 1080p pair), of the whole images when that finds no
        pose, the thorough refinement of each only when that finds none either (dim light,
        clutter)."""
        if self.config.search_regions:
            fast, _ = self._coarse_circles(images, noise, thorough=False, roi=True)
            pose = self._search(images, noise, fast)
            if pose.valid:
                self.last_details = replace(self.last_details, roi=True)
                return pose
        fast, candidates = self._coarse_circles(images, noise, thorough=False)
        pose = self._search(images, noise, fast)
        if pose.valid:
            return pose
        # the thorough pass finds outlines the fast check misses (dim light, back light)
        # and misses some it finds (a dark disc with a lit crescent): with both, back light
        # 10 of 10 frames posed (9 with the thorough pass's alone)
        det = self._detector
        same = det.hough_param2 == det.polar_hough_param2           # then the same Hough candidates
        thorough, _ = self._coarse_circles(images, noise, thorough=True, candidates=candidates if same else None)
        both = tuple(merge_duplicates(t + f) for t, f in zip(thorough, fast))
        pose = self._search(images, noise, both)
        if not pose.valid:
            # the Hough transform of the half-resolution image misses some small markers
            # (radius ~5 px there, shaded) even when nothing hides them: at full resolution
            # those radii, then the most coherent candidates refined as above
            small = self._small_circles(images, noise)
            pose = self._search(images, noise, tuple(merge_duplicates(b + s) for b, s in zip(both, small)))
        self.last_details = replace(self.last_details, thorough=True)
        return pose

    #: the full search's first outline fit reads one pixel in four of outlines larger than this [px]
    #: (smaller: some ~17 px outlines did not converge from the coarse pose, a 10 px one ended 1.6 px off)
    ROUGH_QUARTER_RADIUS_PX = 16.0

    #: the regions searched first from scratch reach this far beyond an outline's largest radius [px]
    REGION_MARGIN_PX = 8.0

    #: the full search's last pass: outline radii up to this [px] at full resolution, and
    #: how many of its candidates are refined (the most coherent)
    SMALL_RADIUS_PX = 14.0
    SMALL_CANDIDATES = 60

    def _small_circles(self, images, noise) -> tuple[list[Circle], list[Circle]]:
        """Per image, the small outlines (radius up to SMALL_RADIUS_PX) from the Hough
        transform of the full-resolution image, the SMALL_CANDIDATES most coherent
        (:func:`~pbd_robot.vision.polar.most_coherent`) refined from their edge points."""
        def one(c: int) -> list[Circle]:
            cfg = adapted_to_noise(self._detector, noise[c])
            if cfg.r_min_px >= self.SMALL_RADIUS_PX:
                return []
            small = replace(cfg, hough_scale=1.0, r_max_px=self.SMALL_RADIUS_PX, max_candidates=100000)
            candidates = most_coherent(images[c], hough_candidates(images[c], small), self.SMALL_CANDIDATES)
            return refine_circles(images[c], self._lookup[c], candidates, cfg)
        right = self._pool.submit(one, 1)
        left = one(0)
        return left, right.result()

    def _search(self, images, noise, circles: tuple[list[Circle], list[Circle]]) -> ToolPose:
        """The pose from the circle candidates of both images: stereo matches,
        identification by the tool's distances, a coarse pose, then the outline fits."""
        cfg = self.config
        tool_P, tool_r = self.tool.P_tool, self.tool.radii_m
        matches = match_circles(self.rig, circles[0], circles[1], tool_r, cfg.match)
        self.last_details = TrackDetails(circles, matches, [], False, {}, {}, noise)
        if len(matches) < cfg.min_markers:
            return ToolPose(None, reason=f"{len(matches)} spheres seen in both images, {cfg.min_markers} needed")
        P = np.array([m.p_cam for m in matches])
        radii = np.array([m.radius_m for m in matches])
        assignment = identify_markers(P, radii, tool_P, tool_r, [(m.left, m.right) for m in matches],
                                      cfg.distance_tol_m, cfg.match.compatible, cfg.min_markers)
        if not assignment:
            return ToolPose(None, reason="no set of spheres matches the tool's geometry")
        ks = sorted(assignment)
        T0 = self._coarse_pose(ks, [matches[assignment[k]] for k in ks], circles)
        # fine, from the coarse pose (its outlines ~0.5 px off, some 1-2 px): the wide fit
        # without the light's direction first (a third of the cost of the fit with it),
        # then the narrow one with it from there. 60 random poses: 59 posed, tip RMSE 0.09
        # / 0.06 / 0.14 mm, against 56 and 0.08 / 0.07 / 0.12 mm for the wide fit with
        # the light from a Kabsch pose, at 0.6 of the cost. (The narrow fit without the
        # light from the coarse pose, cheaper still, locked 2 px off beside a rod from
        # starts 1.5 px off: 1.2 mm wrong poses, 2 in 120.)
        kw = dict(matches=matches, candidates=circles)
        rough = self._track_from(images, noise, T0, local=False, coarse=True, lit=False, **kw)
        if not rough.valid:
            return rough
        details = self.last_details
        fine = self._track_from(images, noise, rough.T_cam_tool, local=False, coarse=False, **kw)
        pose = self._again_if_moved(images, noise, rough.T_cam_tool, fine, local=False, **kw)
        if not pose.valid:          # (rare) the fit with the light lost markers the one without kept
            self.last_details = details
            return rough
        return pose

    def _coarse_pose(self, ks: list[int], matches: list[StereoPoint], circles) -> np.ndarray:
        """T_cam_tool (4, 4) of the identified markers ``ks`` from their coarse outlines
        ``matches`` (one per marker): Kabsch on the triangulated centres, then refined on
        the outlines' centre rays in both images (the depth of a triangulated point is 3-4
        times less certain than its place across; the reprojection weighs that)."""
        tool_P = self.tool.P_tool
        T0 = kabsch(tool_P[ks], np.array([m.p_cam for m in matches]))
        obs = [(c, k, circles[c][i].axis, max(circles[c][i].sigma_px, self.config.min_sigma_px))
               for k, m in zip(ks, matches) for c, i in ((0, m.left), (1, m.right))]
        return refine_pose(T0, obs, tool_P, self._T_cams_cam, self._f)[0]

    #: a pose found further than this from where its measurement started (the largest
    #: shift of a marker's image) is measured once more from itself [px]
    AGAIN_PX = 1.0

    def _again_if_moved(self, images, noise, T_start: np.ndarray, pose: ToolPose, local: bool, **kw) -> ToolPose:
        """The outline fit from a start a few pixels off stops short of where a fit from
        the right place ends (the weights are chosen near the start): from 1 mm off, 0.04 mm
        further from the truth; 2 mm, 0.07 mm. So when ``pose`` lies more than AGAIN_PX from
        ``T_start`` in either image, measure once more, narrow, from it."""
        if not pose.valid or self._shift_px(T_start, pose.T_cam_tool) <= self.AGAIN_PX:
            return pose
        again = self._track_from(images, noise, pose.T_cam_tool, local=local, coarse=False,
                                 light=pose.light if local else None, **kw)
        return again if again.valid else pose

    def _shift_px(self, T_a: np.ndarray, T_b: np.ndarray) -> float:
        """Largest shift of a marker centre's image between tool poses T_a and T_b, in
        either camera [px] (pinhole: a shift, not a place)."""
        out = 0.0
        for c in range(2):
            P = [transform_points(self._T_cams_cam[c] @ T, self.tool.P_tool) for T in (T_a, T_b)]
            x = [Q[:, :2] / Q[:, 2:3] for Q in P]
            out = max(out, float(np.max(np.linalg.norm(x[0] - x[1], axis=1))) * self._f[c])
        return out

"""The synthetic stereo source: the synthetic rig (:func:`.stereo_rig.render_stereo`) filming a
scripted operator (:class:`.operator.OperatorScript`), a
:class:`~pbd_robot.vision.sources.StereoSource` like the cameras, video files and image
folders. Pairs are rendered ahead in worker processes (:func:`process_pool`); every pair
carries the true tool pose.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..vision.sources import SIDES, FramePair, SourceFault


PARENT_WATCH_S = 0.5      # a worker looks this often whether its parent is still there [s]


def process_pool(workers: int, inherit: bool = True):
    """A ``concurrent.futures`` pool of ``workers`` rendering processes; None for 0 workers.

    inherit : fork where the platform has it (the workers inherit the loaded modules, and
        every file and socket open at the time); False: fresh interpreters (spawn), which
        inherit nothing: what a server wants, whose connections a forked worker would keep
        open after the server closed them.

    The workers end with their parent, however it ends (kill -9 included): each watches it
    (:func:`_watch_parent`)."""
    if workers <= 0:
        return None
    import concurrent.futures
    import multiprocessing
    import os
    fork = inherit and "fork" in multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if fork else "spawn")
    return concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                                                  initargs=(os.getpid(), not fork))


def _init_worker(parent_pid: int, fresh: bool) -> None:
    """Worker initializer: :func:`_watch_parent`; in a fresh interpreter also OpenCV
    single-threaded (the pool's processes are the parallelism: a second OpenCV thread per
    process doubled a blur's CPU on two busy cores; the images are the same). Never in a
    fork: reconfiguring the OpenCV thread pool a fork inherited deadlocks (the parent's
    pool threads do not exist in the child)."""
    if fresh:
        import cv2
        cv2.setNumThreads(1)
    _watch_parent(parent_pid)


def warm_up() -> None:
    """Worker: import what rendering a pair needs (a fresh interpreter's first pair then
    does not wait for the imports)."""
    from . import filming, operator, stereo_rig  # noqa: F401


def _watch_parent(parent_pid: int) -> None:
    """Worker initializer: a daemon thread that ends this process within PARENT_WATCH_S of
    its parent's end (it is then re-parented: getppid changes). A thread rather than
    prctl(PR_SET_PDEATHSIG), which fires when the parent *thread* that started the worker
    ends, not the parent process."""
    import os
    import threading
    import time

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(PARENT_WATCH_S)
        os._exit(1)
    if os.getppid() != parent_pid:       # the parent was already gone
        os._exit(1)
    threading.Thread(target=watch, name="watch-parent", daemon=True).start()


def render_pair(rig, T_cam_tool, tool, lighting, seed: int, index: int, supersample: int, thumb: bool = False,
                fast_noise: bool = False):
    """Worker: one rendered pair (picklable arguments; the noise drawn from (seed, index));
    ``thumb``: the thumb covers the tool's switch sphere; ``fast_noise``: the sensor noise
    from OpenCV's generator (:class:`.render.OpenCVNormal`: the same distribution, 4x
    cheaper, other numbers)."""
    from .render import OpenCVNormal
    from .stereo_rig import DEFAULT_LIGHTING, LIGHTING_CONDITIONS, Scene, render_stereo
    lighting = lighting or LIGHTING_CONDITIONS[DEFAULT_LIGHTING]
    rng = np.random.default_rng([seed, index])
    if fast_noise:
        rng = OpenCVNormal(rng)
    if T_cam_tool is None:                       # out of view: only the background
        T = np.eye(4)
        T[:3, 3] = (0.0, 0.0, 1000.0)            # a kilometre away: far below a pixel
        scene = Scene(T, tool=tool, lighting=lighting, body=False)
    else:
        scene = Scene(T_cam_tool, tool=tool, lighting=lighting, thumb=thumb)
    return render_stereo(rig, scene, rng, supersample)


def render_pair_moving(rig, pose_at, tool, lighting, seed: int, index: int, supersample: int, t_left: float,
                       t_right: float, filming, thumb: bool = False):
    """Worker: one pair of a moving tool filmed by free-running cameras
    (:func:`.filming.render_view_moving`); ``pose_at(times) -> (n, 4, 4)``."""
    from .filming import render_view_moving
    from .stereo_rig import DEFAULT_LIGHTING, LIGHTING_CONDITIONS, Scene
    lighting = lighting or LIGHTING_CONDITIONS[DEFAULT_LIGHTING]
    rng = np.random.default_rng([seed, index])
    scene = Scene(np.eye(4), tool=tool, lighting=lighting, thumb=thumb)
    return (render_view_moving(rig, scene, 0, rng, pose_at, t_left, filming, supersample),
            render_view_moving(rig, scene, 1, rng, pose_at, t_right, filming, supersample))


@dataclass(frozen=True)
class CameraFaults:
    """Camera faults of the synthetic rig, for tests and demonstrations.

    camera_stops : (camera index 0/1, time [s]): that camera delivers nothing from then on
    """

    camera_stops: tuple[int, float] | None = None


class SimSource:
    """The synthetic rig filming a scripted operator at ``fps``.

    script : an :class:`~.operator.OperatorScript` (its ``T_cam_tool(t)`` is
        the truth; ``away(t)`` times are rendered without the tool in view)
    rig : the TRUE rig that renders (default :func:`default_rig`); a rig of another size
        than the calibration is how a camera at the wrong resolution is simulated
    workers : processes rendering ahead (0: render in this process); ``executor``: an
        existing ``concurrent.futures`` executor to use instead
    filming : how the cameras film (:class:`.filming.Filming`: phase, drift, clock
        offset, exposure, rolling shutter; default: both at once, instantly)
    fast_noise : the sensor noise from OpenCV's generator, 4x cheaper (still cameras only;
        :func:`render_pair`)
    """

    def __init__(self, script, *, rig=None, tool=None, lighting=None, fps: float = 30.0, seed: int = 0,
                 supersample: int = 2, workers: int = 2, executor=None, faults: CameraFaults = CameraFaults(),
                 duration_s: float | None = None, filming=None, fast_noise: bool = False):
        from .stereo_rig import DEFAULT_LIGHTING, LIGHTING_CONDITIONS, default_rig
        from ..tool import load_tool
        if not fps > 0:
            raise InputError(f"synthetic rig: fps must be positive, got {fps}")
        self.script = script
        self.rig = rig or default_rig()
        self.tool = tool or load_tool()
        self.lighting = lighting or LIGHTING_CONDITIONS[DEFAULT_LIGHTING]
        self.fps = float(fps)
        self.seed = int(seed)
        self.supersample = int(supersample)
        self.fast_noise = bool(fast_noise)
        self.faults = faults
        from .filming import Filming, frame_times
        self.filming = filming or Filming()
        if fast_noise and not self.filming.still:
            raise InputError("synthetic rig: fast_noise is for still cameras (filming with motion draws numpy's noise)")
        duration = script.duration_s if duration_s is None else float(duration_s)
        n = int(np.floor(duration * self.fps)) + 1
        self.times, self._t_right, self._right_stamps = frame_times(n, self.fps, self.filming)
        self.name = f"synthetic rig ({len(self.times)} frames at {self.fps:g} fps)"
        self.timing = ("frame times of the synthetic rig" if self.filming.still else
                       f"frame times of the synthetic rig's free-running cameras (right {self.filming.phase_s * 1e3:.1f} ms "
                       f"later, exposure {self.filming.exposure_s * 1e3:.0f} ms)")
        self.dropped_pairs = 0
        self._workers = int(workers)
        self._external = executor
        self._executor = None
        self._pending: collections.deque = collections.deque()
        self._next_submit = 0
        self._n = 0
        T = script.T_cam_tool(self.times)
        away = script.away(self.times)
        self._truth = [None if a else T[k] for k, a in enumerate(away)]
        thumb_on = getattr(script, "thumb_on", None)        # the thumb on the switch sphere
        self._thumb = thumb_on(self.times) if thumb_on is not None else np.zeros(len(self.times), dtype=bool)

    def truth(self, index: int) -> np.ndarray | None:
        """True T_cam_tool (4, 4) of pair ``index`` [m] (None: the tool is out of view)."""
        return self._truth[index]

    def __enter__(self):
        self._executor = self._external if self._external is not None else process_pool(self._workers)
        self._n = self._next_submit = 0
        self._pending.clear()
        return self

    def __exit__(self, *exc) -> None:
        for f in self._pending:
            f.cancel()
        self._pending.clear()
        if self._executor is not None and self._executor is not self._external:
            self._executor.shutdown(wait=True, cancel_futures=True)
        self._executor = None

    def _job(self, k: int):
        """(worker, its arguments) for pair k."""
        thumb = bool(self._thumb[k])
        if self.filming.still or self._truth[k] is None:
            return render_pair, (self.rig, self._truth[k], self.tool, self.lighting, self.seed, k, self.supersample,
                                 thumb, self.fast_noise)
        return render_pair_moving, (self.rig, self.script.T_cam_tool, self.tool, self.lighting, self.seed, k,
                                    self.supersample, float(self.times[k]), float(self._t_right[k]), self.filming,
                                    thumb)

    def read(self) -> FramePair | None:
        k = self._n
        if k >= len(self.times):
            return None
        if self.faults.camera_stops is not None:
            cam, t_stop = self.faults.camera_stops
            if self.times[k] >= t_stop:
                raise SourceFault(f"{self.name}: the {SIDES[cam]} camera stopped delivering frames at "
                                  f"t = {self.times[k]:.2f} s (after frame {k - 1})")
        if self._executor is None:
            fn, args = self._job(k)
            left, right = fn(*args)
        else:
            ahead = 3 * max(self._workers, 2)
            while self._next_submit < len(self.times) and self._next_submit < k + ahead:
                fn, args = self._job(self._next_submit)
                self._pending.append(self._executor.submit(fn, *args))
                self._next_submit += 1
            left, right = self._pending.popleft().result()
        self._n += 1
        return FramePair(k, float(self.times[k]), left, right, t_right_s=float(self._right_stamps[k]),
                         truth=self._truth[k])

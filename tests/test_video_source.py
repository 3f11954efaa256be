"""VideoSource: a stereo pair of video files made from frames of the synthetic rig (MJPG in
AVI, written with ``cv2.VideoWriter``), read back pair by pair and taught from through the
CLI against the rendered truth; missing, corrupt and mismatched files."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pbd_robot.cli import main
from pbd_robot.demonstration import read_demo
from pbd_robot.errors import InputError
from pbd_robot.resources import packaged_file
from pbd_robot.sim.operator import hole_task
from pbd_robot.sim.source import SimSource
from pbd_robot.vision.file_sources import VideoSource
from pbd_robot.vision.sources import SourceFault

FPS = 4.0          # the videos' frame rate; 2 s of the one-hole task: 9 pairs, the tool moving and dwelling
DURATION_S = 2.0
N = 9


def _write_video(path, frames, fps=FPS):
    """Grey frames (H, W) uint8 -> an MJPG AVI. MJPG is what opencv-python-headless writes and
    reads back here without trouble (its own FFmpeg); it is lossy: on these frames the
    decoded grey values are off by 1.2 on average, 20 at most."""
    h, w = frames[0].shape
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h), False)
    assert writer.isOpened(), f"cannot write {path} with MJPG"
    for f in frames:
        writer.write(f)
    writer.release()
    return path


def _read_all(src):
    pairs = []
    with src:
        while (pair := src.read()) is not None:
            pairs.append(pair)
    return pairs


@pytest.fixture(scope="module")
def rendered():
    """The rendered pairs (1920x1080, the shipped calibration's size) with their true T_cam_tool."""
    src = SimSource(hole_task(holes=1, seed=3), fps=FPS, seed=3, workers=0, duration_s=DURATION_S)
    pairs = _read_all(src)
    assert len(pairs) == N and all(p.truth is not None for p in pairs)
    return pairs


@pytest.fixture(scope="module")
def videos(rendered, tmp_path_factory):
    folder = tmp_path_factory.mktemp("videos")
    return (_write_video(folder / "L.avi", [p.left for p in rendered]),
            _write_video(folder / "R.avi", [p.right for p in rendered]))


def _teach(capsys, left, right, out, *extra):
    code = main(["teach", "--source", "video", str(left), str(right), "--out", str(out), "--trigger", "none",
                 "--calib", str(packaged_file("calib", "stereo.yaml")), *extra])
    _, err = capsys.readouterr()
    assert "Traceback" not in err
    return code, err


def _tip_errors(demo, rendered):
    """Tip position error [m] of every sample against the truth of the frame at its time."""
    errors = []
    for t, T in zip(demo.times, demo.T_cam_tool):
        k = int(round(t * FPS))
        assert t == pytest.approx(k / FPS, abs=1e-6)
        errors.append(np.linalg.norm(T[:3, 3] - rendered[k].truth[:3, 3]))
    return np.array(errors)


# ------------------------------------------------------------------------ reading back

def test_video_pair_reads_back_every_frame_at_its_time_and_size(videos, rendered):
    src = VideoSource(*videos)
    assert str(videos[0]) in src.name and str(videos[1]) in src.name
    pairs = _read_all(src)
    assert [p.index for p in pairs] == list(range(N))
    assert [p.t_s for p in pairs] == pytest.approx([k / FPS for k in range(N)], abs=1e-6)
    for p, r in zip(pairs, rendered):
        assert p.sizes == ((1920, 1080), (1920, 1080))
        assert p.left.dtype == np.uint8 and p.left.ndim == 2 and p.right.ndim == 2   # colour decoded to grey
        assert p.skew_s == 0.0 and p.truth is None
        # the same frames, through the codec (measured: mean |difference| 1.2-1.5 grey levels)
        assert np.abs(p.left.astype(int) - r.left).mean() < 3.0
        assert np.abs(p.right.astype(int) - r.right).mean() < 3.0


def test_reopened_video_starts_again_at_frame_zero(tmp_path):
    frames = [np.full((48, 64), 40 * i, np.uint8) for i in range(4)]
    src = VideoSource(_write_video(tmp_path / "L.avi", frames, fps=10.0), _write_video(tmp_path / "R.avi", frames, fps=10.0))
    with src:
        src.read(), src.read()
    again = _read_all(src)
    assert [p.index for p in again] == [0, 1, 2, 3]
    assert [p.t_s for p in again] == pytest.approx([0.0, 0.1, 0.2, 0.3])
    assert [int(p.left[0, 0]) for p in again] == pytest.approx([0, 40, 80, 120], abs=3)


class _NoTimeCapture:
    """A capture that gives frames but no position (CAP_PROP_POS_MSEC 0) and ``fps``."""

    def __init__(self, n, fps):
        self.n, self.fps, self.released = n, fps, False

    def isOpened(self):
        return True

    def get(self, prop):
        return self.fps if prop == cv2.CAP_PROP_FPS else 0.0

    def read(self):
        if self.n == 0:
            return False, None
        self.n -= 1
        return True, np.zeros((48, 64, 3), np.uint8)

    def release(self):
        self.released = True


@pytest.mark.parametrize("fps, expected_fps", [(12.5, 12.5), (0.0, 30.0)])
def test_without_positions_times_are_frame_number_over_fps(tmp_path, fps, expected_fps):
    for name in ("L.avi", "R.avi"):
        (tmp_path / name).write_bytes(b"")
    caps = []
    src = VideoSource(tmp_path / "L.avi", tmp_path / "R.avi",
                      capture_factory=lambda p: caps.append(_NoTimeCapture(3, fps)) or caps[-1])
    pairs = _read_all(src)
    assert [p.t_s for p in pairs] == pytest.approx([0.0, 1 / expected_fps, 2 / expected_fps])
    assert len(caps) == 2 and all(c.released for c in caps)
    with pytest.raises(InputError, match="not open"):
        src.read()


# ----------------------------------------------------------------------- teaching from it

def test_teach_from_the_videos_records_the_rendered_path(videos, rendered, tmp_path, capsys):
    out = tmp_path / "demo.jsonl"
    code, err = _teach(capsys, *videos, out)
    assert code == 0, err
    read = read_demo(out)
    demo = read.demo
    assert not read.dropped
    assert read.demo.metadata["source"].startswith("video ")
    assert len(demo) >= N - 1                                        # a pose in (nearly) every frame
    errors = _tip_errors(demo, rendered)
    # measured through MJPG: tip error RMS 0.26 mm, max 0.35 mm, z axis 0.15 deg at most (the
    # same frames as PNGs through --source images: 0.22 / 0.30 mm, 0.12 deg); the bounds leave
    # a factor of 3-6 for other codec builds and the tracker
    assert float(np.sqrt(np.mean(errors ** 2))) < 0.8e-3 and errors.max() < 1.5e-3
    for t, T in zip(demo.times, demo.T_cam_tool):
        z_true = rendered[int(round(t * FPS))].truth[:3, 2]
        assert np.degrees(np.arccos(np.clip(T[:3, 2] @ z_true, -1, 1))) < 1.0


# ----------------------------------------------------------------------------- bad input

def test_missing_and_corrupt_videos_are_named_without_a_traceback(videos, tmp_path, capsys):
    left, right = videos
    out = tmp_path / "demo.jsonl"
    missing = tmp_path / "missing.avi"
    code, err = _teach(capsys, left, missing, out)
    assert code == 1 and f"{missing}: right video not found" in err
    with pytest.raises(InputError, match="left video not found"):
        VideoSource(missing, right)

    corrupt = tmp_path / "corrupt.avi"
    corrupt.write_bytes(np.random.default_rng(0).integers(0, 256, 50_000, dtype=np.uint8).tobytes())
    code, err = _teach(capsys, corrupt, right, out)
    assert code == 1 and f"{corrupt}: cannot open the left video" in err
    with pytest.raises(InputError, match="cannot open the right video"):
        with VideoSource(left, corrupt):
            pass
    assert not out.exists()


def test_videos_of_different_lengths_keep_what_was_recorded(videos, rendered, tmp_path, capsys):
    left, _ = videos
    short = _write_video(tmp_path / "R_short.avi", [p.right for p in rendered[:5]])
    out = tmp_path / "demo.jsonl"
    code, err = _teach(capsys, left, short, out)
    assert code == 1
    assert "the right video ended (or broke) at frame 5" in err and str(short) in err
    assert "the 5 samples recorded so far are in" in err
    read = read_demo(out)
    assert len(read.demo) == 5 and not read.dropped                 # every pair before the end is kept
    assert _tip_errors(read.demo, rendered).max() < 1.5e-3
    # the same the other way round, straight from the source
    src = VideoSource(short, left)
    with src:
        for _ in range(5):
            assert src.read() is not None
        with pytest.raises(SourceFault, match="the left video ended"):
            src.read()


def test_videos_of_different_sizes_are_refused_before_recording(videos, rendered, tmp_path, capsys):
    left, _ = videos
    small = _write_video(tmp_path / "R_small.avi",
                         [cv2.resize(p.right, (960, 540), interpolation=cv2.INTER_AREA) for p in rendered[:3]])
    out = tmp_path / "demo.jsonl"
    code, err = _teach(capsys, left, small, out)
    assert code == 1
    assert "right camera delivers 960x540 frames but the stereo calibration is for 1920x1080" in err
    assert str(small) in err
    assert not out.exists()                                          # nothing recorded, no file left behind

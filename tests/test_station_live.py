"""The station's live view (station/live.py): the newest pair drawn with the tracker's
newest result, encoded once per frame, and the status line saying how old the outlines are."""

import threading

import cv2
import numpy as np

from pbd_robot.station.live import LiveView
from pbd_robot.vision.sources import FramePair


class _Pose:
    valid = True
    T_cam_tool = np.eye(4)


def _pair(k):
    img = np.full((40, 60), k % 250, np.uint8)
    return FramePair(k, k / 30.0, img, img)


def test_newest_pair_with_the_tracked_overlay_and_its_age():
    drawn = []

    def render(pair, pose, details, line):
        drawn.append((pair.index, line))
        return cv2.cvtColor(pair.left, cv2.COLOR_GRAY2BGR)

    view = LiveView(render)
    assert view.wait_frame(0, timeout_s=0.05) is None                   # nothing yet
    view.publish_frame(_pair(0), 100.0)
    n, meta, jpeg = view.wait_frame(0)
    assert n == 1 and meta["frame_index"] == 0 and "overlay_frame" not in meta
    assert drawn[-1] == (0, "waiting for the tracker")
    view.publish_track(_pair(0), _Pose(), None, "tracking", {"fps": 5.0, "skipped_pairs": 0})
    for k in (1, 2, 3):
        view.publish_frame(_pair(k), 100.0 + k)
    n, meta, jpeg = view.wait_frame(1)
    assert n == 4 and meta["frame_index"] == 3 and meta["overlay_frame"] == 0 and meta["overlay_age_frames"] == 3
    assert drawn[-1] == (3, "tracking | outlines 3 frames old")
    assert cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE).shape == (40, 60)
    # a second viewer of the same frame gets the same encoding: drawn once
    count = len(drawn)
    assert view.wait_frame(1)[2] == jpeg and len(drawn) == count
    # the overlay of the pair shown: no age said
    view.publish_track(_pair(3), _Pose(), None, "tracking", {"fps": 5.0})
    view.publish_frame(_pair(4), 105.0)
    view.publish_track(_pair(4), _Pose(), None, "tracking", {"fps": 5.0})
    view.wait_frame(4)
    assert drawn[-1] == (4, "tracking")


def test_a_waiting_viewer_is_woken_by_the_next_pair_and_by_close():
    view = LiveView(lambda pair, pose, details, line: np.zeros((8, 8, 3), np.uint8))
    got = []
    t = threading.Thread(target=lambda: got.append(view.wait_frame(0, timeout_s=5.0)))
    t.start()
    view.publish_frame(_pair(7), 1.0)
    t.join(5.0)
    assert got and got[0][1]["frame_index"] == 7
    t = threading.Thread(target=lambda: got.append(view.wait_frame(1, timeout_s=5.0)))
    t.start()
    view.close()
    t.join(5.0)
    assert not t.is_alive() and got[-1] is None

"""The BEV renderer: orientation, colours, the occupancy layer, the video and the still.

Expected pixels are worked out here by hand (scale 4, 0.5 m cells: 8 px a metre; row 0 at
x = +50 m, column 0 at y = +50 m), never through the renderer's own mapping.
"""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from evaluation.render import BACKGROUND, GROUND_TRUTH_GREEN, INFRA_ORANGE, BevVideo, FrameView, render
from models.detections import Detections
from models.mapping import MapElements


def detections(*boxes) -> Detections:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    n = len(boxes)
    return Detections(boxes, np.zeros((n, 2)), np.ones(n), np.zeros(n, np.int64), np.arange(n))


@pytest.fixture
def view() -> FrameView:
    """An empty frame: nothing but the ego, a plan straight ahead and the text panels."""
    return FrameView(t_v=1_500_000, fusion="univ2x", own=Detections.empty(), fused=Detections.empty(),
                     from_infra=np.zeros(0, bool), ground_truth=np.zeros((0, 7)), occupancy=np.zeros((200, 200)),
                     lanes=MapElements(np.zeros((0, 20, 2), np.float32), np.zeros(0, np.uint8)),
                     plan=np.stack([np.arange(1, 11) * 1.5, np.zeros(10)], axis=1), expert=None,
                     bps=7.55e5, latency_ms=None)


def test_image_shape_and_dtype(view):
    assert render(view).shape == (800, 800, 3) and render(view).dtype == np.uint8
    assert render(view, scale=2).shape == (400, 400, 3)


def test_a_box_ahead_is_drawn_above_the_centre(view):
    # 4 m x 2 m at x = +20, y = 0: front edge x = 22 -> row 224, rear x = 18 -> row 256,
    # left side y = +1 -> column 392, right side y = -1 -> column 408.
    image = render(replace(view, ground_truth=np.array([[20.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])))
    green = np.all(image == GROUND_TRUTH_GREEN, axis=-1)
    for row, col in ((224, 396), (256, 396), (240, 392), (240, 408), (224, 404)):
        assert green[row, col], (row, col)
    rows, cols = np.nonzero(green[150:650, 150:650])  # away from the legend's green swatch
    assert rows.min() + 150 == 224 and rows.max() + 150 == 256 and rows.max() + 150 < 400
    assert cols.min() + 150 == 392 and cols.max() + 150 == 408


def test_y_left_is_drawn_left(view):
    # A 1 m square at x = 0, y = +30: columns (50 - 30.5) * 8 = 156 to (50 - 29.5) * 8 = 164.
    image = render(replace(view, ground_truth=np.array([[0.0, 30.0, 0.0, 1.0, 1.0, 1.0, 0.0]])))
    cols = np.nonzero(np.all(image[390:410] == GROUND_TRUTH_GREEN, axis=-1))[1]
    assert cols.min() == 156 and cols.max() == 164


def test_infra_only_detections_are_orange(view):
    own = (10.0, -10.0, 0.0, 4.0, 2.0, 1.5, 0.0)
    infra = (30.0, 10.0, 0.0, 4.0, 2.0, 1.5, 0.0)  # rows 144..176, columns 312..328
    image = render(replace(view, own=detections(own), fused=detections(own, infra),
                           from_infra=np.array([False, True])))
    orange = np.all(image == INFRA_ORANGE, axis=-1)
    assert orange[144, 316] and orange[160, 312]
    b, g, r = image[150, 315].astype(int)  # the fill: orange over the background
    assert r > g > b and r > BACKGROUND[2] + 50
    assert not orange[200:300, 400:500].any()  # around the own detection, which was not from the infrastructure


def test_occupancy_heat_and_dark_elsewhere(view):
    occupancy = np.zeros((200, 200))
    occupancy[100:110, 160:170] = 1.0  # rows are y in [0, 5) m, columns x in [30, 35) m
    image = render(replace(view, occupancy=occupancy)).astype(int)
    hot = image[120:160, 360:400]  # x in (30, 35] m -> rows 120..160, y in (0, 5] m -> columns 360..400
    assert (hot.sum(axis=-1) > 3 * max(BACKGROUND) + 100).all()
    assert (image[640:720, 640:720] == BACKGROUND).all()  # x, y in [-40, -30] m: nothing there
    assert (image[120:160, 420:460] == BACKGROUND).all()  # the same x, right of the ego


def test_video_of_five_frames_reads_back(view, tmp_path):
    with BevVideo(tmp_path / "bev.mp4", fps=5.0, scale=2) as video:
        for k in range(5):
            video.add(replace(view, t_v=k * 100_000))
    assert video.path.exists() and video.path.stat().st_size > 0
    capture = cv2.VideoCapture(str(video.path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    assert len(frames) == 5 and frames[0].shape == (400, 400, 3)


def test_video_in_a_missing_folder_raises(tmp_path):
    with pytest.raises(ValueError, match="missing"):
        BevVideo(tmp_path / "missing" / "bev.mp4")


def test_mismatched_infra_flags_are_refused(view):
    with pytest.raises(ValueError, match="from_infra"):
        replace(view, fused=detections((1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.0)))

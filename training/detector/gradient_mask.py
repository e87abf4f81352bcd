"""The fused maps' gradient mask: which labelled objects each side's sensor saw (``seen``), and the
cells of the fused map from which a side's features learn (``taught_cells``), so that neither
side's features are taught an object only the other sensor has returns on."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from models.lidar.raster import RasterGrid
from scenarios.geometry import inside_box

SEEN_RETURNS = 5           # a sensor saw an object with this many returns in its box (the labels' rule)
SEEN_MARGIN_M = 0.5        # added to the box's length and width: the unit's cloud is of an earlier time


def seen(boxes: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Which of ``boxes`` (their length and width grown by ``SEEN_MARGIN_M``) hold at least
    ``SEEN_RETURNS`` of ``points`` (the same frame)."""
    if not len(boxes):
        return np.zeros(0, bool)
    tree = cKDTree(points[:, :2])
    grown = boxes + np.array([0, 0, 0, SEEN_MARGIN_M, SEEN_MARGIN_M, 0, 0])
    near = tree.query_ball_point(grown[:, :2], np.hypot(grown[:, 3], grown[:, 4]) / 2)
    return np.array([len(idx) >= SEEN_RETURNS and int(inside_box(box, points[idx]).sum()) >= SEEN_RETURNS
                     for box, idx in zip(grown, near)], bool)


def taught_cells(unseen: np.ndarray, raster: RasterGrid) -> np.ndarray:
    """1 on the output grid's cells, but 0 on and next to the boxes ``unseen`` (by one side's
    sensor): the cells from which the heads (1 x 1) and the occupancy head (3 x 3) read an object
    that side's features could not show, so those features are not taught it."""
    grid = raster.output
    keep = np.ones(grid.shape, np.float32)
    rows, cols = grid.shape
    centres = np.floor(grid.to_pixels(unseen[:, :2])).astype(np.int64)
    for (col, row), (length, width) in zip(centres, unseen[:, 3:5]):
        reach = int(np.ceil(np.hypot(length, width) / 2 / grid.cell)) + 1
        r0, r1 = np.clip([row - reach, row + reach + 1], 0, rows)
        c0, c1 = np.clip([col - reach, col + reach + 1], 0, cols)
        keep[r0:r1, c0:c1] = 0.0
    return keep

"""The detector's occupancy head: P0, the probability that a cell lies under an object's footprint
now, read from the BEV features (a perception head, trained on the side's label footprints with
the detector, ``training.detector``).

Per output cell (1.6 m) the head gives ``OCCUPANCY_LOGITS`` logits, one per 0.4 m sub-cell, so that
the map has the raster's resolution (a box 1.8 m wide spans one output cell); they are laid out
into the raster grid (depth to space) and resampled into the side's occupancy grid (0.5 m) as
logits, bilinear, before the sigmoid. P1, the map's flow, stays the occupancy module's
(``models.learned.occupancy``), read at the cells near detections.
"""
from __future__ import annotations

import cv2
import numpy as np

from scenarios.geometry import BevGrid

from .heads import sigmoid
from .raster import STRIDE, RasterGrid

OCCUPANCY_LOGITS = STRIDE * STRIDE
P0_FLOOR = 0.05   # below, a cell is sent and fused as 0: nothing there, and the map stays sparse on the wire


def raster_logits(logits: np.ndarray) -> np.ndarray:
    """``(OCCUPANCY_LOGITS, R, C)`` head logits as one ``(R * STRIDE, C * STRIDE)`` map over the raster
    grid: sub-cell ``(i, j)`` of output cell ``(r, c)`` is channel ``i * STRIDE + j`` (torch's pixel shuffle)."""
    _, rows, cols = logits.shape
    return logits.reshape(STRIDE, STRIDE, rows, cols).transpose(2, 0, 3, 1).reshape(rows * STRIDE, cols * STRIDE)


def p0_map(logits: np.ndarray, raster: RasterGrid, grid: BevGrid) -> np.ndarray:
    """P0, float32 ``grid.shape``, of the head's logits over ``raster``'s grid (same frame): 0
    outside the raster and below ``P0_FLOOR``."""
    source = raster.grid
    # a grid cell centre, in the raster's pixels (centres at integers)
    scale = grid.cell / source.cell
    M = np.array([[scale, 0.0, (grid.x_min + grid.cell / 2 - source.x_min) / source.cell - 0.5],
                  [0.0, scale, (grid.y_min + grid.cell / 2 - source.y_min) / source.cell - 0.5]])
    rows, cols = grid.shape
    # outside the raster the logit is very negative, so that the edge blends towards empty
    resampled = cv2.warpAffine(raster_logits(logits).astype(np.float32), M, (cols, rows),
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=-20.0)
    p0 = sigmoid(resampled)
    p0[p0 < P0_FLOOR] = 0.0
    return p0

"""The detector's output maps and what they decode to: CenterNet-style heads on the output grid.

Per output cell (1.6 m), ``HEADS`` channels: a heat-map logit per class (its peaks are object
centres), the centre's offset inside the cell (in cells), the centre's height above the
frame's ground, the log of the box size (l, w, h) and the heading as its sine and cosine. A peak
is a cell whose heat is the largest of its 3 x 3 neighbours (max-pool suppression, no box NMS).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from scenarios.classes import CLASSES

from .raster import RasterGrid

NUM_CLASSES = len(CLASSES)
OFFSET, Z, LOG_SIZE, YAW = (slice(NUM_CLASSES + a, NUM_CLASSES + b) for a, b in ((0, 2), (2, 3), (3, 6), (6, 8)))
HEADS = NUM_CLASSES + 8
MIN_SCORE = 0.1   # peaks below are not objects
MAX_OBJECTS = 200


@dataclass(frozen=True)
class Peaks:
    """One frame's decoded objects by descending score, and where each was read on the output grid."""

    boxes: np.ndarray      # (K, 7) x y z l w h yaw, sensor frame
    scores: np.ndarray     # (K,)
    classes: np.ndarray    # (K,) int64
    cells: np.ndarray      # (K, 2) int64 row, col of each peak

    def __len__(self) -> int:
        return len(self.scores)


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def decode(heads: np.ndarray, raster: RasterGrid, ground_z: float, min_score: float = MIN_SCORE,
           max_objects: int = MAX_OBJECTS) -> Peaks:
    """The objects of ``(HEADS, rows, cols)`` output maps; ``ground_z`` is the frame's ground in
    the sensor frame (the raster's)."""
    heat = sigmoid(heads[:NUM_CLASSES].astype(np.float32))
    kernel = np.ones((3, 3), np.uint8)
    peak = np.stack([(h == cv2.dilate(h, kernel)) & (h >= min_score) for h in heat])
    cls, row, col = np.nonzero(peak)
    scores = heat[cls, row, col]
    order = np.argsort(-scores, kind="stable")[:max_objects]
    cls, row, col, scores = cls[order], row[order], col[order], scores[order]
    at = heads[:, row, col].astype(np.float64)          # (HEADS, K)
    grid = raster.output
    x = grid.x_min + (col + 0.5 + at[OFFSET][0]) * grid.cell
    y = grid.y_min + (row + 0.5 + at[OFFSET][1]) * grid.cell
    size = np.exp(np.clip(at[LOG_SIZE], -3.0, 3.0))
    yaw = np.arctan2(at[YAW][0], at[YAW][1])
    boxes = np.column_stack([x, y, ground_z + at[Z][0], size.T, yaw])
    return Peaks(boxes.reshape(-1, 7), scores.astype(np.float64), cls.astype(np.int64),
                 np.column_stack([row, col]).astype(np.int64).reshape(-1, 2))

"""The detector's output maps and what they decode to: CenterNet-style heads on the output grid.

Per output cell (1.6 m), ``HEADS`` channels: a heat-map logit per class (its peaks are object
centres), the centre's offset inside the cell (in cells), the centre's height above the
frame's ground, the log of the box size (l, w, h), the box's axis as the sine and cosine of twice
its heading, and a direction logit: whether the object faces along the axis or against it (SECOND
and PointPillars' direction classifier). A box's outline gives its axis, which is well posed; which
way along it the object faces it does not, and a sine and cosine of the heading itself, trained
on both, average to neither. A peak is a cell whose heat is the largest of its 3 x 3 neighbours
(max-pool suppression, no box NMS).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from scenarios.classes import CLASSES
from scenarios.geometry import wrap_angle

from .raster import RasterGrid

NUM_CLASSES = len(CLASSES)
OFFSET, Z, LOG_SIZE, AXIS, DIRECTION = (slice(NUM_CLASSES + a, NUM_CLASSES + b)
                                        for a, b in ((0, 2), (2, 3), (3, 6), (6, 8), (8, 9)))
HEADS = NUM_CLASSES + 9
# The headings the direction logit calls "along the axis" are the half circle centred here (sensor
# frame): its edges, where a small error of the axis turns the heading round, at -67.5 and 112.5
# degrees, lie between the headings of the roads in both sides' frames (the vehicle's along and
# across its road, 0 / +-90 / 180 degrees; the built-in scenes' poles see them at +-45 / +-135).
DIRECTION_CENTRE = np.pi / 8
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


def centre_confidence(heads: np.ndarray) -> np.ndarray:
    """``(R, C)``: how sure ``heads`` are, per cell, that an object's centre is there (the
    largest class heat, in [0, 1]): Where2comm's confidence map."""
    return sigmoid(heads[:NUM_CLASSES].max(axis=0).astype(np.float32))


def heading_axis(sin_2yaw: np.ndarray, cos_2yaw: np.ndarray) -> np.ndarray:
    """The heading along the axis of angle ``atan2(sin_2yaw, cos_2yaw) / 2``: of its two ways, the one
    within a quarter turn of ``DIRECTION_CENTRE`` (``[centre - pi/2, centre + pi/2)``)."""
    axis = np.arctan2(sin_2yaw, cos_2yaw) / 2
    return DIRECTION_CENTRE - np.pi / 2 + np.mod(axis - DIRECTION_CENTRE + np.pi / 2, np.pi)


def encode_heading(yaw: np.ndarray) -> np.ndarray:
    """``(3, ...)``: what the ``AXIS`` and ``DIRECTION`` heads learn of headings ``yaw``: the sine and
    cosine of twice the heading, and +1 where the heading is its axis's ``heading_axis``, -1 where it
    is the other way (the direction's logit: its training target is whether it is positive)."""
    yaw = np.asarray(yaw, np.float64)
    s, c = np.sin(2 * yaw), np.cos(2 * yaw)
    along = np.abs(wrap_angle(yaw - heading_axis(s, c))) < np.pi / 2
    return np.stack([s, c, np.where(along, 1.0, -1.0)])


def decode_heading(sin_2yaw: np.ndarray, cos_2yaw: np.ndarray, direction_logit: np.ndarray) -> np.ndarray:
    """Headings in [-pi, pi): the axis's ``heading_axis``, turned round where the direction logit is negative."""
    return wrap_angle(heading_axis(sin_2yaw, cos_2yaw) + np.where(np.asarray(direction_logit) < 0, np.pi, 0.0))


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
    yaw = decode_heading(at[AXIS][0], at[AXIS][1], at[DIRECTION][0])
    boxes = np.column_stack([x, y, ground_z + at[Z][0], size.T, yaw])
    return Peaks(boxes.reshape(-1, 7), scores.astype(np.float64), cls.astype(np.int64),
                 np.column_stack([row, col]).astype(np.int64).reshape(-1, 2))

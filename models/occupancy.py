"""Occupancy as a probability map P0 and its linear flow P1 (per second): P(t) = P0 + t P1.

Rasterised from tracked detections in a side's BEV grid: P0 is each footprint filled with
its score (max where they overlap); P1 is the change of that map over one second when
every box moves along its velocity, so two maps cross the wire instead of a sequence.
"""
from __future__ import annotations

import cv2
import numpy as np

from scenarios.geometry import BevGrid, box_corners_bev

from .detections import Detections

FLOW_HORIZON_S = 1.0


def footprint_map(boxes: np.ndarray, scores: np.ndarray, grid: BevGrid) -> np.ndarray:
    canvas = np.zeros(grid.shape, np.float32)
    if len(boxes) == 0:
        return canvas
    corners = (grid.to_pixels(box_corners_bev(boxes)) - 0.5) * 16  # cv2 pixel centres, 4 fractional bits
    for poly, score in sorted(zip(np.round(corners).astype(np.int32), scores), key=lambda x: x[1]):
        cv2.fillPoly(canvas, [poly], float(score), lineType=cv2.LINE_8, shift=4)  # highest score drawn last
    return canvas


def occupancy_from_detections(dets: Detections, grid: BevGrid, min_score: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    keep = dets.scores >= min_score
    p0 = footprint_map(dets.boxes[keep], dets.scores[keep], grid)
    later = dets.moved(FLOW_HORIZON_S).subset(keep)
    p1 = (footprint_map(later.boxes, later.scores, grid) - p0) / FLOW_HORIZON_S
    return p0, p1

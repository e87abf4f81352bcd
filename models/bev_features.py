"""Dense BEV feature maps for the early-fusion baseline, and the detection head that reads them.

An emulated encoder renders a side's detections into a CenterPoint-like map over its BEV grid:

    0      heat: a Gaussian at each centre (sigma a quarter of the longer side, at least a cell), peak = score
    1-4    class probabilities (one-hot)       5, 6   sin, cos of the heading
    7-9    log l, w, h                          10     z of the centre
    11, 12 velocity over the ground             13, 14 the centre's x, y in the map's own frame
    15-    zero: the room a learned encoder would fill (``channels``, 64 by default)

Each cell holds the attributes of the object whose heat is highest there. The map crosses the
wire as it is; the vehicle moves each cell along the velocity it holds to its own time
(``moved``), warps the map into its own grid, keeps per cell the side with the higher heat, and
decodes peaks back into detections.
"""
from __future__ import annotations

import cv2
import numpy as np

from scenarios.classes import CLASSES
from scenarios.geometry import BevGrid, transform_points

from .detections import Detections

DEFAULT_CHANNELS = 64
HEAT, CLASS0, SIN, COS, LOG_SIZE, Z, VELOCITY, CENTRE = 0, 1, 5, 6, 7, 10, 11, 13
USED_CHANNELS = 15
MIN_HEAT = 0.1
PEAK_MERGE_M = 1.0


def render(dets: Detections, grid: BevGrid, channels: int = DEFAULT_CHANNELS) -> np.ndarray:
    if channels < USED_CHANNELS:
        raise ValueError(f"a feature map needs at least {USED_CHANNELS} channels, got {channels}")
    rows, cols = grid.shape
    features = np.zeros((rows, cols, channels), np.float32)
    centres = grid.cell_centres()
    for box, velocity, score, cls in zip(dets.boxes, dets.velocities, dets.scores, dets.classes):
        sigma = max(box[3] / 4.0, box[4] / 4.0, grid.cell)  # at least a cell, or small objects fall between centres
        reach = int(np.ceil(3 * sigma / grid.cell)) + 1
        col, row = np.floor(grid.to_pixels(box[:2])).astype(int)
        r0, r1, c0, c1 = (max(row - reach, 0), min(row + reach + 1, rows),
                          max(col - reach, 0), min(col + reach + 1, cols))
        if r0 >= r1 or c0 >= c1:
            continue
        d2 = ((centres[r0:r1, c0:c1] - box[:2]) ** 2).sum(-1)
        heat = score * np.exp(-d2 / (2 * sigma ** 2))
        window = features[r0:r1, c0:c1]
        wins = heat > window[..., HEAT]
        attributes = np.zeros(USED_CHANNELS, np.float32)
        attributes[CLASS0 + cls] = 1.0
        attributes[SIN], attributes[COS] = np.sin(box[6]), np.cos(box[6])
        attributes[LOG_SIZE:LOG_SIZE + 3] = np.log(np.maximum(box[3:6], 1e-3))
        attributes[Z] = box[2]
        attributes[VELOCITY:VELOCITY + 2] = velocity
        attributes[CENTRE:CENTRE + 2] = box[:2]
        window[wins, :USED_CHANNELS] = attributes
        window[wins, HEAT] = heat[wins]
    return features


def to_frame(features: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Re-express a map's frame-dependent attributes (heading, velocity, centre) through ``T``,
    after its cells were warped into the new grid."""
    out = features.copy()
    rotation = np.arctan2(T[1, 0], T[0, 0])
    c, s = np.cos(rotation), np.sin(rotation)
    sin, cos = features[..., SIN], features[..., COS]
    out[..., SIN], out[..., COS] = s * cos + c * sin, c * cos - s * sin
    v = features[..., VELOCITY:VELOCITY + 2]
    out[..., VELOCITY], out[..., VELOCITY + 1] = c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]
    centre = features[..., CENTRE:CENTRE + 2].reshape(-1, 2).astype(np.float64)
    out[..., CENTRE:CENTRE + 2] = transform_points(T, centre).reshape(features.shape[:2] + (2,))
    out[..., Z] = features[..., Z] + T[2, 3]
    return out


def moved(features: np.ndarray, grid: BevGrid, dt_s: float) -> np.ndarray:
    """The map's TCLF: each cell that holds an object moved along that object's velocity over
    ``dt_s``, its centre with it, and where two cells land on one the higher heat kept.

    Every cell of one object holds that object's velocity, and cell centres sit at half
    pixels, so its cells all move by one whole number of cells: the object moves whole, its
    decoded centre exactly by ``velocity * dt_s``. A cell moved off the grid is lost."""
    heat, velocity = features[..., HEAT], features[..., VELOCITY:VELOCITY + 2]
    moving = (heat > 0) & np.any(velocity != 0, axis=-1)
    if not dt_s or not moving.any():
        return features
    rows, cols = np.nonzero(moving)
    cells = features[rows, cols]
    step = dt_s * cells[:, VELOCITY:VELOCITY + 2]
    cells[:, CENTRE:CENTRE + 2] += step
    to_col, to_row = np.floor(grid.to_pixels(grid.cell_centres()[rows, cols] + step)).astype(int).T
    out = features.copy()
    out[rows, cols] = 0.0
    height, width = heat.shape
    on_grid = (to_row >= 0) & (to_row < height) & (to_col >= 0) & (to_col < width)
    cells, to_row, to_col = cells[on_grid], to_row[on_grid], to_col[on_grid]
    # lowest heat first, so that of the cells landing on one the hottest is written last and stays
    order = np.argsort(cells[:, HEAT], kind="stable")
    cells, to_row, to_col = cells[order], to_row[order], to_col[order]
    wins = cells[:, HEAT] > out[to_row, to_col, HEAT]
    out[to_row[wins], to_col[wins]] = cells[wins]
    return out


def fuse(own: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Per cell, the side whose heat is higher."""
    width = min(own.shape[-1], other.shape[-1])
    take = other[..., HEAT] > own[..., HEAT]
    fused = own[..., :width].copy()
    fused[take] = other[take][..., :width]
    return fused


def decode(features: np.ndarray, grid: BevGrid) -> Detections:
    """Detections at the local maxima of the heat, one per object (peaks closer than a metre merge)."""
    heat = features[..., HEAT]
    peaks = (heat >= MIN_HEAT) & (heat >= cv2.dilate(heat, np.ones((3, 3), np.uint8)))
    rows, cols = np.nonzero(peaks)
    order = np.argsort(-heat[rows, cols], kind="stable")
    kept: list[int] = []
    centres = features[rows, cols][:, CENTRE:CENTRE + 2]
    for i in order:
        if all(np.linalg.norm(centres[i] - centres[j]) > PEAK_MERGE_M for j in kept):
            kept.append(i)
    cells = features[rows[kept], cols[kept]]
    boxes = np.column_stack([cells[:, CENTRE:CENTRE + 2], cells[:, Z], np.exp(cells[:, LOG_SIZE:LOG_SIZE + 3]),
                             np.arctan2(cells[:, SIN], cells[:, COS])]).astype(np.float64).reshape(-1, 7)
    classes = np.argmax(cells[:, CLASS0:CLASS0 + len(CLASSES)], axis=1).astype(np.int64)
    return Detections(boxes, cells[:, VELOCITY:VELOCITY + 2].astype(np.float64).reshape(-1, 2),
                      cells[:, HEAT].astype(np.float64), classes, np.zeros(len(kept), np.int64))

"""What the network learns towards: each frame's targets on the output grid (heat maps, the other
heads' regressions and the objects' cells), the mirror augmentation, and the batches of inputs and
targets (for ``FUSED`` frames also the units' rasters, their warps, what the fusion is told of
them, which are sent as where2comm sends them, and the gradient mask)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from evaluation.occupancy import occupancy_of_boxes
from models.lidar.detector import fusion_context
from models.lidar.heads import HEADS, NUM_CLASSES, encode_heading
from models.lidar.raster import RASTERS, RasterGrid

from .feature_fusion import unit_theta
from .frames import FUSED, Frames
from .gradient_mask import taught_cells

MIN_OVERLAP = 0.1
SPARSE_SHARE = 0.5   # of the fused samples, those whose unit sends as where2comm does


def gaussian_radius(length: np.ndarray, width: np.ndarray, min_overlap: float = MIN_OVERLAP) -> np.ndarray:
    """CenterNet's heat-map radius (in the units of the sizes): the largest corner shift at which
    a box still has IoU ``min_overlap`` with itself shifted, the smallest of its three cases."""
    h, w = length, width
    b1, c1 = h + w, w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + np.sqrt(b1 ** 2 - 4 * c1)) / 2
    b2, c2 = 2 * (h + w), (1 - min_overlap) * w * h
    r2 = (b2 + np.sqrt(b2 ** 2 - 16 * c2)) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (h + w), (min_overlap - 1) * w * h
    r3 = (b3 + np.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return np.minimum(np.minimum(r1, r2), r3)


def targets(boxes: np.ndarray, classes: np.ndarray, ground: float, raster: RasterGrid):
    """Heat maps ``(NUM_CLASSES, R, C)``, the targets of the other heads ``(HEADS - NUM_CLASSES, R, C)``
    (in their order; the direction as +1 or -1) and the mask of the objects' cells ``(R, C)`` of one
    frame, on the output grid."""
    grid = raster.output
    rows, cols = grid.shape
    heat = np.zeros((NUM_CLASSES, rows, cols), np.float32)
    regression = np.zeros((HEADS - NUM_CLASSES, rows, cols), np.float32)
    mask = np.zeros((rows, cols), np.float32)
    u, v = (boxes[:, 0] - grid.x_min) / grid.cell, (boxes[:, 1] - grid.y_min) / grid.cell
    inside = (u >= 0) & (u < cols) & (v >= 0) & (v < rows)
    radius = np.maximum(np.floor(gaussian_radius(boxes[:, 3] / grid.cell, boxes[:, 4] / grid.cell)), 0).astype(int)
    yy, xx = np.mgrid[0:rows, 0:cols]
    for k in np.flatnonzero(inside):
        col, row, r = int(u[k]), int(v[k]), radius[k]
        sigma = (2 * r + 1) / 6
        lo_r, hi_r, lo_c, hi_c = max(row - r, 0), min(row + r + 1, rows), max(col - r, 0), min(col + r + 1, cols)
        patch = np.exp(-((yy[lo_r:hi_r, lo_c:hi_c] - row) ** 2 + (xx[lo_r:hi_r, lo_c:hi_c] - col) ** 2)
                       / (2 * sigma ** 2))
        c = classes[k]
        heat[c, lo_r:hi_r, lo_c:hi_c] = np.maximum(heat[c, lo_r:hi_r, lo_c:hi_c], patch)
        x, y, z, length, width, height, yaw = boxes[k]
        regression[:, row, col] = (u[k] - col - 0.5, v[k] - row - 0.5, z - ground,
                                   np.log(length), np.log(width), np.log(height), *encode_heading(yaw))
        mask[row, col] = 1.0
    return heat, regression, mask


def mirrored(raster_map: np.ndarray, boxes: np.ndarray, raster: RasterGrid) -> tuple[np.ndarray, np.ndarray]:
    """The frame mirrored across the sensor's x axis: y and the heading negated (its targets, axis and
    direction, are those of the mirrored heading). Both sides' grids are symmetric in y, so the
    raster's rows reverse."""
    flipped = boxes.copy()
    flipped[:, 1] = raster.grid.y_min + raster.grid.y_max - flipped[:, 1]
    flipped[:, 6] = -flipped[:, 6]
    return raster_map[:, ::-1].copy(), flipped


@dataclass
class Batch:
    """Network inputs and targets of a batch: rasters, and for ``FUSED`` frames the units' rasters,
    the affine maps that warp their features into the vehicle's (``unit_theta``), the fusion's
    context (``fusion_context``), whether the unit sends only its confident cells (1) or all,
    and where each side's features may learn from the fused map's loss (``taught_cells``); the
    heads' targets (``targets``) and the occupied cells of the raster grid."""

    inputs: torch.Tensor
    heat: torch.Tensor
    wanted: torch.Tensor
    mask: torch.Tensor
    occupied: torch.Tensor
    unit_inputs: torch.Tensor | None = None
    unit_theta: torch.Tensor | None = None
    context: torch.Tensor | None = None
    sparse: torch.Tensor | None = None
    taught: torch.Tensor | None = None     # (B, 2, R, C): the vehicle's features, the unit's


MIRROR = np.diag([1.0, -1.0, 1.0, 1.0])   # across a sensor's x axis


def batch_of(frames: list[Frames], picks: list[tuple[int, int]], rng: np.random.Generator | None) -> Batch:
    """The batch of frames ``picks`` (index into ``frames``, frame), each mirrored half the time
    by ``rng`` and a fused one's unit sending sparse cells ``SPARSE_SHARE`` of the time (never
    without one)."""
    columns: dict[str, list[np.ndarray]] = {name: [] for name in ("inputs", "heat", "wanted", "mask", "occupied",
                                                                  "unit_inputs", "unit_theta", "context", "sparse",
                                                                  "taught")}
    for f, k in picks:
        side = frames[f]
        raster = RASTERS[side.side]
        raster_map, boxes = side.rasters[k].astype(np.float32) / 255.0, side.boxes[k]
        unit_map = side.unit_rasters[k].astype(np.float32) / 255.0 if side.kind == FUSED else None
        mirror = rng is not None and rng.random() < 0.5
        if mirror:
            raster_map, boxes = mirrored(raster_map, boxes, raster)
        heat, regression, mask = targets(boxes, side.classes[k], side.grounds[k], raster)
        columns["inputs"].append(raster_map)
        columns["heat"].append(heat)
        columns["wanted"].append(regression)
        columns["mask"].append(mask)
        columns["occupied"].append(occupancy_of_boxes(boxes, raster.grid).astype(np.float32))
        if unit_map is not None:
            T_inf_veh = side.T_inf_veh[k]
            if mirror:  # both frames mirrored: the chain between them is too
                unit_map, T_inf_veh = unit_map[:, ::-1].copy(), MIRROR @ T_inf_veh @ MIRROR
            columns["unit_inputs"].append(unit_map)
            columns["unit_theta"].append(unit_theta(T_inf_veh))
            columns["context"].append(fusion_context(T_inf_veh, side.ages_s[k]))
            columns["sparse"].append(np.float32(rng is not None and rng.random() < SPARSE_SHARE))
            columns["taught"].append(np.stack([taught_cells(boxes[~seen_by], raster)
                                               for seen_by in side.seen_by[k].T]))
    return Batch(**{name: torch.from_numpy(np.stack(values).astype(np.float32)) if values else None
                    for name, values in columns.items()})

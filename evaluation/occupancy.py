"""Occupancy IoU near and far around the ego, instance-agnostic, as UniAD and UniV2X report it.

The prediction is a probability map in a BEV grid, occupied where it reaches ``threshold``. The
ground truth is the union of the footprints of the ground-truth boxes of that frame, every class
alike, rasterised by :func:`evaluation.mapping.fill_polygons` (a cell is occupied when a footprint
touches it, the rule :mod:`models.occupancy` draws its map with, so that a perfect prediction
scores 1). ``iou_near`` counts the cells whose centre lies within 15 m of the sensor origin in
both ``x`` and ``y`` (30 m x 30 m), ``iou_far`` within 25 m (50 m x 50 m); intersection and union
are summed over the sequence, ``None`` while the union is empty.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from scenarios.geometry import VEHICLE_GRID, BevGrid, box_corners_bev

from .mapping import SummedIou, fill_polygons

# Half sides of the evaluated squares about the sensor origin, metres.
REGIONS_HALF_SIDE_M = {"near": 15.0, "far": 25.0}


def occupancy_of_boxes(boxes: ArrayLike, grid: BevGrid) -> np.ndarray:
    """Bool mask of the cells the footprints of ``(M, 7)`` boxes touch."""
    return fill_polygons(box_corners_bev(boxes), grid)


@dataclass
class OccupancyAccumulator:
    grid: BevGrid = VEHICLE_GRID
    threshold: float = 0.5
    _regions: dict[str, tuple[slice, slice]] = field(init=False, repr=False)
    _iou: dict[str, SummedIou] = field(init=False, repr=False)

    def __post_init__(self):
        centres = self.grid.cell_centres()

        def within(coordinates: np.ndarray, half: float) -> slice:
            inside = np.flatnonzero(np.abs(coordinates) <= half)
            return slice(inside[0], inside[-1] + 1) if len(inside) else slice(0, 0)
        # Chebyshev: squares, not discs, so a block of rows and columns
        self._regions = {name: (within(centres[:, 0, 1], half), within(centres[0, :, 0], half))
                         for name, half in REGIONS_HALF_SIDE_M.items()}
        self._iou = {name: SummedIou() for name in REGIONS_HALF_SIDE_M}

    def add_frame(self, pred_probability: ArrayLike, gt_boxes: ArrayLike) -> None:
        pred_probability = np.asarray(pred_probability, dtype=np.float64)
        if pred_probability.shape != self.grid.shape:
            raise ValueError(f"occupancy map {pred_probability.shape} does not fit the grid {self.grid.shape}")
        pred = pred_probability >= self.threshold
        gt = occupancy_of_boxes(gt_boxes, self.grid)
        for name, region in self._regions.items():
            self._iou[name].add(pred[region], gt[region])

    def summary(self) -> dict:
        return {f"iou_{name}": iou.iou for name, iou in self._iou.items()}

"""A point cloud as the detector's input: a bird's-eye-view raster over the side's grid.

Per 0.4 m cell, ``CHANNELS``: the share of the cell's points in each slice of height above the
ground (four slices up to 4 m), the highest point's height, the point density and the mean
intensity, each scaled to about [0, 1]. Heights are taken above the frame's ground, found as the
most common point height near the sensor, so that one network serves a roof LiDAR (ground about
2 m below it) and a pole-mounted one (6 m or more) and a data set's frames whatever their
sensor's mounting height.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from scenarios.dataset import INFRASTRUCTURE, VEHICLE
from scenarios.geometry import BevGrid

SLICES_M = (0.2, 0.7, 1.4, 2.4, 4.0)   # edges of the height slices above the ground
MAX_HEIGHT_M = SLICES_M[-1]
DENSITY_FULL = 32                      # points in a 0.4 m cell that read as density 1
GROUND_REACH_M = 30.0                  # the ground is found among the points this close (horizontally)
GROUND_BIN_M = 0.1
CHANNELS = ("slice_0", "slice_1", "slice_2", "slice_3", "max_height", "density", "intensity")
STRIDE = 4                             # the detector's output cells: 1.6 m
_DENSITY = (np.log1p(np.arange(DENSITY_FULL + 1)) / np.log1p(DENSITY_FULL)).astype(np.float32)  # by point count


@dataclass(frozen=True)
class RasterGrid:
    """The raster of one side: its grid (0.4 m cells, a multiple of the detector's stride 8 in
    cells) and the detector's output grid over the same extent."""

    grid: BevGrid

    def __post_init__(self):
        rows, cols = self.grid.shape
        if rows % (2 * STRIDE) or cols % (2 * STRIDE):
            raise ValueError(f"raster grid {self.grid} is not a multiple of {2 * STRIDE} cells")

    @property
    def output(self) -> BevGrid:
        g = self.grid
        return BevGrid(g.x_min, g.x_max, g.y_min, g.y_max, g.cell * STRIDE)


# the sides' grids of the UniV2X reference (102.4 m square, 256 x 256 at 0.4 m)
RASTERS = {VEHICLE: RasterGrid(BevGrid(-51.2, 51.2, -51.2, 51.2, 0.4)),
           INFRASTRUCTURE: RasterGrid(BevGrid(0.0, 102.4, -51.2, 51.2, 0.4))}


def ground_height(points: np.ndarray) -> float:
    """The frame's ground height in its sensor frame: the mode of the point heights within
    ``GROUND_REACH_M`` (most returns near a LiDAR are the road's), 0 for an empty cloud."""
    near = points[np.hypot(points[:, 0], points[:, 1]) < GROUND_REACH_M, 2]
    if len(near) == 0:
        return 0.0
    lo = float(near.min())
    counts = np.bincount(((near - lo) / GROUND_BIN_M).astype(np.int64))
    return lo + (int(np.argmax(counts)) + 0.5) * GROUND_BIN_M


def rasterize(points: np.ndarray, raster: RasterGrid, ground_z: float) -> np.ndarray:
    """``(len(CHANNELS), rows, cols)`` float32 raster of an ``(N, 4)`` cloud ``x y z intensity``
    in the side's sensor frame, heights above ``ground_z`` (``ground_height``); points outside
    the grid or above ``MAX_HEIGHT_M`` are left out."""
    grid = raster.grid
    rows, cols = grid.shape
    height = points[:, 2] - ground_z
    col = np.floor((points[:, 0] - grid.x_min) / grid.cell).astype(np.int64)
    row = np.floor((points[:, 1] - grid.y_min) / grid.cell).astype(np.int64)
    keep = (col >= 0) & (col < cols) & (row >= 0) & (row < rows) & (height < MAX_HEIGHT_M)
    cell, height, intensity = row[keep] * cols + col[keep], height[keep], points[keep, 3]
    n, bands = rows * cols, len(SLICES_M)
    # every point's band: 0 at the ground, k + 1 in slice k; counted per cell and band at once
    band = np.searchsorted(np.asarray(SLICES_M, np.float32), height, side="right")
    per_band = np.bincount(band * n + cell, minlength=bands * n).reshape(bands, n)
    count = per_band.sum(axis=0)
    seen = np.maximum(count, 1).astype(np.float32)
    out = np.empty((len(CHANNELS), n), np.float32)
    np.divide(per_band[1:], seen, out=out[:bands - 1])
    top = np.zeros(n, np.float32)
    np.maximum.at(top, cell, np.maximum(height, 0.0))
    out[4] = top / MAX_HEIGHT_M
    out[5] = _DENSITY[np.minimum(count, DENSITY_FULL)]
    out[6] = np.bincount(cell, weights=intensity, minlength=n).astype(np.float32) / seen / np.float32(255.0)
    return out.reshape(len(CHANNELS), rows, cols)


def obstacles(raster_map: np.ndarray, raster: RasterGrid, ground_z: float) -> np.ndarray:
    """``(M, 7)`` boxes of what the sensor got returns from above the ground, detected or not:
    the 8-connected groups of raster cells holding a point above the lowest slice, each as the
    upright, axis-aligned box around its cells up to its highest point."""
    above = raster_map[:len(SLICES_M) - 1].sum(axis=0) > 0
    count, labels, stats, _ = cv2.connectedComponentsWithStats(above.astype(np.uint8), connectivity=8)
    if count <= 1:
        return np.zeros((0, 7))
    top, grouped = np.zeros(count, np.float32), labels.ravel() > 0
    np.maximum.at(top, labels.ravel()[grouped], raster_map[4].ravel()[grouped] * MAX_HEIGHT_M)
    grid, stats, top = raster.grid, stats[1:].astype(np.float64), np.maximum(top[1:].astype(np.float64), 0.1)
    left, bottom, cols, rows = (stats[:, k] for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                                       cv2.CC_STAT_HEIGHT))
    return np.column_stack([grid.x_min + (left + cols / 2) * grid.cell, grid.y_min + (bottom + rows / 2) * grid.cell,
                            ground_z + top / 2, cols * grid.cell, rows * grid.cell, top, np.zeros(len(top))])

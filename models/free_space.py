"""What the ego's own sensor sees empty, and the roadside occupancy it contradicts.

Infrastructure occupancy in cells within FREE_SPACE_RANGE_M of the ego that the ego's own sensor
sees empty (no obstacle it got returns from there, nor in the shadow of one) is down-weighted by
SEEN_FREE_WEIGHT, not removed: at close range a sensor's free space is rarely wrong, and the
roadside map is older than the ego's view.
"""
from __future__ import annotations

import functools

import numpy as np

from scenarios.geometry import BevGrid, box_corners_bev, wrap_angle

FREE_SPACE_RANGE_M = 15.0
SEEN_FREE_WEIGHT = 0.25
OCCUPIED = 0.5                 # the cells counted as contradicted: infrastructure says occupied
SEEN_MARGIN_M = 1.0            # around an obstacle: the infrastructure's position noise and latency blur edges


def seen_free(obstacles: np.ndarray, grid: BevGrid) -> np.ndarray:
    """Cells within FREE_SPACE_RANGE_M of the ego's sensor that it sees empty: outside the
    obstacles' footprints (grown by SEEN_MARGIN_M) and the shadows they cast from the sensor."""
    rows, cols, rng, angle = _cells_in_range(grid)
    free = np.zeros(grid.shape, bool)
    free[rows, cols] = True
    casting = np.array(obstacles, np.float64).reshape(-1, 7)
    casting[:, 3:5] += 2 * SEEN_MARGIN_M
    if len(casting):
        corners = box_corners_bev(casting)                                   # (D, 4, 2)
        centre_angle = np.arctan2(casting[:, 1], casting[:, 0])
        corner_angle = np.arctan2(corners[..., 1], corners[..., 0])
        half_span = np.abs(wrap_angle(corner_angle - centre_angle[:, None])).max(axis=1)
        near = np.hypot(corners[..., 0], corners[..., 1]).min(axis=1)
        close = near <= FREE_SPACE_RANGE_M  # one further away shades nothing in range
        centre_angle, half_span, near = centre_angle[close], half_span[close], near[close]
        within = np.abs(wrap_angle(angle[:, None] - centre_angle[None])) <= half_span[None]
        hidden = (within & (rng[:, None] >= near[None])).any(axis=1)
        free[rows[hidden], cols[hidden]] = False
    return free


@functools.lru_cache(maxsize=4)
def _cells_in_range(grid: BevGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The cells within FREE_SPACE_RANGE_M of the sensor: rows, columns, range and bearing (the
    same in every frame, so made once per grid)."""
    centres = grid.cell_centres()
    rng = np.hypot(centres[..., 0], centres[..., 1])
    rows, cols = np.nonzero(rng <= FREE_SPACE_RANGE_M)
    cells = rows, cols, rng[rows, cols], np.arctan2(centres[rows, cols, 1], centres[rows, cols, 0])
    for array in cells:
        array.setflags(write=False)
    return cells


def down_weight_seen_free(infra: np.ndarray, obstacles: np.ndarray, grid: BevGrid) -> tuple[np.ndarray, int]:
    """Infrastructure occupancy (vehicle grid) down-weighted where the ego sees free space, and how
    many cells the infrastructure called occupied there."""
    free = seen_free(obstacles, grid)
    contradicted = int((free & (infra >= OCCUPIED)).sum())
    if not contradicted:
        return infra, 0
    out = infra.copy()
    out[free] *= SEEN_FREE_WEIGHT
    return out, contradicted

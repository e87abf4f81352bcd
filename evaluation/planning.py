"""Open-loop planning metrics: L2 error, collision rate and off-road rate at 2.5 s, 3.5 s, 4.5 s.

A plan is 10 waypoints ``(x, y)`` at 0.5 s steps in the ego frame at ``t`` (index ``k`` is time
``0.5 (k + 1)`` s). The figures follow UniAD's / ST-P3's convention: the figure at time ``T``
averages over every step up to ``T``, not the step at ``T`` alone, and ``avg`` is the mean of the
three figures.

- ``l2_m``: mean Euclidean distance, metres, between plan and expert waypoints.
- ``collision_rate``: percent of frame-steps whose ego footprint overlaps a ground-truth box of
  that step (a positive BEV intersection). As UniAD does, a step where the expert's own footprint
  collides is not counted as a collision, but stays in the total: the labels, not the plan, are
  at fault there.
- ``offroad_rate``: percent of frame-steps whose footprint leaves the drivable area: its centre or
  a corner in a non-drivable cell or outside the grid. Only frames given a drivable area count;
  without one (a data set with no map) L2 and collisions are still scored, off-road is None.

The ego footprint is 4.084 m x 1.85 m, centred on the waypoint and heading along the trajectory:
from the previous waypoint (the first from the origin), keeping the previous heading over steps
shorter than :data:`MIN_HEADING_STEP_M`, where the direction is noise. The heading starts at 0,
the ego's own ``+x``. The ground-truth boxes must leave out the ego itself.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence, Union

import numpy as np
from numpy.typing import ArrayLike

from scenarios.geometry import VEHICLE_GRID, BevGrid, box_corners_bev

NUM_WAYPOINTS = 10
EGO_LENGTH_M, EGO_WIDTH_M = 4.084, 1.85
MIN_HEADING_STEP_M = 0.1
# Reported horizons and the number of steps up to each: 2.5 s is waypoint index 4, i.e. 5 steps.
HORIZON_STEPS = {"2.5s": 5, "3.5s": 7, "4.5s": 9}

# The drivable area of one frame: a bool mask in the accumulator's grid, or a test of ``(N, 2)``
# points in the frame at ``t`` returning ``(N,)`` bools.
Drivable = Union[np.ndarray, Callable[[np.ndarray], np.ndarray]]


def ego_footprints(waypoints: ArrayLike) -> np.ndarray:
    """``(K, 7)`` boxes of the ego at each waypoint, heading along the trajectory (BEV only: z, h = 0)."""
    waypoints = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
    step = np.diff(waypoints, axis=0, prepend=np.zeros((1, 2)))
    steered = np.hypot(step[:, 0], step[:, 1]) >= MIN_HEADING_STEP_M
    # each waypoint heads along the last step long enough to have a direction, if any
    last = np.maximum.accumulate(np.where(steered, np.arange(len(waypoints)), -1))
    headings = np.where(last >= 0, np.arctan2(step[:, 1], step[:, 0])[np.maximum(last, 0)], 0.0)
    boxes = np.zeros((len(waypoints), 7))
    boxes[:, :2], boxes[:, 3], boxes[:, 4], boxes[:, 6] = waypoints, EGO_LENGTH_M, EGO_WIDTH_M, headings
    return boxes


def footprints_overlap(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Whether the footprints of ``(P, 7)`` boxes ``a[p]`` and ``b[p]`` overlap in a positive area,
    pair by pair: ``bev_iou > 0`` (touching edges are no overlap) without clipping polygons. The
    two differ only on slivers thinner than the clipping's rounding resolves (around 1e-15 m).

    Separating axes: two rectangles are apart exactly where on one of their four edge directions
    the distance of their centres is at least the sum of their half extents.
    """
    a, b = np.asarray(a, dtype=np.float64).reshape(-1, 7), np.asarray(b, dtype=np.float64).reshape(-1, 7)
    cos_a, sin_a, cos_b, sin_b = np.cos(a[:, 6]), np.sin(a[:, 6]), np.cos(b[:, 6]), np.sin(b[:, 6])
    # b's heading in a's frame: |cos| and |sin| of the angle between them
    along, across = np.abs(cos_a * cos_b + sin_a * sin_b), np.abs(cos_a * sin_b - sin_a * cos_b)
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    la, wa, lb, wb = a[:, 3] / 2.0, a[:, 4] / 2.0, b[:, 3] / 2.0, b[:, 4] / 2.0
    apart = ((np.abs(dx * cos_a + dy * sin_a) >= la + lb * along + wb * across)
             | (np.abs(dy * cos_a - dx * sin_a) >= wa + lb * across + wb * along)
             | (np.abs(dx * cos_b + dy * sin_b) >= lb + la * along + wa * across)
             | (np.abs(dy * cos_b - dx * sin_b) >= wb + la * across + wa * along))
    return ~apart


def _collides(footprints: np.ndarray, boxes_per_step: Sequence[np.ndarray]) -> np.ndarray:
    step = np.repeat(np.arange(len(footprints)), [len(boxes) for boxes in boxes_per_step])
    hit = footprints_overlap(footprints[step], np.concatenate(boxes_per_step))
    return np.bincount(step[hit], minlength=len(footprints)) > 0


def _mask_test(mask: np.ndarray, grid: BevGrid) -> Callable[[np.ndarray], np.ndarray]:
    def drivable(points: np.ndarray) -> np.ndarray:
        col_row = np.floor(grid.to_pixels(points)).astype(np.int64)
        rows, cols = grid.shape
        inside = (col_row[:, 0] >= 0) & (col_row[:, 0] < cols) & (col_row[:, 1] >= 0) & (col_row[:, 1] < rows)
        result = np.zeros(len(points), dtype=bool)
        result[inside] = mask[col_row[inside, 1], col_row[inside, 0]]
        return result
    return drivable


@dataclass
class PlanningAccumulator:
    """Plans scored against the expert, the future ground-truth boxes and the drivable area.

    ``grid`` is the grid of the drivable masks given to :meth:`add_frame`.
    """

    grid: BevGrid = VEHICLE_GRID
    num_frames: int = field(default=0, init=False)
    _l2_m: list[np.ndarray] = field(default_factory=list, init=False, repr=False)
    _collision: list[np.ndarray] = field(default_factory=list, init=False, repr=False)
    _offroad: list[np.ndarray] = field(default_factory=list, init=False, repr=False)

    def add_frame(self, plan: ArrayLike, expert: ArrayLike, future_boxes: Sequence[ArrayLike],
                  drivable: Drivable | None) -> None:
        """``future_boxes[k]``: ``(M_k, 7)`` ground-truth boxes at ``t + 0.5 (k + 1)`` s in the frame at ``t``;
        ``drivable`` None where there is no map: the frame counts for L2 and collisions only."""
        plan, expert = np.asarray(plan, dtype=np.float64), np.asarray(expert, dtype=np.float64)
        for name, trajectory in (("plan", plan), ("expert", expert)):
            if trajectory.shape != (NUM_WAYPOINTS, 2):
                raise ValueError(f"{name} must be ({NUM_WAYPOINTS}, 2) waypoints, not {trajectory.shape}")
        if len(future_boxes) != NUM_WAYPOINTS:
            raise ValueError(f"future_boxes must hold {NUM_WAYPOINTS} steps, not {len(future_boxes)}")
        boxes_per_step = [np.asarray(b, dtype=np.float64).reshape(-1, 7) for b in future_boxes]
        footprints = ego_footprints(plan)
        if drivable is not None:
            if callable(drivable):
                is_drivable = drivable
            else:
                mask = np.asarray(drivable, dtype=bool)
                if mask.shape != self.grid.shape:
                    raise ValueError(f"drivable mask {mask.shape} does not fit the grid {self.grid.shape}")
                is_drivable = _mask_test(mask, self.grid)
            # Centre then the four corners of each step: (10, 5, 2).
            probes = np.concatenate([plan[:, None, :], box_corners_bev(footprints)], axis=1)
            on_road = np.asarray(is_drivable(probes.reshape(-1, 2)), dtype=bool).reshape(NUM_WAYPOINTS, -1)
            self._offroad.append(~on_road.all(axis=1))
        self._l2_m.append(np.linalg.norm(plan - expert, axis=1))
        self._collision.append(_collides(footprints, boxes_per_step)
                               & ~_collides(ego_footprints(expert), boxes_per_step))
        self.num_frames += 1

    def summary(self) -> dict:
        per_step = {"l2_m": (self._l2_m, 1.0), "collision_rate": (self._collision, 100.0),
                    "offroad_rate": (self._offroad, 100.0)}
        return {name: self._by_horizon(frames, scale) for name, (frames, scale) in per_step.items()}

    def _by_horizon(self, frames: list[np.ndarray], scale: float) -> dict[str, float | None]:
        if not frames:
            return {**{horizon: None for horizon in HORIZON_STEPS}, "avg": None}
        values = np.stack(frames).astype(np.float64)  # (frames, steps)
        figures = {horizon: scale * float(values[:, :steps].mean()) for horizon, steps in HORIZON_STEPS.items()}
        return {**figures, "avg": float(np.mean(list(figures.values())))}

"""Online-mapping IoU: lanes and crosswalks rasterised in a BEV grid, IoU summed over a sequence.

Prediction and ground truth go through the same :func:`rasterize_elements`, so that the raster
rule cancels out: a cell belongs to an element when the element's area touches it, the rule of
``cv2.fillPoly`` that :mod:`models.occupancy` also draws with (4 fractional bits). A lane is its
polyline widened to ``lane_width_m`` (every point within half the width of it, flat ends); a
crosswalk is the polygon its closed polyline outlines. IoU is the intersection summed over all
frames over the union summed the same way, not a mean of per-frame IoUs.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import cv2
import numpy as np

from models.mapping import CROSSWALK, LANE, MapElements
from scenarios.geometry import BevGrid

MAP_CLASSES = ("lane", "crosswalk")
_FRACTION_BITS = 4
_JOIN_SIDES = 16


def fill_polygons(polygons: Sequence[np.ndarray] | np.ndarray, grid: BevGrid) -> np.ndarray:
    """Cells of ``grid`` touched by any of the metric ``(K, 2)`` polygons, as a bool mask; a
    ``(N, K, 2)`` array of polygons of one size converts in one go."""
    canvas = np.zeros(grid.shape, np.uint8)
    if len(polygons) == 0:
        return canvas.astype(bool)
    # cv2 puts pixel centres at integers, the grid at .5; then a fill each (one fill of many
    # polygons would leave where they overlap empty)
    if isinstance(polygons, np.ndarray):
        pieces = np.round((grid.to_pixels(polygons) - 0.5) * (1 << _FRACTION_BITS)).astype(np.int32)
    else:
        sizes = [len(p) for p in polygons]
        pixels = np.round((grid.to_pixels(np.concatenate(polygons)) - 0.5) * (1 << _FRACTION_BITS)).astype(np.int32)
        pieces = np.split(pixels, np.cumsum(sizes)[:-1])
    for polygon in pieces:
        cv2.fillPoly(canvas, [polygon], 1, lineType=cv2.LINE_8, shift=_FRACTION_BITS)
    return canvas.astype(bool)


def _widened(polylines: np.ndarray, half_width: float) -> tuple[np.ndarray, np.ndarray]:
    """Convex pieces covering every point within ``half_width`` of ``(L, P, 2)`` polylines, with
    flat ends: a rectangle ``(R, 4, 2)`` per segment and, at each vertex between two, a polygon
    ``(J, 16, 2)`` circumscribing the disc that fills the gap a bend opens (at most 2% wider
    than the disc). Repeated points have no direction and are left out."""
    step = np.diff(polylines, axis=1)
    length = np.linalg.norm(step, axis=2)
    kept = length > 1e-9
    normal = np.stack([-step[..., 1], step[..., 0]], axis=-1) * (half_width / np.where(kept, length, 1.0))[..., None]
    start, end = polylines[:, :-1], polylines[:, 1:]
    rectangles = np.stack([start + normal, end + normal, end - normal, start - normal], axis=2)[kept]
    # a join where a kept segment ends and another kept one follows
    later = np.flip(np.logical_or.accumulate(np.flip(kept, axis=1), axis=1), axis=1)
    joined = kept[:, :-1] & later[:, 1:]
    angles = np.arange(_JOIN_SIDES) * (2.0 * np.pi / _JOIN_SIDES)
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1) * (half_width / np.cos(np.pi / _JOIN_SIDES))
    joins = polylines[:, 1:-1][joined][:, None, :] + ring[None]
    return rectangles, joins


def widened_polyline(points: np.ndarray, half_width: float) -> list[np.ndarray]:
    """The pieces of :func:`_widened` for one ``(P, 2)`` polyline."""
    rectangles, joins = _widened(np.asarray(points, dtype=np.float64)[None], half_width)
    return [*rectangles, *joins]


def rasterize_elements(elements: MapElements, grid: BevGrid, lane_width_m: float = 1.0) -> dict[str, np.ndarray]:
    """``{"lane": mask, "crosswalk": mask}`` of ``elements`` (in the grid's frame), bool masks of ``grid.shape``."""
    if lane_width_m <= 0:
        raise ValueError(f"lane width must be positive, not {lane_width_m}")
    polylines = np.asarray(elements.polylines, dtype=np.float64)
    classes = np.asarray(elements.classes)
    rectangles, joins = _widened(polylines[classes == LANE].reshape(-1, polylines.shape[1], 2), lane_width_m / 2)
    lane = fill_polygons(rectangles, grid) | fill_polygons(joins, grid)
    return {"lane": lane, "crosswalk": fill_polygons(polylines[classes == CROSSWALK], grid)}


@dataclass
class SummedIou:
    """Intersection and union of bool masks, summed over frames."""

    intersection: int = 0
    union: int = 0

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        pred, gt = np.asarray(pred, dtype=bool), np.asarray(gt, dtype=bool)
        if pred.shape != gt.shape:
            raise ValueError(f"prediction mask {pred.shape} and ground truth mask {gt.shape} differ")
        self.intersection += int(np.count_nonzero(pred & gt))
        self.union += int(np.count_nonzero(pred | gt))

    @property
    def iou(self) -> float | None:
        """``None`` while the union is empty: nothing predicted nor there, so no overlap to measure."""
        return self.intersection / self.union if self.union else None


@dataclass
class MappingAccumulator:
    """Lane and crosswalk IoU over a sequence of masks from :func:`rasterize_elements`."""

    _iou: dict[str, SummedIou] = field(default_factory=lambda: {name: SummedIou() for name in MAP_CLASSES},
                                       init=False, repr=False)

    def add_frame(self, pred_masks: Mapping[str, np.ndarray], gt_masks: Mapping[str, np.ndarray]) -> None:
        for name, iou in self._iou.items():
            iou.add(pred_masks[name], gt_masks[name])

    def summary(self) -> dict:
        return {f"iou_{name}": iou.iou for name, iou in self._iou.items()}

"""Online-mapping IoU: lanes and crosswalks rasterised in a BEV grid, IoU summed over a sequence.

Prediction and ground truth go through the same :func:`rasterize_elements`, so that the raster
rule cancels out: a cell belongs to an element when the element's area touches it, the rule of
``cv2.fillPoly`` that :mod:`models.occupancy` also draws with (4 fractional bits). A lane is its
polyline widened to ``lane_width_m`` (every point within half the width of it, flat ends); a
crosswalk is the polygon its closed polyline outlines. IoU is the intersection summed over all
frames over the union summed the same way, not a mean of per-frame IoUs.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import cv2
import numpy as np

from models.mapping import CROSSWALK, LANE, MapElements
from scenarios.geometry import BevGrid

MAP_CLASSES = ("lane", "crosswalk")
_FRACTION_BITS = 4
_JOIN_SIDES = 16
# Fewer pieces are filled one by one: grouping them would cost more than the calls it saves.
_GROUPED_FROM = 64


def _to_fixed_point(xy: np.ndarray, grid: BevGrid) -> np.ndarray:
    """Metric ``(..., 2)`` points as cv2 draws them: pixel coordinates with 4 fractional bits,
    pixel centres at integers (the grid has them at .5)."""
    return np.round((grid.to_pixels(xy) - 0.5) * (1 << _FRACTION_BITS)).astype(np.int32)


def _to_pieces(polygons: Sequence[np.ndarray] | np.ndarray,
               grid: BevGrid) -> tuple[np.ndarray | list, np.ndarray, np.ndarray]:
    """The polygons in fixed point, an array as they come in one or a list, and their bounding
    boxes ``lo``, ``hi`` ``(N, 2)``."""
    if isinstance(polygons, np.ndarray):
        pixels = _to_fixed_point(polygons, grid)
        # vertex by vertex: numpy reduces a short middle axis many times slower
        corners = np.moveaxis(pixels, 1, 0)
        return pixels, functools.reduce(np.minimum, corners), functools.reduce(np.maximum, corners)
    pixels = _to_fixed_point(np.concatenate(polygons), grid)
    ends = np.cumsum([len(p) for p in polygons]).tolist()
    starts = [0, *ends[:-1]]
    return ([pixels[start:end] for start, end in zip(starts, ends)],
            np.minimum.reduceat(pixels, starts), np.maximum.reduceat(pixels, starts))


def _apart_groups(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """A group label for each polygon of bounding box ``lo``..``hi`` (rows of ``(N, 2)``) such that
    the boxes of one group are apart in x or in y, pair by pair.

    One cv2.fillPoly of many polygons fills between the 1st and 2nd, 3rd and 4th... edge a scan
    line meets, so where two overlap it leaves a hole. Where their boxes are apart in x the edges of
    one come all before those of the other, and apart in y they share no scan line, so such a group
    fills exactly what a fill each would. Boxes are binned in tiles larger than any box; the tiles
    of one parity in x and in y are a tile apart, so a group takes one polygon from each.
    """
    (x0, y0), (x1, y1) = lo.T, hi.T  # columns: numpy reduces the short axis of (N, 2) slowly
    tile_x, tile_y = x0 // ((x1 - x0).max() + 1), y0 // ((y1 - y0).max() + 1)
    order = np.lexsort((tile_y, tile_x))
    sorted_x, sorted_y = tile_x[order], tile_y[order]
    index = np.arange(len(lo))
    first_of_tile = np.maximum.accumulate(np.where(np.concatenate(
        [[True], (sorted_x[1:] != sorted_x[:-1]) | (sorted_y[1:] != sorted_y[:-1])]), index, 0))
    rank = np.empty(len(lo), np.int64)
    rank[order] = index - first_of_tile
    return 4 * rank + 2 * (tile_x % 2) + tile_y % 2


def _fill(canvas: np.ndarray, pieces: np.ndarray | list, lo: np.ndarray, hi: np.ndarray) -> None:
    """Set the cells of ``canvas`` that the fixed-point ``pieces`` (an ``(N, K, 2)`` array or a
    list) of boxes ``lo``, ``hi`` touch."""
    if len(pieces) < _GROUPED_FROM:
        groups = [[piece] for piece in pieces]
    else:
        group = _apart_groups(lo, hi)
        order = np.argsort(group, kind="stable")
        ordered = list(pieces[order]) if isinstance(pieces, np.ndarray) else [pieces[i] for i in order.tolist()]
        bounds = [0, *(np.flatnonzero(np.diff(group[order])) + 1).tolist(), len(order)]
        groups = [ordered[start:end] for start, end in zip(bounds[:-1], bounds[1:])]
    for group in groups:
        cv2.fillPoly(canvas, group, 1, cv2.LINE_8, _FRACTION_BITS)


def _may_add(canvas: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Whether a piece of fixed-point box ``lo``..``hi`` may touch a cell of ``canvas`` not set yet:
    it touches only cells between its vertices rounded to the nearest cell."""
    half, size = 1 << (_FRACTION_BITS - 1), np.array(canvas.shape[::-1])
    c0, r0 = np.clip((lo + half) >> _FRACTION_BITS, 0, size).T
    c1, r1 = np.clip(((hi + half) >> _FRACTION_BITS) + 1, 0, size).T
    table = cv2.integral(canvas)  # table[r, c]: the set cells of canvas[:r, :c]
    return table[r1, c1] - table[r0, c1] - table[r1, c0] + table[r0, c0] < (c1 - c0) * (r1 - r0)


def fill_polygons(polygons: Sequence[np.ndarray] | np.ndarray, grid: BevGrid) -> np.ndarray:
    """Cells of ``grid`` touched by any of the metric ``(K, 2)`` polygons, as a bool mask; a
    ``(N, K, 2)`` array of polygons of one size converts in one go."""
    canvas = np.zeros(grid.shape, np.uint8)
    if len(polygons):
        _fill(canvas, *_to_pieces(polygons, grid))
    return canvas.astype(bool)


def _join_ring(half_width: float) -> np.ndarray:
    """The ``(16, 2)`` offsets of a join's vertices: a polygon circumscribing the disc of radius
    ``half_width`` (at most 2% wider than the disc)."""
    angles = np.arange(_JOIN_SIDES) * (2.0 * np.pi / _JOIN_SIDES)
    return np.stack([np.cos(angles), np.sin(angles)], axis=1) * (half_width / np.cos(np.pi / _JOIN_SIDES))


def _widened(polylines: np.ndarray, half_width: float) -> tuple[np.ndarray, np.ndarray]:
    """Convex pieces covering every point within ``half_width`` of ``(L, P, 2)`` polylines, with
    flat ends: a rectangle ``(R, 4, 2)`` per segment, and the vertices ``(J, 2)`` between two,
    where a join (:func:`_join_ring` about the vertex) fills the gap a bend opens. Repeated points
    have no direction and are left out."""
    step = np.diff(polylines, axis=1)
    length = np.linalg.norm(step, axis=2)
    kept = length > 1e-9
    normal = np.stack([-step[..., 1], step[..., 0]], axis=-1) * (half_width / np.where(kept, length, 1.0))[..., None]
    normal = normal[kept]
    start, end = polylines[:, :-1][kept], polylines[:, 1:][kept]
    rectangles = np.stack([start + normal, end + normal, end - normal, start - normal], axis=1)
    # a join where a kept segment ends and another kept one follows
    later = np.flip(np.logical_or.accumulate(np.flip(kept, axis=1), axis=1), axis=1)
    return rectangles, polylines[:, 1:-1][kept[:, :-1] & later[:, 1:]]


def rasterize_elements(elements: MapElements, grid: BevGrid, lane_width_m: float = 1.0) -> dict[str, np.ndarray]:
    """``{"lane": mask, "crosswalk": mask}`` of ``elements`` (in the grid's frame), bool masks of ``grid.shape``."""
    if lane_width_m <= 0:
        raise ValueError(f"lane width must be positive, not {lane_width_m}")
    polylines = np.asarray(elements.polylines, dtype=np.float64)
    classes = np.asarray(elements.classes)
    rectangles, vertices = _widened(polylines[classes == LANE].reshape(-1, polylines.shape[1], 2), lane_width_m / 2)
    lane = np.zeros(grid.shape, np.uint8)
    _fill(lane, *_to_pieces(rectangles, grid))
    # Most joins lie within the rectangles; only those at a bend add cells. A join's box comes from
    # the ring's extremes, as from its vertices, since each step to fixed point keeps the order.
    ring = _join_ring(lane_width_m / 2)
    lo, hi = _to_fixed_point(vertices + ring.min(axis=0), grid), _to_fixed_point(vertices + ring.max(axis=0), grid)
    adds = _may_add(lane, lo, hi)
    _fill(lane, _to_fixed_point(vertices[adds][:, None] + ring, grid), lo[adds], hi[adds])
    return {"lane": lane.astype(bool), "crosswalk": fill_polygons(polylines[classes == CROSSWALK], grid)}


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

"""The learned occupancy head: a side's probability map P0 and its flow P1 (per second), so that
P(t) = clip(P0 + t P1, 0, 1) over the next 2 s travels as two maps instead of T.

Input is the side's tracked detections (and, for a stack whose detector has an occupancy head,
its P0: ``LearnedOccupancy.takes_p0``). Every cell near a detection, or on the path its box
sweeps over the horizon at its tracked velocity, gets a feature vector describing two boxes:
the highest-scored box whose (widened) footprint covers the cell now, and the highest-scored box
whose widened sweep covers it. A box is described by the cell's signed distance to its footprint
moved to each of ``FEATURE_TIMES_S``, its score, speed and class. Two small per-cell MLPs turn
that into P0 (a perception head, supervised by the side's labels; absent where the detector has
its own) and P1 (the OccFlowNet, self-supervised on the side's later P0). Cells no detection
reaches stay exactly 0 in P1, and in P0 where it is made here: nothing is known there, and the
maps stay sparse for the wire's compression (a detector's P0 is floored for the same reason).

Why per cell rather than a convolution over the grid: what a cell needs to know (how far it lies
from a box now and after the box moved for up to 2 s, i.e. up to 30 m) would take a receptive
field far too large for a few milliseconds on 200 x 200; the geometry is computed exactly
instead, on the few thousand cells near detections. Cells only a sweep reaches, most of them
where agents move, are computed at 1 m (every other row and column) and interpolated between.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from scenarios.classes import CLASSES
from scenarios.geometry import INFRA_GRID, VEHICLE_GRID, BevGrid, box_corners_bev

from ..detections import Detections
from . import weights
from .nets import NUMPY, Params, mlp

GROUP = "occupancy"
SIDE_GRIDS = {"vehicle": VEHICLE_GRID, "infra": INFRA_GRID}
HORIZON_S = 2.0
FEATURE_TIMES_S = (0.0, 0.5, 1.0, 1.5, 2.0)
MARGIN_M = 0.75           # cells this close to a footprint (or its sweep) get features
SIGNED_DISTANCE_CLIP_M = 3.0
SPEED_SCALE = 10.0        # m/s
RANGE_SCALE = 100.0       # m
MAX_FLOW = 4.0            # |P1| per second: from empty to occupied in a quarter second at most
BOX_FEATURES = len(FEATURE_TIMES_S) + 2 + len(CLASSES)
CELL_FEATURES = 2 * (BOX_FEATURES + 1) + 1
HIDDEN = 16


@dataclass(frozen=True)
class CellFeatures:
    """The cells a side's detections reach, as flat indices (row * cols + col) into the grid: those
    the heads run on, with their features, and those interpolated between the coarse ones."""

    cells: np.ndarray       # (M,) int64
    values: np.ndarray      # (M, CELL_FEATURES) float32
    coarse: np.ndarray      # (M,) bool: a sample at 1 m of cells only a sweep reaches
    between: np.ndarray     # (B,) int64 the other cells only a sweep reaches


def _widened(boxes: np.ndarray) -> np.ndarray:
    out = boxes.copy()
    out[:, 3:5] += 2 * MARGIN_M
    return out


def _index_map(polygons: list[np.ndarray], order: np.ndarray, grid: BevGrid) -> np.ndarray:
    """Per cell, the index of the last pixel polygon in ``order`` covering it (-1 for none)."""
    canvas = np.full(grid.shape, -1.0, np.float32)
    for i in order:
        cv2.fillConvexPoly(canvas, polygons[i], float(i), lineType=cv2.LINE_8, shift=4)
    return canvas.reshape(-1).astype(np.int64)


def _pixels(grid: BevGrid, xy: np.ndarray) -> np.ndarray:
    """cv2 fixed-point pixels (centres at integers, 4 fractional bits) of metric points."""
    return np.round((grid.to_pixels(xy) - 0.5) * 16).astype(np.int32)


def _box_features(dets: Detections, index: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(M, BOX_FEATURES + 1) for cells at ``xy`` against box ``index`` (-1: absent, all zero)."""
    out = np.zeros((len(index), BOX_FEATURES + 1), np.float32)
    present = np.flatnonzero(index >= 0)
    if len(present) == 0:
        return out
    boxes, velocity = dets.boxes.astype(np.float32), dets.velocities.astype(np.float32)
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    # per box: centre, axes, the velocity in its own axes (in which the cell moves by -velocity t),
    # half sizes; then what a cell reads of it as it is
    geometry = np.column_stack([boxes[:, :2], c, s, velocity[:, 0] * c + velocity[:, 1] * s,
                                -velocity[:, 0] * s + velocity[:, 1] * c, boxes[:, 3:5] / 2])
    n_t = len(FEATURE_TIMES_S)
    attributes = np.zeros((len(dets), BOX_FEATURES + 1 - n_t), np.float32)
    attributes[:, 0] = dets.scores
    attributes[:, 1] = np.hypot(velocity[:, 0], velocity[:, 1]) / SPEED_SCALE
    attributes[np.arange(len(dets)), 2 + dets.classes] = 1.0
    attributes[:, -1] = 1.0
    i = index[present]
    g = geometry[i]
    d = xy[present] - g[:, :2]
    times = np.asarray(FEATURE_TIMES_S, np.float32)
    along = np.abs((d[:, 0] * g[:, 2] + d[:, 1] * g[:, 3])[:, None] - g[:, 4:5] * times) - g[:, 6:7]
    across = np.abs((-d[:, 0] * g[:, 3] + d[:, 1] * g[:, 2])[:, None] - g[:, 5:6] * times) - g[:, 7:8]
    signed = np.hypot(np.maximum(along, 0), np.maximum(across, 0)) + np.minimum(np.maximum(along, across), 0)
    out[present, :n_t] = np.clip(signed, -SIGNED_DISTANCE_CLIP_M, SIGNED_DISTANCE_CLIP_M) / SIGNED_DISTANCE_CLIP_M
    out[present, n_t:] = attributes[i]
    return out


@functools.lru_cache(maxsize=4)
def _cell_centres(grid: BevGrid) -> np.ndarray:
    return grid.cell_centres().reshape(-1, 2).astype(np.float32)


@functools.lru_cache(maxsize=4)
def _coarse_lattice(grid: BevGrid) -> np.ndarray:
    """Flat mask of the cells at even rows and columns: one per 2 x 2 block."""
    rows, cols = grid.shape
    mask = np.zeros((rows, cols), bool)
    mask[::2, ::2] = True
    return mask.reshape(-1)


def cell_features(dets: Detections, grid: BevGrid) -> CellFeatures:
    """The features of every cell within ``MARGIN_M`` of a detection now or along its sweep."""
    if len(dets) == 0:
        none = np.zeros(0, np.int64)
        return CellFeatures(none, np.zeros((0, CELL_FEATURES), np.float32), np.zeros(0, bool), none)
    order = np.argsort(dets.scores, kind="stable")  # highest score drawn last, so it wins a cell
    now = _pixels(grid, box_corners_bev(_widened(dets.boxes)))
    later = _pixels(grid, box_corners_bev(_widened(dets.moved(HORIZON_S).boxes)))
    sweeps = [cv2.convexHull(points)[:, 0, :] for points in np.concatenate([now, later], axis=1)]
    current, swept = _index_map(list(now), order, grid), _index_map(sweeps, order, grid)
    # cells only a sweep reaches (most of them, for moving agents) run at 1 m, on every other row
    # and column, and the rest are interpolated: where a box will be in a second is not known to 0.5 m
    swept_only = (swept >= 0) & (current < 0)
    lattice = _coarse_lattice(grid)
    cells = np.flatnonzero((current >= 0) | (swept_only & lattice))
    between = np.flatnonzero(swept_only & ~lattice)
    xy = _cell_centres(grid)[cells]
    current, swept = current[cells], swept[cells]
    of_swept = _box_features(dets, swept, xy)
    # most cells see the same box in both slots: compute the others only
    of_current = np.where((current == swept)[:, None], of_swept,
                          _box_features(dets, np.where(current == swept, -1, current), xy))
    values = np.concatenate([of_current, of_swept, np.hypot(xy[:, :1], xy[:, 1:]) / RANGE_SCALE], axis=1)
    return CellFeatures(cells, values, swept_only[cells], between)


# bilinear weights from the 1 m samples to the cells between them
_BETWEEN_KERNEL = np.outer([0.5, 1.0, 0.5], [0.5, 1.0, 0.5]).astype(np.float32)


def _interpolated(maps: np.ndarray, features: CellFeatures, grid: BevGrid) -> np.ndarray:
    """(len(maps), B) values at ``features.between``: the mean of the 1 m samples around each, weighted
    bilinearly, over those that were computed."""
    sampled = np.zeros(maps.shape[1], np.float32)
    sampled[features.cells[features.coarse]] = 1.0
    weight = cv2.filter2D(sampled.reshape(grid.shape), -1, _BETWEEN_KERNEL, borderType=cv2.BORDER_CONSTANT)
    total = [cv2.filter2D((m * sampled).reshape(grid.shape), -1, _BETWEEN_KERNEL, borderType=cv2.BORDER_CONSTANT)
             for m in maps]
    w = weight.reshape(-1)[features.between]
    return np.stack([t.reshape(-1)[features.between] for t in total]) / np.maximum(w, 1e-6)


HEADS = tuple(SIDE_GRIDS)
NET_LAYERS = 3


# the forward passes (``nets``) of a side's head: ``p.p0_net`` and ``p.flow_net``
def p0_logit(ops, p, x):
    return mlp(ops, p.p0_net, x, NET_LAYERS, ops.relu)[:, 0]


def flow(ops, p, x, p0):
    # the flow reads P0 but never trains it: P0 answers to the labels alone
    inputs = ops.cat([x, ops.stop_gradient(p0)[:, None]])
    return MAX_FLOW * ops.tanh(mlp(ops, p.flow_net, inputs, NET_LAYERS, ops.relu)[:, 0])


def occupancy(ops, p, x):
    """Per-cell P0 (a probability) and P1 (per second) from ``CELL_FEATURES`` features."""
    p0 = ops.sigmoid(p0_logit(ops, p, x))
    return p0, flow(ops, p, x, p0)


def _probes(heads: dict[str, Params]) -> list[weights.Probe]:
    x = np.zeros((1, CELL_FEATURES), np.float32)

    def forward(p: Params) -> np.ndarray:
        if _takes_p0(p):
            return flow(NUMPY, p, x, np.zeros(1, np.float32))[:, None]
        return np.stack(occupancy(NUMPY, p, x), axis=1)
    return [(side, lambda p=p: forward(p), 1 if _takes_p0(p) else 2) for side, p in heads.items()]


def _takes_p0(head: Params) -> bool:
    return not hasattr(head, "p0_net")


def side_of(grid: BevGrid) -> str:
    for side, side_grid in SIDE_GRIDS.items():
        if grid == side_grid:
            return side
    raise ValueError(f"no occupancy head for grid {grid}: heads exist for {sorted(SIDE_GRIDS)}")


class LearnedOccupancy:
    """The heads of both sides; ``occupancy_maps`` picks the one of the grid it is given. A stack
    whose detector has an occupancy head of its own (``lidar``: P0 from the BEV features,
    ``models.lidar.occupancy``) ships the flow nets alone, and ``takes_p0``: its maps are given P0."""

    def __init__(self, heads: dict[str, Params]):
        self.heads = heads
        kinds = {_takes_p0(head) for head in heads.values()}
        if len(kinds) != 1:
            raise ValueError("occupancy heads of both kinds: each side's must have a P0 net, or none")
        self.takes_p0 = kinds.pop()

    @classmethod
    def load(cls, directory: Path | None = None, backend: object | None = None) -> "LearnedOccupancy":
        """The shipped (or ``directory``'s) heads; with ``backend``, the perception whose detections
        they will read, heads that take P0 are refused unless it has an occupancy head."""
        path = weights.weights_path(GROUP, directory)
        params, _ = weights.read_params(GROUP, list(HEADS), _probes, directory)
        try:
            model = cls(params)
        except ValueError as e:
            raise weights.WeightsError(path, str(e)) from None
        if backend is not None and model.takes_p0 and not hasattr(backend, "p0"):
            raise weights.WeightsError(path, f"these occupancy heads take P0 from a detector's occupancy head, which "
                                             f"the {type(backend).__name__} backend has not")
        return model

    def _check_p0(self, p0: np.ndarray | None) -> None:
        if self.takes_p0 != (p0 is not None):
            raise ValueError("these occupancy heads take P0 from the detector's occupancy head" if self.takes_p0
                             else "these occupancy heads make P0 themselves: give none")

    def maps_from_features(self, features: CellFeatures, grid: BevGrid,
                           p0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        self._check_p0(p0)
        maps = np.zeros((2, grid.shape[0] * grid.shape[1]), np.float32)
        if p0 is not None:
            maps[0] = p0.reshape(-1)
        if len(features.cells):
            head = self.heads[side_of(grid)]
            if p0 is None:
                maps[:, features.cells] = np.stack(occupancy(NUMPY, head, features.values))
            else:
                maps[1, features.cells] = flow(NUMPY, head, features.values, maps[0, features.cells])
            made = slice(0, 2) if p0 is None else slice(1, 2)   # a given P0 is known at every cell
            maps[made, features.between] = _interpolated(maps[made], features, grid)
        return maps[0].reshape(grid.shape), maps[1].reshape(grid.shape)

    def occupancy_maps(self, dets: Detections, grid: BevGrid,
                       p0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """P0 (probability) and P1 (per second), float32 (H, W), in the side's grid. P0 is ``p0``
        where these heads take it (``takes_p0``), else made from the detections; P1 is 0 where no
        detection reaches."""
        return self.maps_from_features(cell_features(dets, grid), grid, p0)

    def occupancy_now(self, dets: Detections, grid: BevGrid, p0: np.ndarray | None = None) -> np.ndarray:
        """P0 alone, as ``occupancy_maps`` gives it, without the flow (what the vehicle keeps of its own
        maps): a copy of ``p0`` where these heads take it, else made at the detections' cells."""
        self._check_p0(p0)
        if p0 is not None:
            return p0.astype(np.float32).reshape(grid.shape)   # astype copies: the caller's stays its own
        features = cell_features(dets, grid)
        out = np.zeros((1, grid.shape[0] * grid.shape[1]), np.float32)
        if len(features.cells):
            out[0, features.cells] = NUMPY.sigmoid(p0_logit(NUMPY, self.heads[side_of(grid)], features.values))
            out[:, features.between] = _interpolated(out, features, grid)
        return out[0].reshape(grid.shape)

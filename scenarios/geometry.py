"""Rigid transforms, the box convention and BEV grids: one place for each.

Transforms are 4x4 float64 matrices named ``T_<from>_<to>`` and applied as
``p_to = T @ p_from``. A box is ``(x, y, z, l, w, h, yaw)``: geometric centre,
metres, yaw in radians about +z of its frame, ``l`` along the heading.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return T


def yaw_transform(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """A transform that rotates by ``yaw`` about +z and then translates."""
    c, s = np.cos(yaw), np.sin(yaw)
    return make_transform([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], [x, y, z])


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, exact for orthonormal rotations."""
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``T`` to an ``(N, 3)`` (or ``(N, 2)``, taken at z = 0) array."""
    points = np.asarray(points, dtype=np.float64)
    if points.shape[-1] == 2:
        out = points @ T[:2, :2].T + T[:2, 3]
        return out
    return points @ T[:3, :3].T + T[:3, 3]


def yaw_of(T: np.ndarray) -> float:
    """Heading of the frame's +x axis after ``T``, projected on the ground plane."""
    return float(np.arctan2(T[1, 0], T[0, 0]))


def wrap_angle(a):
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def transform_boxes(T: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Move ``(N, 7)`` boxes by ``T``: centres through the full transform, yaw by its heading."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    out = boxes.copy()
    out[:, :3] = transform_points(T, boxes[:, :3])
    out[:, 6] = wrap_angle(boxes[:, 6] + yaw_of(T))
    return out


def box_corners_bev(boxes: np.ndarray) -> np.ndarray:
    """Footprint corners ``(N, 4, 2)`` counter-clockwise from front-left."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    hl, hw = boxes[:, 3] / 2.0, boxes[:, 4] / 2.0
    local = np.stack([np.stack([hl, hw], -1), np.stack([-hl, hw], -1),
                      np.stack([-hl, -hw], -1), np.stack([hl, -hw], -1)], axis=1)
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], axis=1)  # (N, 2, 2)
    return np.einsum("nij,nkj->nki", rot, local) + boxes[:, None, :2]


def box_corners_3d(boxes: np.ndarray) -> np.ndarray:
    """Eight corners ``(N, 8, 3)``: the footprint at the bottom, then at the top."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    bev = box_corners_bev(boxes)
    z0 = (boxes[:, 2] - boxes[:, 5] / 2.0)[:, None, None]
    z1 = (boxes[:, 2] + boxes[:, 5] / 2.0)[:, None, None]
    bottom = np.concatenate([bev, np.broadcast_to(z0, bev.shape[:2] + (1,))], -1)
    top = np.concatenate([bev, np.broadcast_to(z1, bev.shape[:2] + (1,))], -1)
    return np.concatenate([bottom, top], axis=1)


def inside_box(box, points: np.ndarray) -> np.ndarray:
    """Which of ``points`` ``(M, >=3)`` lie inside ``box`` (x y z l w h yaw), faces included."""
    x, y, z, length, width, height, yaw = np.asarray(box, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = points[:, 0] - x, points[:, 1] - y
    return ((np.abs(dx * c + dy * s) <= length / 2) & (np.abs(-dx * s + dy * c) <= width / 2)
            & (np.abs(points[:, 2] - z) <= height / 2))


@dataclass(frozen=True)
class BevGrid:
    """A bird's-eye-view raster of a frame: index ``[row=y, col=x]``, row 0 at ``y_min``."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    cell: float = 0.5

    def __post_init__(self):
        if not (self.x_max > self.x_min and self.y_max > self.y_min and self.cell > 0):
            raise ValueError(f"degenerate BEV grid {self}")

    @property
    def shape(self) -> tuple[int, int]:
        return (int(round((self.y_max - self.y_min) / self.cell)),
                int(round((self.x_max - self.x_min) / self.cell)))

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Continuous pixel coordinates ``(col, row)`` of metric ``(x, y)``; cell centres at .5."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([(xy[..., 0] - self.x_min) / self.cell,
                         (xy[..., 1] - self.y_min) / self.cell], axis=-1)

    def cell_centres(self) -> np.ndarray:
        """Metric ``(x, y)`` of every cell centre, shape ``(rows, cols, 2)``; read-only, made once
        per grid (several stages of every frame read it)."""
        return _cell_centres(self)


@functools.lru_cache(maxsize=8)
def _cell_centres(grid: BevGrid) -> np.ndarray:
    rows, cols = grid.shape
    xs = grid.x_min + (np.arange(cols) + 0.5) * grid.cell
    ys = grid.y_min + (np.arange(rows) + 0.5) * grid.cell
    gx, gy = np.meshgrid(xs, ys)
    centres = np.stack([gx, gy], axis=-1)
    centres.setflags(write=False)
    return centres


VEHICLE_GRID = BevGrid(-50.0, 50.0, -50.0, 50.0)
INFRA_GRID = BevGrid(0.0, 100.0, -50.0, 50.0)


class PoseHistory:
    """A sensor's recent poses in the world by time (microseconds), frames in time order, the
    last ``keep_us`` of them: where the sensor was when another's data was captured."""

    def __init__(self, keep_us: int):
        self.keep_us = keep_us
        self.times: list[int] = []
        self.poses: list[np.ndarray] = []

    def add(self, t_us: int, T_world: np.ndarray) -> None:
        self.times.append(int(t_us))
        self.poses.append(np.asarray(T_world, np.float64))
        while self.times[-1] - self.times[0] > self.keep_us:
            del self.times[0], self.poses[0]

    def at(self, t_us: int) -> np.ndarray | None:
        """The pose at ``t_us``: its translation interpolated between the two frames around it, its
        rotation the nearer one's (10 Hz frames turn a car by at most a degree or two); the
        oldest or newest held outside them; None with none held."""
        if not self.times:
            return None
        k = int(np.searchsorted(self.times, t_us))
        if k == 0 or k == len(self.times):
            return self.poses[min(k, len(self.times) - 1)].copy()
        (t0, t1), (T0, T1) = self.times[k - 1:k + 1], self.poses[k - 1:k + 1]
        w = (t_us - t0) / (t1 - t0)
        out = (T0 if w < 0.5 else T1).copy()
        out[:3, 3] = (1 - w) * T0[:3, 3] + w * T1[:3, 3]
        return out

    def seen_from(self, t_us: int, T_world_now: np.ndarray) -> np.ndarray | None:
        """The pose at ``t_us`` (``at``) in the frame whose world pose is ``T_world_now``: where
        the sensor was then, seen from where it is now; None with none held."""
        then = self.at(t_us)
        return None if then is None else invert(T_world_now) @ then

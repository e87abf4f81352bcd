"""Emulated online mapping: the HD map's lanes and crosswalks that lie within a sensor's reach,
as fixed-length polylines in its frame, with a little seeded noise. A learned mapping head
replaces it behind ``perceive``."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scenarios.geometry import BevGrid, invert, transform_points
from scenarios.maps import HDMap

LANE, CROSSWALK = 0, 1
POLYLINE_POINTS = 20
MAPPING_REACH_M = 30.0  # the vehicle's own online mapping sees this far


def resample(points: np.ndarray, n: int = POLYLINE_POINTS) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=1)


@dataclass(frozen=True)
class MapElements:
    """Polylines ``(M, P, 2)`` in a sensor frame and their classes (LANE or CROSSWALK); ``ids``
    (M,), where the mapping head tracks elements, the same for an element in every frame."""

    polylines: np.ndarray
    classes: np.ndarray
    ids: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.polylines)


@dataclass
class MapPerception:
    hd_map: HDMap
    grid: BevGrid
    seed: int
    noise_m: float = 0.1
    reach_m: float = float("inf")   # a camera's mapping head sees only so far
    rng: np.random.Generator = field(init=False, repr=False)
    _points: np.ndarray = field(init=False, repr=False)   # (S, 80, 2) every element densely, world frame
    _classes: list = field(init=False, repr=False)
    _last: tuple | None = field(init=False, repr=False, default=None)   # (pose bytes, _pieces of it)

    def __post_init__(self):
        self.rng = np.random.default_rng(self.seed)
        # the map is static: its elements, densely resampled in the world once
        lanes = [(l.centerline if l.centerline is not None
                  else 0.5 * (resample(l.left_boundary) + resample(l.right_boundary)), LANE)
                 for l in self.hd_map.lanes.values()]
        crosswalks = [(np.concatenate([a.polygon, a.polygon[:1]]), CROSSWALK) for a in self.hd_map.crosswalks.values()]
        sources = [(resample(points, 4 * POLYLINE_POINTS), cls) for points, cls in lanes + crosswalks]
        self._points = np.array([points for points, _ in sources]).reshape(-1, 4 * POLYLINE_POINTS, 2)
        self._classes = [cls for _, cls in sources]

    def perceive(self, T_sensor_world: np.ndarray) -> MapElements:
        pieces, classes, seen = self._pieces(T_sensor_world)
        # one draw for all the elements gives what one draw per element, in their order, gives
        noisy = pieces + self.rng.normal(0.0, self.noise_m, pieces.shape)
        return MapElements(noisy.astype(np.float32), classes, seen)   # an element is its place in the map

    def _pieces(self, T_sensor_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The elements in reach as ``(M, POLYLINE_POINTS, 2)`` polylines in the sensor frame before
        the noise, their classes and places in the map; kept for the last pose, which a fixed
        sensor (a roadside unit's) has at every frame."""
        pose = np.asarray(T_sensor_world, np.float64).tobytes()
        if self._last is not None and self._last[0] == pose:
            return self._last[1]
        local = transform_points(invert(T_sensor_world), self._points.reshape(-1, 2)).reshape(self._points.shape)
        g = self.grid
        inside = (local[..., 0] >= g.x_min) & (local[..., 0] <= g.x_max) & (local[..., 1] >= g.y_min) & \
            (local[..., 1] <= g.y_max) & (np.hypot(local[..., 0], local[..., 1]) <= self.reach_m)
        lines, classes = [], []
        seen = np.flatnonzero(inside.sum(axis=1) >= 2)
        for i in seen:
            first, last = np.flatnonzero(inside[i])[[0, -1]]
            cls = self._classes[i]
            lines.append(resample(local[i, first:last + 1]) if cls == LANE else resample(local[i]))  # a crosswalk whole
            classes.append(cls)
        pieces = (np.array(lines).reshape(-1, POLYLINE_POINTS, 2), np.array(classes, np.uint8), seen.astype(np.int32))
        self._last = (pose, pieces)
        return pieces

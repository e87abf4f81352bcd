"""What a side's labels hold: the objects its LiDAR got points on.

The data set is annotated from the point clouds, so a side labels an object if and only if its
scan put at least ``MIN_POINTS`` returns inside the object's box, within the range its annotators
label that class to. ``occluded_state`` comes from the share of the object's silhouette (the rays
its surface covers, were it alone) on which it was the nearest surface; ``truncated_state`` from
its angular window leaving the field of view.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .lidar import Scan

# Five returns: fewer are a stray handful that neither an annotator nor a detector tells from
# clutter (a distant pedestrian's head, an edge through a gap); five already show an extent.
MIN_POINTS = 5


@dataclass(frozen=True)
class SensorSpec:
    height: float                          # above the ground, metres
    fov: float                             # horizontal field of view, radians
    ranges: dict[str, float] = field(default_factory=dict)  # class -> annotated range, metres
    default_range: float = 80.0

    def range_of(self, category: str | None) -> float:
        return self.ranges.get(category, self.default_range)


@dataclass(frozen=True)
class Visibility:
    visible: np.ndarray     # (N,) bool: labelled
    fraction: np.ndarray    # (N,) share of the silhouette hit, in [0, 1]
    truncated: np.ndarray   # (N,) bool: partly outside the field of view

    @property
    def occluded_state(self) -> np.ndarray:
        """The data set's 0 (not), 1 (partly) or 2 (mostly occluded)."""
        return np.where(self.fraction >= 0.8, 0, np.where(self.fraction >= 0.5, 1, 2))


def visibility(scan: Scan, spec: SensorSpec, boxes: np.ndarray, categories: list[str | None]) -> Visibility:
    """The labels' view of the first ``len(boxes)`` boxes of ``scan`` (the agents; structures follow
    them in the scan), ``boxes`` ``(N, 7)`` in the sensor frame."""
    n = len(boxes)
    distance = np.hypot(boxes[:, 0], boxes[:, 1]) if n else np.zeros(0)
    in_range = np.array([d <= spec.range_of(c) for d, c in zip(distance, categories)], bool)
    visible = in_range & (scan.in_box[:n] >= MIN_POINTS)
    return Visibility(visible, scan.hit_share[:n], scan.truncated[:n])

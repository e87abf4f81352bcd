"""What a sensor sees: range per class, a finite field of view, and 2.5-D occlusion.

Rays are cast in the ground plane across each target's angular extent. Along
a ray, every nearer object casts a shadow whose height at the target's
distance follows from the sensor height and the occluder's top; the target
is seen on that ray above the shadow. Its visibility is the mean visible
height fraction over its rays, so a pole-mounted sensor looks over cars but
not over buses, and a roof LiDAR sees the roof of a car behind a car.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

VISIBLE_FRACTION = 0.2
RAYS = 7


@dataclass(frozen=True)
class SensorSpec:
    height: float                          # above the ground, metres
    fov: float                             # horizontal field of view, radians
    ranges: dict[str, float] = field(default_factory=dict)  # class -> range, metres
    default_range: float = 80.0

    def range_of(self, category: str | None) -> float:
        return self.ranges.get(category, self.default_range)


@dataclass(frozen=True)
class Visibility:
    visible: np.ndarray     # (N,) bool
    fraction: np.ndarray    # (N,) visible height fraction in [0, 1]
    truncated: np.ndarray   # (N,) bool: partly outside the field of view

    @property
    def occluded_state(self) -> np.ndarray:
        """The data set's 0 (not), 1 (partly) or 2 (mostly occluded)."""
        return np.where(self.fraction >= 0.8, 0, np.where(self.fraction >= 0.5, 1, 2))


def _ray_box_entry(origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Distance along each ray ``(R, 2)`` to where it enters each ground box ``(B, 5: x y l w yaw)``;
    inf where it misses. Returns ``(R, B)``."""
    c, s = np.cos(boxes[:, 4]), np.sin(boxes[:, 4])
    o = origin[None, :] - boxes[:, :2]                                   # (B, 2)
    o_local = np.stack([o[:, 0] * c + o[:, 1] * s, -o[:, 0] * s + o[:, 1] * c], -1)
    d_local = np.stack([dirs[:, None, 0] * c + dirs[:, None, 1] * s,
                        -dirs[:, None, 0] * s + dirs[:, None, 1] * c], -1)  # (R, B, 2)
    half = np.stack([boxes[:, 2], boxes[:, 3]], -1) / 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d_local) < 1e-12, 1e-12, d_local)
        t1 = (-half - o_local) * inv
        t2 = (half - o_local) * inv
    t_near = np.minimum(t1, t2).max(-1)
    t_far = np.maximum(t1, t2).min(-1)
    entry = np.maximum(t_near, 0.0)
    return np.where(t_far >= entry, entry, np.inf)


def visibility(sensor_xy: np.ndarray, sensor_yaw: float, spec: SensorSpec, boxes: np.ndarray,
               categories: list[str | None], exclude: int | None = None) -> Visibility:
    """Visibility of ground boxes ``(N, 6: x y l w h yaw)`` (heights from the ground) to a sensor.

    ``exclude`` is the index of the box carrying the sensor, which neither is seen nor occludes.
    """
    n = len(boxes)
    visible, fraction, truncated = np.zeros(n, bool), np.zeros(n), np.zeros(n, bool)
    if n == 0:
        return Visibility(visible, fraction, truncated)
    ground = boxes[:, [0, 1, 2, 3, 5]]
    heights = boxes[:, 4]
    # angular extent of each target from its footprint corners, relative to the sensor heading
    c, s = np.cos(boxes[:, 5]), np.sin(boxes[:, 5])
    corners_local = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) * 0.5
    cx = (boxes[:, None, 0] + corners_local[None, :, 0] * boxes[:, None, 2] * c[:, None]
          - corners_local[None, :, 1] * boxes[:, None, 3] * s[:, None])
    cy = (boxes[:, None, 1] + corners_local[None, :, 0] * boxes[:, None, 2] * s[:, None]
          + corners_local[None, :, 1] * boxes[:, None, 3] * c[:, None])
    centre_angle = np.arctan2(boxes[:, 1] - sensor_xy[1], boxes[:, 0] - sensor_xy[0])
    corner_angle = np.arctan2(cy - sensor_xy[1], cx - sensor_xy[0])
    rel = (corner_angle - centre_angle[:, None] + np.pi) % (2 * np.pi) - np.pi
    lo, hi = centre_angle + rel.min(1), centre_angle + rel.max(1)
    distance = np.hypot(boxes[:, 0] - sensor_xy[0], boxes[:, 1] - sensor_xy[1])
    half_fov = spec.fov / 2.0
    for i in range(n):
        if i == exclude or distance[i] > spec.range_of(categories[i]):
            continue
        angles = lo[i] + (hi[i] - lo[i]) * np.linspace(0.05, 0.95, RAYS)  # inside the silhouette
        offset = (angles - sensor_yaw + np.pi) % (2 * np.pi) - np.pi
        in_fov = np.abs(offset) <= half_fov
        if not in_fov.any():
            continue
        truncated[i] = not in_fov.all()
        dirs = np.stack([np.cos(angles[in_fov]), np.sin(angles[in_fov])], -1)
        entry = _ray_box_entry(sensor_xy, dirs, ground)                   # (R, N)
        d_target = np.where(np.isfinite(entry[:, i]), entry[:, i], distance[i])
        others = np.ones(n, bool)
        others[i] = False
        if exclude is not None:
            others[exclude] = False
        d_occ = entry[:, others]
        h_occ = heights[others][None, :]
        in_front = np.isfinite(d_occ) & (d_occ < d_target[:, None]) & (d_occ > 0.1)
        with np.errstate(divide="ignore", invalid="ignore"):
            shadow = np.where(h_occ >= spec.height, np.inf,
                              spec.height + (h_occ - spec.height) * d_target[:, None] / d_occ)
        shadow = np.where(in_front, shadow, 0.0).max(axis=1, initial=0.0)  # (R,)
        seen = np.clip((heights[i] - np.maximum(shadow, 0.0)) / heights[i], 0.0, 1.0)
        # rays outside the field of view see nothing
        fraction[i] = seen.sum() / len(angles)
        visible[i] = fraction[i] >= VISIBLE_FRACTION
    return Visibility(visible, fraction, truncated)

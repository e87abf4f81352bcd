"""Arc-length parameterised 2-D paths that agents follow."""
from __future__ import annotations

import numpy as np


class Polyline:
    """A path ``(N, 2)`` with cumulative arc length; poses are interpolated along it."""

    def __init__(self, points: np.ndarray):
        points = np.asarray(points, dtype=np.float64)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9])
        self.points = points[keep]
        if len(self.points) < 2:
            raise ValueError("a polyline needs at least two distinct points")
        seg = np.diff(self.points, axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.seg_yaw = np.arctan2(seg[:, 1], seg[:, 0])

    def curve_speed(self, lateral_accel: float = 2.5) -> np.ndarray:
        """The highest speed at each vertex that keeps the lateral acceleration under ``lateral_accel``."""
        turn = np.abs((np.diff(self.seg_yaw) + np.pi) % (2 * np.pi) - np.pi)
        span = 0.5 * (self.seg_len[:-1] + self.seg_len[1:])
        curvature = np.concatenate([[0.0], turn / span, [0.0]])
        with np.errstate(divide="ignore"):
            return np.sqrt(lateral_accel / curvature)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Position ``(..., 2)`` and heading at arc length ``s`` (clamped to the path)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.seg_len) - 1)
        frac = (s - self.s[i]) / self.seg_len[i]
        xy = self.points[i] + frac[..., None] * (self.points[i + 1] - self.points[i])
        return xy, self.seg_yaw[i]

    def offset(self, lateral: float) -> np.ndarray:
        """Points shifted ``lateral`` metres to the left of the direction of travel."""
        tangent = np.gradient(self.points, axis=0)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        left = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        return self.points + lateral * left

    def then(self, other: "Polyline") -> "Polyline":
        return Polyline(np.concatenate([self.points, other.points]))


def bezier(p0, d0, p3, d3, n: int = 40) -> np.ndarray:
    """A cubic Bezier from ``p0`` leaving along ``d0`` to ``p3`` arriving along ``d3``."""
    p0, p3, d0, d3 = (np.asarray(v, dtype=np.float64) for v in (p0, p3, d0, d3))
    k = 0.55 * np.linalg.norm(p3 - p0)
    p1, p2 = p0 + k * d0, p3 - k * d3
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t ** 2 * p2 + t ** 3 * p3

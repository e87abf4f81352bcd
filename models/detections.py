"""What a perception backend hands to fusion: tracked 3-D detections in its sensor frame."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenarios.classes import CLASSES
from scenarios.geometry import transform_boxes


_FIELDS = ("boxes", "velocities", "scores", "classes", "track_ids")


@dataclass(frozen=True)
class Detections:
    """N tracked objects in one frame.

    boxes (N, 7) (x, y, z, l, w, h, yaw) in the sensor frame; velocities (N, 2) over the
    ground, m/s, in the same frame's axes; scores (N,) in [0, 1]; classes (N,) indices
    into ``CLASSES``; track_ids (N,) stable per object within one producer. features (N, F)
    float32, from a backend with a learned detector: what it saw at each detection (the BEV
    feature at its peak), the agent query's source; None from a backend without one. They
    describe the object as seen in the sensor frame, so a change of frame drops them.
    """

    boxes: np.ndarray
    velocities: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    track_ids: np.ndarray
    features: np.ndarray | None = None

    def __post_init__(self):
        n = len(self.boxes)
        shapes = {"boxes": (n, 7), "velocities": (n, 2), "scores": (n,), "classes": (n,), "track_ids": (n,)}
        for name, shape in shapes.items():
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"Detections.{name} has shape {np.shape(getattr(self, name))}, expected {shape}")
        if self.features is not None and (np.ndim(self.features) != 2 or len(self.features) != n):
            raise ValueError(f"Detections.features has shape {np.shape(self.features)}, expected ({n}, F)")
        if n and (self.classes.min() < 0 or self.classes.max() >= len(CLASSES)):
            raise ValueError("Detections.classes out of range")

    @classmethod
    def empty(cls) -> "Detections":
        return cls(np.zeros((0, 7)), np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64))

    def __len__(self) -> int:
        return len(self.boxes)

    def subset(self, keep) -> "Detections":
        return Detections(*(getattr(self, f)[keep] for f in _FIELDS),
                          features=None if self.features is None else self.features[keep])

    def with_rows(self, rows, replacement: "Detections") -> "Detections":
        """These detections with ``rows`` (a mask or indices) replaced by ``replacement``'s, in
        order; features only where both have them."""
        names = _FIELDS + (("features",) if self.features is not None and replacement.features is not None else ())
        fields = {f: getattr(self, f).copy() for f in names}
        for f in names:
            fields[f][rows] = getattr(replacement, f)
        return Detections(**fields)

    def transformed(self, T: np.ndarray) -> "Detections":
        """The same objects in another frame: boxes through ``T``, velocities rotated by it."""
        return Detections(transform_boxes(T, self.boxes), self.velocities @ T[:2, :2].T, self.scores,
                          self.classes, self.track_ids)

    def moved(self, dt_s: float) -> "Detections":
        """Positions extrapolated ``dt_s`` seconds along their velocities."""
        boxes = self.boxes.copy()
        boxes[:, :2] += self.velocities * dt_s
        return Detections(boxes, self.velocities, self.scores, self.classes, self.track_ids, self.features)

    @staticmethod
    def concatenate(parts: list["Detections"]) -> "Detections":
        """The parts' rows in order; features only where every part has them."""
        parts = [p for p in parts if len(p)]
        if not parts:
            return Detections.empty()
        features = None if any(p.features is None for p in parts) else np.concatenate([p.features for p in parts])
        return Detections(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS), features=features)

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
    into ``CLASSES``; track_ids (N,) stable per object within one producer.
    """

    boxes: np.ndarray
    velocities: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    track_ids: np.ndarray

    def __post_init__(self):
        n = len(self.boxes)
        shapes = {"boxes": (n, 7), "velocities": (n, 2), "scores": (n,), "classes": (n,), "track_ids": (n,)}
        for name, shape in shapes.items():
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"Detections.{name} has shape {np.shape(getattr(self, name))}, expected {shape}")
        if n and (self.classes.min() < 0 or self.classes.max() >= len(CLASSES)):
            raise ValueError("Detections.classes out of range")

    @classmethod
    def empty(cls) -> "Detections":
        return cls(np.zeros((0, 7)), np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64))

    def __len__(self) -> int:
        return len(self.boxes)

    def subset(self, keep) -> "Detections":
        return Detections(self.boxes[keep], self.velocities[keep], self.scores[keep], self.classes[keep],
                          self.track_ids[keep])

    def with_rows(self, rows, replacement: "Detections") -> "Detections":
        """These detections with ``rows`` (a mask or indices) replaced by ``replacement``'s, in order."""
        fields = [getattr(self, f).copy() for f in _FIELDS]
        for field, new in zip(fields, (getattr(replacement, f) for f in _FIELDS)):
            field[rows] = new
        return Detections(*fields)

    def transformed(self, T: np.ndarray) -> "Detections":
        """The same objects in another frame: boxes through ``T``, velocities rotated by it."""
        return Detections(transform_boxes(T, self.boxes), self.velocities @ T[:2, :2].T, self.scores,
                          self.classes, self.track_ids)

    def moved(self, dt_s: float) -> "Detections":
        """Positions extrapolated ``dt_s`` seconds along their velocities."""
        boxes = self.boxes.copy()
        boxes[:, :2] += self.velocities * dt_s
        return Detections(boxes, self.velocities, self.scores, self.classes, self.track_ids)

    @staticmethod
    def concatenate(parts: list["Detections"]) -> "Detections":
        parts = [p for p in parts if len(p)]
        if not parts:
            return Detections.empty()
        return Detections(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))

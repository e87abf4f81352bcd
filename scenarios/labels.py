"""Label files: a list of objects, each a box in its file's frame."""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .classes import class_of
from .errors import DatasetError
from .geometry import transform_boxes, wrap_angle
from .jsonfields import get, integer, load_json, matrix, number

SIDES = ("veh", "inf", "coop")


@dataclass(frozen=True)
class ObjectLabel:
    """One labelled object. ``category`` is None for types this project ignores."""

    raw_type: str
    category: str | None
    box: tuple[float, float, float, float, float, float, float]
    track_id: str | None = None
    truncated_state: int | None = None
    occluded_state: int | None = None
    # cooperative labels only
    from_side: str | None = None
    veh_track_id: str | None = None
    inf_track_id: str | None = None

    def __post_init__(self):
        if len(self.box) != 7 or not all(np.isfinite(self.box)):
            raise ValueError(f"box must be 7 finite numbers, got {self.box}")
        if self.from_side is not None and self.from_side not in SIDES:
            raise ValueError(f"from_side must be one of {SIDES}, got {self.from_side!r}")


@dataclass(frozen=True)
class LabelSet:
    """The objects of one label file, with what could not be read reported beside them."""

    path: str
    objects: tuple[ObjectLabel, ...]
    problems: tuple[str, ...] = ()
    zero_size_skipped: int = 0
    ignored_types: int = field(default=0)

    def boxes(self, category: str | None = None) -> np.ndarray:
        picked = [o.box for o in self.objects if category is None or o.category == category]
        return np.array(picked, dtype=np.float64).reshape(-1, 7)

    def transformed(self, T: np.ndarray) -> "LabelSet":
        """The same objects with boxes moved by ``T``."""
        if not self.objects:
            return self
        boxes = transform_boxes(T, np.array([o.box for o in self.objects]))
        moved = tuple(replace(o, box=tuple(float(v) for v in b)) for o, b in zip(self.objects, boxes))
        return LabelSet(self.path, moved, self.problems, self.zero_size_skipped, self.ignored_types)


def _optional_id(obj: dict, key: str) -> str | None:
    value = obj.get(key)
    return None if value is None else str(value)


def _optional_int(obj: dict, key: str, path: Path, where: str) -> int | None:
    value = obj.get(key)
    return None if value is None or value == "" else integer(value, path, f"{where}.{key}")


def box_fields(box) -> dict:
    """A box ``(x, y, z, l, w, h, yaw)`` as the label schema's fields."""
    x, y, z, l, w, h, yaw = (float(v) for v in box)
    return {"3d_dimensions": {"h": h, "w": w, "l": l}, "3d_location": {"x": x, "y": y, "z": z}, "rotation": yaw}


def box_of(obj: dict, path: Path, where: str) -> np.ndarray:
    """The box of a label-schema object (``3d_location``, ``3d_dimensions``, ``rotation``)."""
    dims = get(obj, "3d_dimensions", path, f"{where}.3d_dimensions")
    loc = get(obj, "3d_location", path, f"{where}.3d_location")
    values = [number(get(loc, k, path, f"{where}.3d_location.{k}"), path, f"{where}.3d_location.{k}") for k in "xyz"]
    values += [number(get(dims, k, path, f"{where}.3d_dimensions.{k}"), path, f"{where}.3d_dimensions.{k}")
               for k in "lwh"]
    values.append(number(get(obj, "rotation", path, f"{where}.rotation"), path, f"{where}.rotation"))
    return np.array(values)


def box_from_8_points(points: np.ndarray, yaw_hint: float | None = None) -> np.ndarray:
    """A box from its eight corners in any order (DAIR-V2X-C ``world_8_points``).

    The footprint is the four lowest corners; ``l`` is its longer edge. The
    heading of that edge is ambiguous by pi; ``yaw_hint`` (the file's rotation,
    where given) picks the side.
    """
    order = np.argsort(points[:, 2])
    bottom, top = points[order[:4]], points[order[4:]]
    d = np.linalg.norm(bottom[1:, :2] - bottom[0, :2], axis=1)
    edges = np.argsort(d)[:2]  # the two neighbours of corner 0; the farthest is the diagonal
    e_a = bottom[1 + edges[0], :2] - bottom[0, :2]
    e_b = bottom[1 + edges[1], :2] - bottom[0, :2]
    long_edge, short_edge = (e_a, e_b) if np.linalg.norm(e_a) >= np.linalg.norm(e_b) else (e_b, e_a)
    yaw = float(np.arctan2(long_edge[1], long_edge[0]))
    if yaw_hint is not None and abs(wrap_angle(yaw - yaw_hint)) > np.pi / 2:
        yaw = float(wrap_angle(yaw + np.pi))
    centre = points.mean(axis=0)
    h = float(top[:, 2].mean() - bottom[:, 2].mean())
    return np.array([*centre, np.linalg.norm(long_edge), np.linalg.norm(short_edge), h, yaw])


def read_labels(path: Path, T_file_frame: np.ndarray | None = None) -> LabelSet:
    """Read a label file. A malformed object is reported in ``problems``, the others are kept.

    ``T_file_frame`` moves boxes stored in another frame (DAIR-V2X-C world labels) into
    the frame the caller wants; objects with ``world_8_points`` take their box from them.
    """
    data = load_json(path)
    if not isinstance(data, list):
        raise DatasetError(path, None, f"expected a list of objects, got {type(data).__name__}")
    objects, problems, zero, ignored = [], [], 0, 0
    for i, obj in enumerate(data):
        where = f"[{i}]"
        try:
            raw_type = str(get(obj, "type", path, f"{where}.type"))
            if "world_8_points" in obj:
                pts = matrix(obj["world_8_points"], (8, 3), path, f"{where}.world_8_points")
                hint = number(obj["rotation"], path, f"{where}.rotation") if "rotation" in obj else None
                box = box_from_8_points(pts, hint)
            else:
                box = box_of(obj, path, where)
            if np.any(box[3:6] <= 0.0):
                zero += 1
                continue
            category = class_of(raw_type)
            if category is None:
                ignored += 1
            from_side = obj.get("from_side")
            if from_side is not None and from_side not in SIDES:
                raise DatasetError(path, f"{where}.from_side", f"expected one of {SIDES}, got {from_side!r}")
            objects.append(ObjectLabel(
                raw_type=raw_type, category=category, box=tuple(float(v) for v in box),
                track_id=_optional_id(obj, "track_id"),
                truncated_state=_optional_int(obj, "truncated_state", path, where),
                occluded_state=_optional_int(obj, "occluded_state", path, where),
                from_side=from_side,
                veh_track_id=_optional_id(obj, "veh_track_id"),
                inf_track_id=_optional_id(obj, "inf_track_id")))
        except DatasetError as e:
            problems.append(str(e))
    labels = LabelSet(str(path), tuple(objects), tuple(problems), zero, ignored)
    return labels if T_file_frame is None else labels.transformed(T_file_frame)

"""V2X-Seq-SPD HD maps: reading, writing and rasterising into a BEV grid.

A map is an object whose ``LANE``, ``CROSSWALK`` and ``JUNCTION`` members are
objects keyed by element id; points are strings ``"(x, y)"``. The released
maps' coordinates are not shifted the way the calibration's world frame is, so
the shift between them is a parameter of the map (``world_offset``, added to
map coordinates to get calibration-world coordinates), never a constant here.
"""
from __future__ import annotations

import functools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .errors import DatasetError
from .geometry import BevGrid, transform_points
from .jsonfields import get, load_json, number

_POINT = re.compile(r"^\s*\(\s*([^,()]+?)\s*,\s*([^,()]+?)\s*(?:,\s*[^,()]+?\s*)?\)\s*$")


def _points(value: Any, path: Path, where: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) < 2:
        raise DatasetError(path, where, "expected a list of at least 2 \"(x, y)\" points")
    out = np.empty((len(value), 2))
    for i, p in enumerate(value):
        m = _POINT.match(p) if isinstance(p, str) else None
        if m is None:
            raise DatasetError(path, f"{where}[{i}]", f"expected a point \"(x, y)\", got {p!r}")
        out[i] = (number(m.group(1), path, f"{where}[{i}]"), number(m.group(2), path, f"{where}[{i}]"))
    return out


def _point_strings(points: np.ndarray) -> list[str]:
    return [f"({x:.4f}, {y:.4f})" for x, y in points]


@dataclass(frozen=True)
class Lane:
    id: str
    lane_type: str
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    centerline: np.ndarray | None = None
    turn_direction: str = "NONE"
    is_intersection: bool = False
    predecessors: tuple[str, ...] = ()
    successors: tuple[str, ...] = ()

    @property
    def polygon(self) -> np.ndarray:
        """The lane's surface: left boundary forward, right boundary back."""
        return np.concatenate([self.left_boundary, self.right_boundary[::-1]])


@dataclass(frozen=True)
class Area:
    """A crosswalk or a junction."""

    id: str
    polygon: np.ndarray


@dataclass(frozen=True)
class HDMap:
    lanes: dict[str, Lane] = field(default_factory=dict)
    crosswalks: dict[str, Area] = field(default_factory=dict)
    junctions: dict[str, Area] = field(default_factory=dict)

    @functools.cached_property
    def _layer_points(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per raster layer, its polygons' points in one array and where each polygon ends, so
        that a frame transforms them in one go."""
        layers = {}
        for name, polygons in (("lane", [l.polygon for l in self.lanes.values()]),
                               ("crosswalk", [a.polygon for a in self.crosswalks.values()]),
                               ("junction", [a.polygon for a in self.junctions.values()])):
            layers[name] = (np.concatenate(polygons) if polygons else np.zeros((0, 2)),
                            np.cumsum([len(p) for p in polygons])[:-1])
        return layers

    def rasterize(self, T_world_frame: np.ndarray, grid: BevGrid) -> dict[str, np.ndarray]:
        """Boolean layers ``drivable``, ``lane``, ``crosswalk`` of the frame's BEV grid.

        ``drivable`` is every lane surface, junction and crosswalk (a crosswalk is road
        surface); ``lane`` is the lane surfaces alone.
        """
        layers = {}
        for name, (points, ends) in self._layer_points.items():
            canvas = np.zeros(grid.shape, dtype=np.uint8)
            # cv2 puts pixel centres at integer coordinates, to_pixels at .5: shift by half a cell
            pixels = np.round((grid.to_pixels(transform_points(T_world_frame, points)) - 0.5) * 16).astype(np.int32)
            # fixed-point (4 fractional bits) so sub-cell geometry is not rounded away; one fill
            # each, since one fill of many polygons leaves where they overlap empty
            for poly in np.split(pixels, ends) if len(pixels) else ():
                cv2.fillPoly(canvas, [poly], 1, lineType=cv2.LINE_8, shift=4)
            layers[name] = canvas.astype(bool)
        layers["drivable"] = layers["lane"] | layers["crosswalk"] | layers.pop("junction")
        return layers


def read_map(path: Path, world_offset: tuple[float, float] = (0.0, 0.0)) -> HDMap:
    path = Path(path)
    data = load_json(path)
    if not isinstance(data, dict):
        raise DatasetError(path, None, f"expected a map object, got {type(data).__name__}")
    shift = np.asarray(world_offset, dtype=np.float64)

    def section(name: str) -> dict:
        value = data.get(name, {})
        if not isinstance(value, dict):
            raise DatasetError(path, name, f"expected an object keyed by element id, got {type(value).__name__}")
        return value

    lanes = {}
    for lane_id, lane in section("LANE").items():
        where = f"LANE.{lane_id}"
        lane_type = str(get(lane, "lane_type", path, f"{where}.lane_type"))
        centerline = lane.get("centerline")
        lanes[str(lane_id)] = Lane(
            id=str(lane_id), lane_type=lane_type,
            left_boundary=_points(get(lane, "left_boundary", path, f"{where}.left_boundary"),
                                  path, f"{where}.left_boundary") + shift,
            right_boundary=_points(get(lane, "right_boundary", path, f"{where}.right_boundary"),
                                   path, f"{where}.right_boundary") + shift,
            centerline=None if centerline is None else _points(centerline, path, f"{where}.centerline") + shift,
            turn_direction=str(lane.get("turn_direction", "NONE")),
            is_intersection=bool(lane.get("is_intersection", False)),
            predecessors=tuple(str(x) for x in lane.get("predecessors") or ()),
            successors=tuple(str(x) for x in lane.get("successors") or ()))

    def areas(name: str) -> dict[str, Area]:
        return {str(k): Area(str(k), _points(get(v, "polygon", path, f"{name}.{k}.polygon"),
                                             path, f"{name}.{k}.polygon") + shift)
                for k, v in section(name).items()}

    return HDMap(lanes, areas("CROSSWALK"), areas("JUNCTION"))


def write_map(path: Path, hdmap: HDMap) -> None:
    lanes = {lane.id: {
        "lane_type": lane.lane_type, "turn_direction": lane.turn_direction,
        "is_intersection": lane.is_intersection, "has_traffic_control": lane.is_intersection,
        "predecessors": list(lane.predecessors), "successors": list(lane.successors),
        **({} if lane.centerline is None else {"centerline": _point_strings(lane.centerline)}),
        "left_boundary": _point_strings(lane.left_boundary),
        "right_boundary": _point_strings(lane.right_boundary)} for lane in hdmap.lanes.values()}
    data = {"LANE": lanes,
            "CROSSWALK": {a.id: {"polygon": _point_strings(a.polygon)} for a in hdmap.crosswalks.values()},
            "JUNCTION": {a.id: {"polygon": _point_strings(a.polygon)} for a in hdmap.junctions.values()}}
    Path(path).write_text(json.dumps(data))

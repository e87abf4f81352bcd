"""Reader for V2X-Seq-SPD and DAIR-V2X-C roots as their authors ship them.

    <root>/infrastructure-side/{image,velodyne,calib,label}/ + data_info.json
    <root>/vehicle-side/{image,velodyne,calib,label}/       + data_info.json
    <root>/cooperative/label/<vehicle_frame>.json           + data_info.json
    <root>/maps/<name>.json                                  (SPD only)

Everything is read lazily per frame and cached (point clouds read per call); every malformed file or
field ends as a ``DatasetError`` naming it, but for a malformed record of a ``data_info.json``, which
is left out and listed in ``Dataset.skipped`` (``scenarios.skips``).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path, PurePosixPath
from typing import Any, Callable

import numpy as np

from .calib import DAIR_V2X_C, SPD, PoseChain, read_intrinsics, read_offset, read_transform
from .errors import CalibrationError, DatasetError
from .geometry import INFRA_GRID, VEHICLE_GRID, invert
from .jsonfields import get, integer, load_json, timestamp_us
from .labels import LabelSet, read_labels
from .maps import HDMap, read_map
from .pcd import read_pcd
from .skips import COOPERATIVE, Skip, Skipped

VEHICLE, INFRASTRUCTURE = "vehicle", "infrastructure"
BEV_GRIDS = {VEHICLE: VEHICLE_GRID, INFRASTRUCTURE: INFRA_GRID}   # each side's BEV maps (occupancy) lie over
SIDE_DIRS = {VEHICLE: "vehicle-side", INFRASTRUCTURE: "infrastructure-side"}
# calibration files per side, in chain order: name -> data_info key
CALIB_KEYS = {
    VEHICLE: {"lidar_to_novatel": "calib_lidar_to_novatel_path",
              "novatel_to_world": "calib_novatel_to_world_path",
              "lidar_to_camera": "calib_lidar_to_camera_path",
              "camera_intrinsic": "calib_camera_intrinsic_path"},
    INFRASTRUCTURE: {"virtuallidar_to_world": "calib_virtuallidar_to_world_path",
                     "virtuallidar_to_camera": "calib_virtuallidar_to_camera_path",
                     "camera_intrinsic": "calib_camera_intrinsic_path"},
}
LABEL_DIRS = {VEHICLE: "label/lidar", INFRASTRUCTURE: "label/virtuallidar"}
# the links that stay the same over a sequence: the LiDAR's mounting on the vehicle, a roadside unit's pose
STATIC_LINKS = {VEHICLE: ("lidar_to_novatel",), INFRASTRUCTURE: ("virtuallidar_to_world",)}


def _stem(rel_path: str) -> str:
    return PurePosixPath(rel_path).stem


@dataclass(frozen=True)
class SideFrame:
    """One frame of one side, as its ``data_info.json`` record names it (paths relative to the side)."""

    side: str
    frame_id: str
    sequence: str | None
    pointcloud_timestamp: int
    image_timestamp: int | None
    pointcloud_path: str
    image_path: str | None
    label_path: str
    calib_paths: dict[str, str]
    intersection_loc: str | None = None


@dataclass(frozen=True)
class Calibration:
    """A frame's calibration: the sensor's world pose, the camera, and the raw links."""

    T_sensor_world: np.ndarray
    T_sensor_camera: np.ndarray
    camera_K: np.ndarray
    links: dict[str, np.ndarray]


@dataclass(frozen=True)
class CooperativePair:
    vehicle_frame: str
    infrastructure_frame: str
    vehicle_sequence: str | None
    infrastructure_sequence: str | None
    system_error_offset: tuple[float, float]
    label_path: str  # relative to the root


def _parse_side_frame(side: str, record: Any, path: Path, i: int) -> SideFrame:
    where = f"[{i}]"
    if not isinstance(record, dict):
        raise DatasetError(path, where, f"expected an object, got {type(record).__name__}")
    pc_path = str(get(record, "pointcloud_path", path, f"{where}.pointcloud_path"))
    frame_id = str(record.get("frame_id") or _stem(pc_path))
    label_path = record.get("label_lidar_std_path") or record.get("label_lidar_path")
    if label_path is None:
        label_path = f"{LABEL_DIRS[side]}/{frame_id}.json"
    calib = {name: str(record.get(key) or f"calib/{name}/{frame_id}.json") for name, key in CALIB_KEYS[side].items()}
    image_ts = record.get("image_timestamp")
    sequence = record.get("sequence_id", record.get("batch_id"))
    if "num_frames" in record:
        integer(record["num_frames"], path, f"{where}.num_frames")  # validated, derivable from the list
    return SideFrame(
        side=side, frame_id=frame_id, sequence=None if sequence is None else str(sequence),
        pointcloud_timestamp=timestamp_us(get(record, "pointcloud_timestamp", path, f"{where}.pointcloud_timestamp"),
                                          path, f"{where}.pointcloud_timestamp"),
        image_timestamp=None if image_ts in (None, "") else timestamp_us(image_ts, path, f"{where}.image_timestamp"),
        pointcloud_path=pc_path, image_path=record.get("image_path"), label_path=str(label_path),
        calib_paths=calib, intersection_loc=record.get("intersection_loc") or None)


def _parse_pair(record: Any, path: Path, i: int) -> tuple[str, CooperativePair]:
    where = f"[{i}]"
    if not isinstance(record, dict):
        raise DatasetError(path, where, f"expected an object, got {type(record).__name__}")
    offset = read_offset(record.get("system_error_offset", 0), path, f"{where}.system_error_offset")
    if "vehicle_frame" in record:  # V2X-Seq-SPD
        veh = str(get(record, "vehicle_frame", path, f"{where}.vehicle_frame"))
        inf = str(get(record, "infrastructure_frame", path, f"{where}.infrastructure_frame"))
        return SPD, CooperativePair(veh, inf, _opt_str(record.get("vehicle_sequence")),
                                    _opt_str(record.get("infrastructure_sequence")), offset,
                                    f"cooperative/label/{veh}.json")
    if "vehicle_pointcloud_path" in record or "vehicle_image_path" in record:  # DAIR-V2X-C
        veh = _stem(_path_field(record, ("vehicle_pointcloud_path", "vehicle_image_path"), path, where))
        inf = _stem(_path_field(record, ("infrastructure_pointcloud_path", "infrastructure_image_path"), path, where))
        label = str(record.get("cooperative_label_path") or f"cooperative/label_world/{veh}.json")
        return DAIR_V2X_C, CooperativePair(veh, inf, None, None, offset, label)
    raise DatasetError(path, where,
                       "neither a V2X-Seq-SPD (vehicle_frame) nor a DAIR-V2X-C (vehicle_pointcloud_path) record")


def _path_field(record: dict, keys: tuple[str, ...], path: Path, where: str) -> str:
    """The first of ``keys`` that holds a non-empty path string."""
    for key in keys:
        value = record.get(key)
        if value is None or value == "":
            continue
        if not isinstance(value, str):
            raise DatasetError(path, f"{where}.{key}", f"expected a path string, got {type(value).__name__}")
        return value
    raise DatasetError(path, f"{where}.{keys[0]}", "missing key")


def _read_link(name: str, read: Callable[[Path], np.ndarray], path: Path) -> np.ndarray:
    try:
        return read(path)
    except DatasetError as e:
        raise CalibrationError(name, e) from None


def _opt_str(value: Any) -> str | None:
    return None if value is None else str(value)


def _parse_records(records: list, parse: Callable[[Any, int], Any], side: str, reason: Skip,
                   skipped: list[Skipped] | None) -> list:
    """Each record parsed; a malformed one raises, or where ``skipped`` is given is left out and listed there."""
    parsed = []
    for i, record in enumerate(records):
        try:
            parsed.append(parse(record, i))
        except DatasetError as e:
            if skipped is None:
                raise
            skipped.append(Skipped(side, reason, e))
    return parsed


def read_pairs(path: Path, skipped: list[Skipped] | None = None) -> tuple[str, list[CooperativePair]]:
    """The cooperative ``data_info.json``: the variant it belongs to and its pairs (a malformed
    pair: see ``_parse_records``)."""
    records = load_json(path)
    if not isinstance(records, list):
        raise DatasetError(path, None, f"expected a list of pairs, got {type(records).__name__}")
    parsed = _parse_records(records, lambda r, i: _parse_pair(r, path, i), COOPERATIVE, Skip.PAIR, skipped)
    variants = {v for v, _ in parsed}
    if len(variants) > 1:
        raise DatasetError(path, None, "mixes V2X-Seq-SPD and DAIR-V2X-C records")
    return (variants.pop() if variants else SPD), [p for _, p in parsed]


class Dataset:
    """A data-set root. Frames are ordered by point-cloud time. ``skipped`` lists the records left
    out (malformed, or pairs naming a frame no side has) and the frames ``keep_posed_frames`` took out."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(self.root, None, "data-set root is not a directory")
        self.skipped: list[Skipped] = []
        self.frames: dict[str, dict[str, SideFrame]] = {}
        for side, dirname in SIDE_DIRS.items():
            path = self.root / dirname / "data_info.json"
            records = load_json(path)
            if not isinstance(records, list):
                raise DatasetError(path, None, f"expected a list of frames, got {type(records).__name__}")
            frames = sorted(_parse_records(records, lambda r, i: _parse_side_frame(side, r, path, i), side,
                                           Skip.RECORD, self.skipped),
                            key=lambda f: f.pointcloud_timestamp)
            self.frames[side] = {f.frame_id: f for f in frames}
        path = self.root / "cooperative" / "data_info.json"
        self.variant, pairs = read_pairs(path, self.skipped)
        self.pairs = [p for p in pairs if self._names_frames(p, path)]
        # a vehicle frame has one pairing record per roadside unit; the first one read is its pair
        # where a single one is asked for (a root with one unit has no other)
        self._pairs_by_vehicle: dict[str, list[CooperativePair]] = {}
        for p in self.pairs:
            self._pairs_by_vehicle.setdefault(p.vehicle_frame, []).append(p)
        self._pair_by_vehicle = {frame: pairs[0] for frame, pairs in self._pairs_by_vehicle.items()}

    def _names_frames(self, pair: CooperativePair, path: Path) -> bool:
        """Whether both of a pair's frames are in their sides' records; if not, it is listed as skipped."""
        for side, frame_id in ((VEHICLE, pair.vehicle_frame), (INFRASTRUCTURE, pair.infrastructure_frame)):
            if frame_id not in self.frames[side]:
                self.skipped.append(Skipped(COOPERATIVE, Skip.PAIR, DatasetError(
                    path, f"{side}_frame", f"names {side} frame {frame_id!r}, which "
                                           f"{SIDE_DIRS[side]}/data_info.json does not hold")))
                return False
        return True

    def keep_posed_frames(self, side: str, sequence: str | None) -> None:
        """Leave out of the sequence's frames those whose calibration cannot be read (each listed
        in ``skipped``), so that every later look at the sequence sees the same frames. The one
        fatal case: its first frame's static links (``STATIC_LINKS``) unreadable, a
        ``CalibrationError``."""
        for k, frame in enumerate(self.sequence_frames(side, sequence)):
            try:
                self.calibration(frame)
            except CalibrationError as e:
                if k == 0 and e.link in STATIC_LINKS[side]:
                    raise
                self.skipped.append(Skipped(side, Skip.CALIBRATION, e))
                del self.frames[side][frame.frame_id]

    # --- frames -----------------------------------------------------------------
    def frame(self, side: str, frame_id: str) -> SideFrame:
        try:
            return self.frames[side][frame_id]
        except KeyError:
            raise DatasetError(self.root / SIDE_DIRS[side] / "data_info.json", "frame_id",
                               f"no {side} frame {frame_id!r}") from None

    @cached_property
    def sequences(self) -> list[str]:
        """Vehicle sequences in time order (one, ``None``, where the data set names none)."""
        seen: dict[str | None, None] = {}
        for f in self.frames[VEHICLE].values():
            seen.setdefault(f.sequence)
        return list(seen)

    def sequence_frames(self, side: str, sequence: str | None) -> list[SideFrame]:
        return [f for f in self.frames[side].values() if f.sequence == sequence]

    def sequence_pairs(self, sequence: str | None) -> list[CooperativePair]:
        """Pairs whose vehicle frame belongs to the sequence, in vehicle time order."""
        frames = self.sequence_frames(VEHICLE, sequence)
        return [self._pair_by_vehicle[f.frame_id] for f in frames if f.frame_id in self._pair_by_vehicle]

    def units(self, sequence: str | None) -> list[str | None]:
        """The roadside units a vehicle sequence is paired with: the infrastructure sequences its
        pairing records name, in sorted order (unit ``rsu-<k>`` is the k-th); where the records
        name none (DAIR-V2X-C), the one unit of the vehicle's own sequence."""
        named = {p.infrastructure_sequence for f in self.sequence_frames(VEHICLE, sequence)
                 for p in self._pairs_by_vehicle.get(f.frame_id, ()) if p.infrastructure_sequence is not None}
        return sorted(named) or [sequence]

    def pairs_of(self, vehicle_frame: str) -> list[CooperativePair]:
        """Every pairing record of a vehicle frame, one per roadside unit (none: an empty list)."""
        return list(self._pairs_by_vehicle.get(vehicle_frame, ()))

    def pair(self, vehicle_frame: str) -> CooperativePair:
        try:
            return self._pair_by_vehicle[vehicle_frame]
        except KeyError:
            raise DatasetError(self.root / "cooperative" / "data_info.json", "vehicle_frame",
                               f"no cooperative pair for vehicle frame {vehicle_frame!r}") from None

    def pair_or_none(self, vehicle_frame: str) -> CooperativePair | None:
        return self._pair_by_vehicle.get(vehicle_frame)

    def side_path(self, frame: SideFrame, rel: str) -> Path:
        return self.root / SIDE_DIRS[frame.side] / rel

    # --- calibration and labels -----------------------------------------------
    def calibration(self, frame: SideFrame) -> Calibration:
        return self._calibration(frame.side, frame.frame_id)

    @lru_cache(maxsize=4096)
    def _calibration(self, side: str, frame_id: str) -> Calibration:
        frame = self.frame(side, frame_id)
        paths = {name: self.side_path(frame, rel) for name, rel in frame.calib_paths.items()}
        links = {name: _read_link(name, read_transform, p) for name, p in paths.items() if name != "camera_intrinsic"}
        if side == VEHICLE:
            T_sensor_world = links["novatel_to_world"] @ links["lidar_to_novatel"]
            T_sensor_camera = links["lidar_to_camera"]
        else:
            T_sensor_world = links["virtuallidar_to_world"]
            T_sensor_camera = links["virtuallidar_to_camera"]
        return Calibration(T_sensor_world, T_sensor_camera,
                           _read_link("camera_intrinsic", read_intrinsics, paths["camera_intrinsic"]), links)

    def labels(self, frame: SideFrame) -> LabelSet:
        """That side's labels in its own sensor frame."""
        return read_labels(self.side_path(frame, frame.label_path))

    def points(self, frame: SideFrame) -> np.ndarray:
        """That side's point cloud in its own sensor frame: ``(N, 4)`` float32 ``x y z intensity``
        (intensity as stored, 0-255), read from any PCD encoding each call (clouds are large: not cached)."""
        return read_pcd(self.side_path(frame, frame.pointcloud_path))

    def has_points(self, frame: SideFrame) -> bool:
        return self.side_path(frame, frame.pointcloud_path).is_file()

    def pose_chain(self, pair: CooperativePair) -> PoseChain:
        veh = self.calibration(self.frame(VEHICLE, pair.vehicle_frame)).links
        inf = self.calibration(self.frame(INFRASTRUCTURE, pair.infrastructure_frame)).links
        return PoseChain(self.variant, veh["lidar_to_novatel"], veh["novatel_to_world"],
                         inf["virtuallidar_to_world"], pair.system_error_offset)

    def cooperative_labels(self, pair: CooperativePair) -> LabelSet:
        """Cooperative labels in the vehicle LiDAR frame at the vehicle time."""
        path = self.root / pair.label_path
        if self.variant == DAIR_V2X_C:  # stored in the world frame
            T_veh_world = self.calibration(self.frame(VEHICLE, pair.vehicle_frame)).T_sensor_world
            return read_labels(path, invert(T_veh_world))
        return read_labels(path)

    # --- map -------------------------------------------------------------------
    def map_path(self, sequence: str | None) -> Path:
        """The map of a sequence: ``maps/<intersection_loc>.json``, else the only map there is."""
        maps_dir = self.root / "maps"
        candidates = sorted(maps_dir.glob("*.json")) if maps_dir.is_dir() else []
        frames = self.sequence_frames(VEHICLE, sequence)
        loc = frames[0].intersection_loc if frames else None
        if loc:
            named = [p for p in candidates if p.stem == loc] or [p for p in candidates if loc in p.stem]
            if len(named) == 1:
                return named[0]
        if len(candidates) == 1:
            return candidates[0]
        raise DatasetError(maps_dir, "intersection_loc",
                           f"cannot choose a map for sequence {sequence!r} (intersection_loc={loc!r}, "
                           f"maps: {[p.name for p in candidates]})")

    def map_path_or_none(self, sequence: str | None) -> Path | None:
        """The map of a sequence, or None where the root ships no maps (DAIR-V2X-C)."""
        return self.map_path(sequence) if (self.root / "maps").is_dir() else None

    def hd_map(self, sequence: str | None, world_offset: tuple[float, float] = (0.0, 0.0)) -> HDMap:
        return read_map(self.map_path(sequence), world_offset)

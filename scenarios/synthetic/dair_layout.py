"""Rewrite a generated V2X-Seq-SPD root in the DAIR-V2X-C layout, as that release ships it.

The scene stays the same (frames, timestamps, calibration, the pose chain, every box); only
the layout changes:

- sequences are batches: ``batch_id``, ``batch_start_id`` / ``batch_end_id`` and, on the
  infrastructure side, ``valid_batch_splits``; no ``frame_id``, ``sequence_id`` or ``num_frames``
  (the reader takes a frame's id from its paths)
- the side labels carry no ``track_id`` or ``token``, and their numbers are strings
- the vehicle side names its labels ``label_lidar_std_path`` (the key the release's own code
  reads), the infrastructure side ``label_lidar_path`` (the key its README documents)
- the cooperative records name paths (``vehicle_pointcloud_path``, ``cooperative_label_path``,
  ...) and a ``system_error_offset`` added to the infrastructure's world translation
- the cooperative labels are in ``cooperative/label_world/``, in the world frame, with their
  ``world_8_points``
- no ``maps/``
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from ..calib import DAIR_V2X_C, SPD
from ..dataset import INFRASTRUCTURE, SIDE_DIRS, VEHICLE, Dataset, SideFrame
from ..errors import DatasetError
from ..geometry import box_corners_3d, transform_boxes
from ..labels import box_fields
from .writer import METADATA_FILE

# SPD record keys the DAIR-V2X-C records do not have
_SEQUENCE_KEYS = ("frame_id", "sequence_id", "start_frame_id", "end_frame_id", "num_frames", "valid_frames_splits")
_LABEL_KEYS = {VEHICLE: {}, INFRASTRUCTURE: {"label_lidar_std_path": "label_lidar_path",
                                             "label_camera_std_path": "label_camera_path"}}
_LABEL_FILE_KEYS = ("label_lidar_std_path", "label_camera_std_path")  # as the SPD writer names them
_STRING_FIELDS = ("alpha", "2d_box", "3d_dimensions", "3d_location", "rotation")  # the states stay integers


def _strings(value: Any) -> Any:
    """Every number of a label field as a string, the way some released label files store them."""
    if isinstance(value, dict):
        return {k: _strings(v) for k, v in value.items()}
    return repr(float(value)) if isinstance(value, (int, float)) and not isinstance(value, bool) else value


def _read(path: Path) -> Any:
    return json.loads(path.read_text())


def _write(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def _side_label(obj: dict) -> dict:
    kept = {k: v for k, v in obj.items() if k not in ("token", "track_id")}
    return {k: _strings(v) if k in _STRING_FIELDS else v for k, v in kept.items()}


def _batch_records(dataset: Dataset, side: str, records: list[dict]) -> list[dict]:
    """A side's ``data_info.json`` records with batches for sequences and its label keys renamed."""
    first_last = {}
    for frame in dataset.frames[side].values():
        ids = first_last.setdefault(frame.sequence, [frame.frame_id, frame.frame_id])
        ids[0], ids[1] = min(ids[0], frame.frame_id), max(ids[1], frame.frame_id)
    out = []
    for record in records:
        sequence = str(record["sequence_id"])
        start, end = first_last[sequence]
        moved = {_LABEL_KEYS[side].get(k, k): v for k, v in record.items() if k not in _SEQUENCE_KEYS}
        moved.update(batch_id=sequence, batch_start_id=start, batch_end_id=end)
        if side == INFRASTRUCTURE:
            moved["valid_batch_splits"] = [{"batch_start_id": start, "batch_end_id": end}]
        out.append(moved)
    return out


def _world_label(raw_type: str, box_world: np.ndarray, offset: dict) -> dict:
    return {"type": raw_type, **_strings(box_fields(box_world)),
            "world_8_points": box_corners_3d(box_world[None])[0].tolist(), "system_error_offset": offset}


def _side_path(frame: SideFrame, rel: str | None) -> str | None:
    return None if rel is None else f"{SIDE_DIRS[frame.side]}/{rel}"


def rewrite_as_dair_v2x_c(root: Path) -> None:
    """Rewrite the V2X-Seq-SPD root at ``root`` in place in the DAIR-V2X-C layout."""
    root = Path(root)
    dataset = Dataset(root)
    if dataset.variant != SPD:
        raise DatasetError(root / "cooperative" / "data_info.json", None,
                           f"expected a V2X-Seq-SPD root to rewrite, found {dataset.variant}")
    pairs = []
    for pair in dataset.pairs:
        vehicle = dataset.frame(VEHICLE, pair.vehicle_frame)
        infra = dataset.frame(INFRASTRUCTURE, pair.infrastructure_frame)
        T_veh_world = dataset.calibration(vehicle).T_sensor_world
        # SPD adds the offset to T_inf_veh's translation (vehicle axes), DAIR-V2X-C to the
        # infrastructure's world translation: the same correction turned into world axes
        world = T_veh_world[:2, :2] @ np.asarray(pair.system_error_offset)
        offset = {"delta_x": float(world[0]), "delta_y": float(world[1])}
        labels = dataset.cooperative_labels(pair).objects
        boxes = transform_boxes(T_veh_world, np.array([o.box for o in labels]).reshape(-1, 7))
        label_rel = f"cooperative/label_world/{vehicle.frame_id}.json"
        _write(root / label_rel, [_world_label(o.raw_type, b, offset) for o, b in zip(labels, boxes)])
        pairs.append({"infrastructure_image_path": _side_path(infra, infra.image_path),
                      "infrastructure_pointcloud_path": _side_path(infra, infra.pointcloud_path),
                      "vehicle_image_path": _side_path(vehicle, vehicle.image_path),
                      "vehicle_pointcloud_path": _side_path(vehicle, vehicle.pointcloud_path),
                      "cooperative_label_path": label_rel, "system_error_offset": offset})
    for side, side_dir in SIDE_DIRS.items():
        info = root / side_dir / "data_info.json"
        records = _read(info)
        for record in records:
            for key in _LABEL_FILE_KEYS:
                path = root / side_dir / record[key]
                _write(path, [_side_label(obj) for obj in _read(path)])
        _write(info, _batch_records(dataset, side, records))
    _write(root / "cooperative" / "data_info.json", pairs)
    shutil.rmtree(root / "cooperative" / "label")
    shutil.rmtree(root / "maps", ignore_errors=True)
    metadata = root / METADATA_FILE
    if metadata.is_file():
        _write(metadata, {**_read(metadata), "layout": DAIR_V2X_C})

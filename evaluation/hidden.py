"""A per-object check: an object the vehicle's own point cloud has no point on, and whether the
vehicle's output holds it all the same (from what the infrastructure sent).

``hidden_frames`` finds those frames from the data set alone: the object is in the cooperative
labels, within ``within_m`` of the vehicle's LiDAR, and no point of the vehicle's cloud lies inside
its box (both the labels and the cloud are in the vehicle LiDAR frame at the vehicle's time).
``detected`` says, of each such frame, whether the vehicle's per-frame records (its ``--dump``,
``PairRun.frames``) hold a detection of the object's class within ``GATE_M`` of it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenarios.dataset import VEHICLE, Dataset
from scenarios.geometry import inside_box

# BEV centre to centre, metres: a pedestrian is about 0.6 m across, so a detection this close is of
# it, and one of anything else (the bus beside it is 2.6 m wide) has its centre further away
GATE_M = 1.0


@dataclass(frozen=True)
class HiddenFrame:
    t_v: int               # the vehicle frame's point-cloud time, as the per-frame records name it
    box: np.ndarray        # (7,) the object's cooperative label, vehicle LiDAR frame


def hidden_frames(dataset: Dataset, sequence: str | None, track_id: str, within_m: float) -> list[HiddenFrame]:
    """The vehicle frames of ``sequence`` in which object ``track_id`` of the cooperative labels is
    within ``within_m`` of the vehicle and its cloud has no point inside the object's box."""
    out = []
    for frame in dataset.sequence_frames(VEHICLE, sequence):
        pair = dataset.pair_or_none(frame.frame_id)
        if pair is None:
            continue
        found = [o for o in dataset.cooperative_labels(pair).objects if o.track_id == track_id]
        if not found or np.hypot(*found[0].box[:2]) > within_m:
            continue
        if not dataset.has_points(frame):
            raise ValueError(f"vehicle frame {frame.frame_id} has no point cloud: generate the scene with its "
                             "clouds (V2X_SCENE_POINTCLOUDS=1) to find where the object is hidden")
        box = np.asarray(found[0].box, dtype=np.float64)
        if not inside_box(box, dataset.points(frame)).any():
            out.append(HiddenFrame(frame.pointcloud_timestamp, box))
    return out


def detected(hidden: list[HiddenFrame], records: list[dict], category: str) -> list[bool]:
    """Of each hidden frame, whether the vehicle's record of that frame has a ``category``
    detection within GATE_M of the object (BEV centres); a frame without a record counts as missed."""
    by_time = {r["t_v"]: r for r in records}
    out = []
    for h in hidden:
        record = by_time.get(h.t_v, {"detections": []})
        out.append(any(d["class"] == category and np.hypot(*(np.asarray(d["box"][:2]) - h.box[:2])) <= GATE_M
                       for d in record["detections"]))
    return out

"""What a vehicle frame is scored against, read from the data set only for scoring: the
cooperative labels at ``t_v`` and the vehicle's own (what its sensor has returns on), the
expert's (recorded) future trajectory and the future ground-truth boxes in the frame at ``t_v``,
and the map's drivable area, lanes and crosswalks."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.mapping import MapPerception
from scenarios.classes import CLASS_INDEX
from scenarios.dataset import VEHICLE, CooperativePair, Dataset
from scenarios.ego import EgoTrack
from scenarios.errors import DatasetError
from scenarios.geometry import VEHICLE_GRID, invert, transform_boxes, transform_points
from scenarios.labels import LabelSet
from scenarios.skips import COOPERATIVE, Skip, SkipLedger

from .mapping import rasterize_elements
from .planning import NUM_WAYPOINTS

STEP_S = 0.5


@dataclass(frozen=True)
class FrameTruth:
    boxes: np.ndarray               # (M, 7) cooperative labels, vehicle frame at t_v
    classes: np.ndarray             # (M,) indices into CLASSES
    track_ids: list
    own_boxes: np.ndarray | None    # (M', 7) the vehicle's own labels, vehicle frame at t_v; None: unreadable
    own_classes: np.ndarray | None
    expert: np.ndarray | None       # (10, 2) the recorded future, None where the sequence ends first
    future_boxes: list | None       # 10 x (M_k, 7) in the frame at t_v
    drivable: np.ndarray | None     # vehicle grid
    map_masks: dict | None          # {"lane", "crosswalk"} vehicle grid


class SequenceTruth:
    """``skips``: where a frame whose cooperative labels cannot be read is counted, that frame then
    having no truth (without one, such a frame raises its ``DatasetError``)."""

    def __init__(self, dataset: Dataset, sequence: str | None, skips: SkipLedger | None = None):
        self.dataset, self.skips = dataset, skips
        self.frames = dataset.sequence_frames(VEHICLE, sequence)
        self.track = EgoTrack.of(dataset, sequence)
        self.times_s = (self.track.timestamps_us - self.track.timestamps_us[0]) / 1e6 if self.frames else np.zeros(0)
        has_map = dataset.map_path_or_none(sequence) is not None
        self.hd_map = dataset.hd_map(sequence) if has_map else None
        self.map_truth = MapPerception(self.hd_map, VEHICLE_GRID, seed=0, noise_m=0.0) if has_map else None
        self._labels: dict[int, tuple] = {}
        self._last: tuple[int, FrameTruth | None] | None = None  # scoring and the video ask for a frame in turn

    def _labels_in_own_frame(self, k: int) -> tuple | None:
        if k not in self._labels:
            pair = self.dataset.pair_or_none(self.frames[k].frame_id)
            labels = None if pair is None else self._read(pair)
            if labels is None:
                self._labels[k] = None
            else:
                self._labels[k] = _arrays(labels)
        return self._labels[k]

    def _read(self, pair: CooperativePair) -> LabelSet | None:
        try:
            return self.dataset.cooperative_labels(pair)
        except DatasetError as e:
            if self.skips is None:
                raise
            self.skips.skip(COOPERATIVE, Skip.LABELS, e)
            return None

    def at(self, k: int) -> FrameTruth | None:
        if self._last is None or self._last[0] != k:
            self._last = (k, self._at(k))
        return self._last[1]

    def _at(self, k: int) -> FrameTruth | None:
        labels = self._labels_in_own_frame(k)
        if labels is None:
            return None
        T_now = self.track.T_veh_world[k]
        to_now = invert(T_now)
        expert = future = None
        targets = self.times_s[k] + STEP_S * np.arange(1, NUM_WAYPOINTS + 1)
        if len(self.times_s) and targets[-1] <= self.times_s[-1] + 0.05:
            positions = self.track.T_veh_world[:, :2, 3]
            world = np.column_stack([np.interp(targets, self.times_s, positions[:, 0]),
                                     np.interp(targets, self.times_s, positions[:, 1])])
            expert = transform_points(to_now, world)
            future = []
            for j in np.abs(self.times_s[None, :] - targets[:, None]).argmin(axis=1).tolist():
                later = self._labels_in_own_frame(j)
                boxes = later[0] if later is not None else np.zeros((0, 7))
                future.append(transform_boxes(to_now @ self.track.T_veh_world[j], boxes))
        own_boxes, own_classes = self._own_labels(k)
        drivable = masks = None
        if self.hd_map is not None:
            layers = self.hd_map.rasterize(to_now, VEHICLE_GRID)
            drivable = layers["drivable"]
            # lanes drawn as the predictions are; crosswalks straight from the map's polygons
            masks = {"lane": rasterize_elements(self.map_truth.perceive(T_now), VEHICLE_GRID)["lane"],
                     "crosswalk": layers["crosswalk"]}
        return FrameTruth(*labels, own_boxes, own_classes, expert, future, drivable, masks)

    def _own_labels(self, k: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Frame ``k``'s own labels, None where they cannot be read: only a control figure is
        scored against them, on the frames that have them."""
        try:
            labels = self.dataset.labels(self.frames[k])
        except DatasetError:
            return None, None
        return _arrays(labels)[:2]


def _arrays(labels: LabelSet) -> tuple[np.ndarray, np.ndarray, list]:
    """The boxes, class indices and track ids of the objects of the project's classes."""
    objects = [o for o in labels.objects if o.category is not None]
    return (np.array([o.box for o in objects]).reshape(-1, 7),
            np.array([CLASS_INDEX[o.category] for o in objects], np.int64), [o.track_id for o in objects])

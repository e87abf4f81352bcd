"""The ``emulated`` backend: a side's own labels turned into what a detector and tracker would
output, with a documented, seeded noise model. It is the only backend that reads labels, through
the loader it is built with.

Noise model (r = range from the sensor, R = the sensor's nominal range):
    detection probability  p_detect * (1 - 0.5 (r / R)^2) * (1 - 0.2 occluded_state)
    position noise         N(0, sigma_pos + 0.004 r) per axis, metres
    size noise             N(0, 3 %) relative;  heading noise N(0, 0.02 + 0.0005 r) rad
    score                  0.95 - 0.35 r / R - 0.08 occluded_state + N(0, 0.04), clipped
    false positives        Poisson(false_positives) per frame, cars at random places in range,
                           scores U(0.05, 0.45)
    tracking               an id per labelled track, re-drawn with probability id_switch per
                           frame (an id switch) or after a miss longer than 1.5 s; velocity from
                           an exponential filter over the noisy world positions (gain 0.3).
                           Objects whose label has no track id (DAIR-V2X-C's) are associated by
                           the multi-object tracker (models.tracker), as a detector without ids
                           is, and take its velocities; each of its tracks is shown under an id
                           of this backend's, re-drawn with probability id_switch per frame

``obstacles`` are the labels themselves: the data set labels what the side's sensor saw.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, ClassVar

import numpy as np

from scenarios.classes import CLASS_INDEX
from scenarios.dataset import INFRASTRUCTURE, VEHICLE
from scenarios.geometry import transform_points
from scenarios.labels import LabelSet

from ..detections import Detections
from ..tracker import MultiObjectTracker
from .base import PerceptionSource, SensorFrame


@dataclass(frozen=True)
class NoiseModel:
    nominal_range: float
    p_detect: float = 0.95
    sigma_pos: float = 0.08
    false_positives: float = 0.3
    id_switch: float = 0.003


VEHICLE_NOISE = NoiseModel(nominal_range=80.0)
INFRA_NOISE = NoiseModel(nominal_range=120.0, sigma_pos=0.06, false_positives=0.5)
NOISE = {VEHICLE: VEHICLE_NOISE, INFRASTRUCTURE: INFRA_NOISE}


@dataclass
class _Track:
    det_id: int
    world_xy: np.ndarray
    velocity: np.ndarray          # world frame
    last_us: int


@dataclass
class EmulatedPerception:
    reads_points: ClassVar[bool] = False   # it reads labels
    weights_stack: ClassVar[str] = "emulated"   # the modules downstream were trained on boxes
    noise: NoiseModel
    seed: int
    read_labels: Callable[[SensorFrame], LabelSet]   # the side's own labels of a frame
    rng: np.random.Generator = field(init=False, repr=False)
    tracks: dict[str, _Track] = field(init=False, default_factory=dict, repr=False)   # by label track id
    tracker: MultiObjectTracker = field(init=False, default_factory=MultiObjectTracker, repr=False)
    shown: dict[int, int] = field(init=False, default_factory=dict, repr=False)       # tracker id -> id shown
    next_id: int = field(init=False, default=1)
    counts: dict = field(init=False, default_factory=lambda: {"ids_from_labels": 0, "ids_from_tracker": 0})

    def __post_init__(self):
        self.rng = np.random.default_rng(self.seed)
        self._last: tuple[str, LabelSet] | None = None

    def labels(self, frame: SensorFrame) -> LabelSet:
        """A frame's labels, read once for its detections and its obstacles (none where they could not be read)."""
        if self._last is None or self._last[0] != frame.frame_id:
            self._last = (frame.frame_id, LabelSet(f"{frame.side} frame {frame.frame_id}", ()) if frame.blind
                          else self.read_labels(frame))
        return self._last[1]

    def read(self, frame: SensorFrame) -> SensorFrame:
        self.labels(frame)   # its sensor is the side's label file
        return frame

    def _new_id(self) -> int:
        self.next_id += 1
        return self.next_id - 1

    def perceive(self, frame: SensorFrame) -> Detections:
        if frame.blind:   # a sensor that gave nothing detects nothing, not even a false positive
            return Detections.empty()
        rng, noise = self.rng, self.noise
        objects = [o for o in self.labels(frame).objects if o.category is not None]
        boxes = np.array([o.box for o in objects]).reshape(-1, 7)
        occluded = np.array([o.occluded_state or 0 for o in objects], dtype=float)
        r = np.hypot(boxes[:, 0], boxes[:, 1])
        ratio = np.clip(r / noise.nominal_range, 0.0, 1.0)
        p = noise.p_detect * (1 - 0.5 * ratio ** 2) * (1 - 0.2 * occluded)
        detected = rng.random(len(objects)) < p
        noisy = boxes.copy()
        noisy[:, :2] += rng.normal(0.0, 1.0, (len(objects), 2)) * (noise.sigma_pos + 0.004 * r)[:, None]
        noisy[:, 2] += rng.normal(0.0, noise.sigma_pos, len(objects))
        noisy[:, 3:6] *= np.clip(1 + rng.normal(0.0, 0.03, (len(objects), 3)), 0.8, 1.2)
        noisy[:, 6] += rng.normal(0.0, 1.0, len(objects)) * (0.02 + 0.0005 * r)
        scores = np.clip(0.95 - 0.35 * ratio - 0.08 * occluded + rng.normal(0.0, 0.04, len(objects)), 0.05, 1.0)

        keep = np.flatnonzero(detected)
        world_xy = transform_points(frame.T_sensor_world, noisy[keep, :3])[:, :2]
        classes = np.array([CLASS_INDEX[objects[i].category] for i in keep], dtype=np.int64)
        unlabelled = np.array([not objects[i].track_id for i in keep], bool)
        by_tracker = iter(zip(*self._track(frame.t_us, world_xy[unlabelled], classes[unlabelled])))
        ids, velocities = [], []
        # a continued track draws for an id switch as a continued labelled one does: where the tracker
        # continues exactly the tracks the label ids would, a root without them draws the same noise
        for j, i in enumerate(keep):
            if unlabelled[j]:
                tracker_id, velocity, continued = next(by_tracker)
                if not continued or rng.random() < noise.id_switch:
                    self.shown[tracker_id] = self._new_id()
                ids.append(self.shown[tracker_id])
                velocities.append(velocity)
                continue
            label_track = objects[i].track_id
            track = self.tracks.get(label_track)
            stale = track is None or frame.t_us - track.last_us > 1_500_000 or rng.random() < noise.id_switch
            if stale:
                track = _Track(self._new_id(), world_xy[j], np.zeros(2), frame.t_us)
            else:
                dt = max((frame.t_us - track.last_us) / 1e6, 1e-3)
                measured = (world_xy[j] - track.world_xy) / dt
                track.velocity = 0.3 * measured + 0.7 * track.velocity
                track.world_xy, track.last_us = world_xy[j], frame.t_us
            self.tracks[label_track] = track
            ids.append(track.det_id)
            velocities.append(track.velocity)
        self.counts["ids_from_tracker"] += int(unlabelled.sum())
        self.counts["ids_from_labels"] += int((~unlabelled).sum())
        velocities = np.array(velocities).reshape(-1, 2) @ frame.T_sensor_world[:2, :2]  # world -> sensor axes
        real = Detections(noisy[keep], velocities, scores[keep], classes, np.array(ids, dtype=np.int64))
        return Detections.concatenate([real, self._false_positives()])

    def _track(self, t_us: int, world_xy: np.ndarray, classes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The tracker's ids and world velocities of detections without a label id, and whether
        each continues a track (a new one gets a new id shown)."""
        if len(world_xy) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0, bool)
        ids, velocities = self.tracker.update(t_us, world_xy, classes)
        continued = np.array([t in self.shown for t in ids.tolist()], bool)
        alive = set(self.tracker.ids.tolist())
        self.shown = {t: shown for t, shown in self.shown.items() if t in alive}
        return ids, velocities, continued

    def obstacles(self, frame: SensorFrame) -> np.ndarray:
        """The labels are what the side's sensor sees (its visibility is in the data set)."""
        return self.labels(frame).boxes()

    def summary(self) -> dict:
        return {"backend": "emulated", **self.counts}

    def _false_positives(self) -> Detections:
        n = int(self.rng.poisson(self.noise.false_positives))
        if n == 0:
            return Detections.empty()
        rng, reach = self.rng, self.noise.nominal_range * 0.7
        angle, dist = rng.uniform(-np.pi, np.pi, n), reach * np.sqrt(rng.random(n))
        boxes = np.column_stack([dist * np.cos(angle), dist * np.sin(angle), np.full(n, -1.0),
                                 rng.normal(4.4, 0.3, n), rng.normal(1.8, 0.1, n), rng.normal(1.5, 0.1, n),
                                 rng.uniform(-np.pi, np.pi, n)])
        return Detections(boxes, np.zeros((n, 2)), rng.uniform(0.05, 0.45, n),
                          np.full(n, CLASS_INDEX["car"], dtype=np.int64),
                          np.array([self._new_id() for _ in range(n)], dtype=np.int64))


BACKEND = EmulatedPerception   # what build gives: the registry reads its class attributes


def build(source: PerceptionSource, arg: str | None) -> EmulatedPerception:
    if arg:
        raise ValueError(f"the emulated backend takes no argument, got {arg!r}")
    dataset, side = source.dataset, source.side
    return EmulatedPerception(NOISE[side], source.seed, lambda f: dataset.labels(dataset.frame(side, f.frame_id)))

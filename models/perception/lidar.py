"""The ``lidar`` backend: a learned BEV detector on the frame's point cloud, then the tracker.

Per frame: the cloud (``SensorFrame.cloud()``: the frame's PCD file, or a cloud given in memory)
as a raster over the side's grid (``models.lidar.raster``), the detector's output maps
(``models.lidar.detector``), their peaks as boxes (``models.lidar.heads``), and the multi-object
tracker (``models.tracker``) for ids and velocities. Each detection carries the BEV feature at
its peak (``Detections.features``), which its agent query is made of. ``obstacles`` are the
groups of returns above the ground in the same raster, detected or not. The stages apart
(``BevStages``): ``features`` (read, raster, backbone) and ``detect`` (heads, decode, tracker),
which feature fusion runs on the map ``fuse_features`` made (the detector's learned fusion);
``occupancy`` is P0 of the features, from the detector's occupancy head. Nothing here reads a label.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import ClassVar

import numpy as np

from scenarios.dataset import BEV_GRIDS
from scenarios.geometry import BevGrid, transform_points, wrap_angle

from ..detections import Detections
from ..lidar.detector import FEATURES, STACK, BevDetector, fusion_context
from ..lidar.heads import centre_confidence, decode
from ..lidar.occupancy import p0_map
from ..lidar.raster import RASTERS, RasterGrid, ground_height, obstacles, rasterize
from ..tracker import MultiObjectTracker
from .base import BevFeatures, PerceptionSource, SensorFrame

STAGES = ("read", "raster", "network", "decode", "tracker")   # of perceive, timed per frame


@dataclass(frozen=True)
class _Seen:
    """The last frame this backend rasterised, its features once the backbone ran on it, and their
    P0 once asked for."""

    frame_id: str
    raster_map: np.ndarray
    ground_z: float
    features: BevFeatures | None = None
    p0: np.ndarray | None = None


@dataclass
class LidarPerception:
    raster: RasterGrid
    detector: BevDetector
    tracker: MultiObjectTracker = field(default_factory=MultiObjectTracker)
    counts: dict = field(default_factory=lambda: {"frames": 0, "points": 0, "detections": 0, "headings_flipped": 0})
    reads_points: ClassVar[bool] = True   # its detections come from the frame's cloud
    weights_stack: ClassVar[str] = STACK   # the detector, and the modules trained on its detections and features
    feature_channels: ClassVar[int] = FEATURES

    def __post_init__(self):
        self._last: _Seen | None = None
        self._last_heads: tuple[np.ndarray, np.ndarray] | None = None   # (features, their heads)
        self.stage_ms: dict[str, float] = {}   # the last frame's, by STAGES (bench/detector.py reads them)

    def read(self, frame: SensorFrame) -> SensorFrame:
        return frame.with_cloud()

    def perceive(self, frame: SensorFrame) -> Detections:
        return self.detect(frame, self.features(frame))

    def features(self, frame: SensorFrame) -> BevFeatures:
        """The backbone's ``(FEATURES, R, C)`` features of the frame over ``raster.output``, run once
        per frame (perceive, feature fusion and obstacles of one frame share it)."""
        seen = self._seen(frame)
        if seen.features is None:
            started = time.perf_counter()
            seen = self._last = replace(seen, features=BevFeatures(self.detector.features(seen.raster_map),
                                                                   seen.ground_z))
            self.stage_ms["network"] = (time.perf_counter() - started) * 1e3
        return seen.features

    def detect(self, frame: SensorFrame, features: BevFeatures) -> Detections:
        """The heads on ``features`` (the frame's own, or feature fusion's fused map over the same
        grid), their peaks as boxes on ``features.ground_z``, tracked; each detection with the
        feature at its peak."""
        laps = [time.perf_counter()]
        heads = self._heads(features)
        laps.append(time.perf_counter())
        peaks = decode(heads, self.raster, features.ground_z)
        laps.append(time.perf_counter())
        boxes, velocities, ids, flipped = track_along_motion(self.tracker, peaks.boxes, peaks.classes,
                                                             frame.T_sensor_world, frame.t_us)
        laps.append(time.perf_counter())
        self.stage_ms["network"] = self.stage_ms.get("network", 0.0) + (laps[1] - laps[0]) * 1e3
        self.stage_ms.update(decode=(laps[2] - laps[1]) * 1e3, tracker=(laps[3] - laps[2]) * 1e3)
        self.counts["frames"] += 1
        self.counts["detections"] += len(peaks)
        self.counts["headings_flipped"] += flipped
        at_peaks = np.ascontiguousarray(features.features[:, peaks.cells[:, 0], peaks.cells[:, 1]].T, np.float32)
        return Detections(boxes, velocities, peaks.scores, peaks.classes, ids, at_peaks)

    def fuse_features(self, own: BevFeatures, warped: np.ndarray, coverage: np.ndarray, T_inf_veh: np.ndarray,
                      age_s: float) -> BevFeatures:
        """The detector's learned fusion (``BevDetector.fuse``), on the vehicle's ground."""
        context = fusion_context(T_inf_veh, age_s)
        return replace(own, features=self.detector.fuse(own.features, warped, coverage, context))

    def confidence(self, features: BevFeatures) -> np.ndarray:
        return centre_confidence(self._heads(features))

    def _heads(self, features: BevFeatures) -> np.ndarray:
        """The heads' maps of ``features``, run once for the last map they were run on (the
        detections and where2comm's confidence of one frame share them)."""
        if self._last_heads is None or self._last_heads[0] is not features.features:
            self._last_heads = (features.features, self.detector.heads(features.features))
        return self._last_heads[1]

    def occupancy(self, features: BevFeatures, grid: BevGrid) -> np.ndarray:
        """P0 of ``features`` (the frame's own, or a fused map over the same grid) over ``grid``, the
        side's occupancy grid in the same frame (``models.lidar.occupancy``)."""
        return p0_map(self.detector.occupancy(features.features), self.raster, grid)

    def p0(self, frame: SensorFrame) -> np.ndarray:
        """Made once per frame: the vehicle's own occupancy and late fusion's share it."""
        features = self.features(frame)
        if self._last.p0 is None:
            self._last = replace(self._last, p0=self.occupancy(features, BEV_GRIDS[frame.side]))
        return self._last.p0

    def obstacles(self, frame: SensorFrame) -> np.ndarray:
        seen = self._seen(frame)
        return obstacles(seen.raster_map, self.raster, seen.ground_z)

    def feature_grid(self, side: str) -> BevGrid:
        return RASTERS[side].output

    def _seen(self, frame: SensorFrame) -> _Seen:
        """The frame's raster and ground, made once: its cloud read, its stages timed from here."""
        if self._last is None or self._last.frame_id != frame.frame_id:
            laps = [time.perf_counter()]
            points = frame.cloud()
            laps.append(time.perf_counter())
            ground = ground_height(points)
            self._last = _Seen(frame.frame_id, rasterize(points, self.raster, ground), ground)
            laps.append(time.perf_counter())
            self.stage_ms = {stage: (b - a) * 1e3 for stage, a, b in zip(STAGES, laps, laps[1:])}
            self.counts["points"] += len(points)
        return self._last

    def summary(self) -> dict:
        return {"backend": "lidar", **self.counts}

    # what the perception cache (models.perception.cache) keys and resumes it by
    def fingerprint(self) -> str:
        return self.detector.fingerprint

    def state(self) -> dict[str, np.ndarray]:
        return {**{f"tracker/{k}": v for k, v in self.tracker.state().items()},
                **{f"counts/{k}": np.array(v) for k, v in self.counts.items()}}

    def restore(self, state: dict[str, np.ndarray]) -> None:
        self.tracker.restore({k.partition("/")[2]: v for k, v in state.items() if k.startswith("tracker/")})
        self.counts = {k.partition("/")[2]: int(v) for k, v in state.items() if k.startswith("counts/")}


MIN_HEADING_SPEED = 1.0   # m/s: a track moving at least this fast goes where its box points


def heading_along_motion(boxes: np.ndarray, velocities: np.ndarray,
                         min_speed: float = MIN_HEADING_SPEED) -> tuple[np.ndarray, int]:
    """The boxes with each heading turned by 180 degrees where it points against its track's
    motion (AB3DMOT's orientation correction): a box's outline says its axis, not which way along
    it the object faces, and the detector's heading flips; how many were turned."""
    speed = np.hypot(velocities[:, 0], velocities[:, 1])
    against = np.cos(np.arctan2(velocities[:, 1], velocities[:, 0]) - boxes[:, 6]) < 0
    flip = (speed >= min_speed) & against
    if not flip.any():
        return boxes, 0
    boxes = boxes.copy()
    boxes[flip, 6] = wrap_angle(boxes[flip, 6] + np.pi)
    return boxes, int(flip.sum())


def track_along_motion(tracker: MultiObjectTracker, boxes: np.ndarray, classes: np.ndarray,
                       T_sensor_world: np.ndarray, t_us: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """One frame's decoded boxes (sensor frame) through ``tracker`` (world frame, frames in time
    order): the boxes with their headings turned along their tracks' motion
    (``heading_along_motion``), their sensor-frame velocities, track ids, and how many were turned.
    The held-out evaluation of the detector (``training.detector.evaluation``) scores the same."""
    world_xy = transform_points(T_sensor_world, boxes[:, :3])[:, :2]
    ids, world_velocity = tracker.update(t_us, world_xy, classes)
    velocities = world_velocity @ T_sensor_world[:2, :2]
    turned, flipped = heading_along_motion(boxes, velocities)
    return turned, velocities, ids, flipped


BACKEND = LidarPerception   # what build gives: the registry reads its class attributes


def build(source: PerceptionSource, arg: str | None) -> LidarPerception:
    if arg:
        raise ValueError(f"the lidar backend takes no argument, got {arg!r}")
    raster = RASTERS[source.side]
    return LidarPerception(raster, BevDetector.load(raster))

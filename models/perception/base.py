"""What every perception backend takes and gives.

A backend sees only what a sensor has: ``SensorFrame`` (the frame's point-cloud and image
paths, or a cloud already in memory, such as early fusion's merged one; the sensor's world pose,
which it may use for odometry-aided tracking; and the capture time). It never sees labels,
the other side's data (but for a cloud merged with it) or future frames; ``emulated`` reads its
side's labels through a loader of its own.

    perceive(frame) -> Detections   tracked 3-D detections in the sensor frame, frames in time
                                    order (tracking carries over)
    obstacles(frame) -> (M, 7)      boxes the sensor got returns from, whether or not they were
                                    detected: the ego's free space (the vehicle's plausibility
                                    check) is what lies in front of them; called after perceive
                                    for the same frame
    summary() -> dict               what the run's report says of the backend: ``backend`` and
                                    what it counted
    reads_points: bool              a class attribute: whether its detections come from the
                                    frame's cloud (``SensorFrame.cloud()``). Early fusion sends
                                    the raw cloud from a unit whose backend reads points, and a
                                    vehicle merges a unit's cloud into its own only when its
                                    backend reads points (else the map rendered from detections)
    weights_stack: str              a class attribute: the weights folder (``models.learned.weights``)
                                    of the modules trained on what it gives, which the nodes load

A backend's module names its class ``BACKEND``, so that these are read before one is built
(``registry.backend_class``).

A backend that also says what its output depends on beside the frames (``fingerprint()``) and
gives and takes what it carries from frame to frame (``state()``, ``restore(state)``) can run
behind the perception cache (``cache.CachedPerception``, ``--perception-cache``).

A backend with a learned BEV detector also exposes its two stages (``BevStages``), which feature
fusion runs apart: the backbone's features of a frame, and tracked detections of given features
(the frame's own, or those fused with a unit's), and P0 of given features (its occupancy head);
``perceive`` is features then detect.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, ClassVar, Protocol, runtime_checkable

import numpy as np

from protocol.process import Console
from scenarios.dataset import Dataset, SideFrame
from scenarios.errors import DatasetError
from scenarios.geometry import BevGrid
from scenarios.pcd import read_pcd
from scenarios.skips import Skip, SkipLedger

from ..detections import Detections


class PerceptionError(ValueError):
    """A ``--perception`` value that names no usable backend."""


@dataclass(frozen=True)
class SensorFrame:
    side: str
    frame_id: str
    T_sensor_world: np.ndarray
    t_us: int
    pointcloud_path: Path | None = None
    image_path: Path | None = None
    points: np.ndarray | None = None   # (N, 4) x y z intensity in the sensor frame, instead of the file
    blind: bool = False                # what its backend perceives it from could not be read: it saw nothing

    def cloud(self) -> np.ndarray:
        """The frame's points, ``(N, 4)`` float32 ``x y z intensity`` (0-255) in the sensor frame: the
        cloud given, else the file read (a missing or malformed one is a ``DatasetError`` naming it)."""
        if self.points is not None:
            return self.points
        if self.pointcloud_path is None:
            raise DatasetError(f"{self.side} frame {self.frame_id}", None, "no point cloud")
        return read_pcd(self.pointcloud_path)

    def with_cloud(self) -> "SensorFrame":
        """The frame with its cloud in memory, read once for every stage that reads it (a missing or
        malformed file is a ``DatasetError`` naming it)."""
        return self if self.points is not None else replace(self, points=self.cloud())

    def seeing_nothing(self) -> "SensorFrame":
        """The frame as a sensor that gave nothing (its file could not be read): ``blind``, an empty cloud."""
        return replace(self, points=np.zeros((0, 4), np.float32), blind=True)

    @classmethod
    def of(cls, dataset: Dataset, frame: SideFrame) -> "SensorFrame":
        """A data-set frame as its sensors give it (the files may not exist)."""
        image = dataset.side_path(frame, frame.image_path) if frame.image_path else None
        return cls(frame.side, frame.frame_id, dataset.calibration(frame).T_sensor_world, frame.pointcloud_timestamp,
                   dataset.side_path(frame, frame.pointcloud_path), image)


class Perception(Protocol):
    reads_points: ClassVar[bool]
    weights_stack: ClassVar[str]

    def read(self, frame: SensorFrame) -> SensorFrame:
        """The frame with what the backend perceives it from in memory (its cloud, its labels), read
        once for every stage; a missing or unreadable file is a ``DatasetError`` naming it, and a
        node then perceives ``frame.seeing_nothing()`` instead."""
        ...

    def perceive(self, frame: SensorFrame) -> Detections: ...

    def obstacles(self, frame: SensorFrame) -> np.ndarray: ...

    def summary(self) -> dict: ...


def read_sensor(perception: Perception, frame: SensorFrame, skips: SkipLedger | None) -> SensorFrame:
    """``perception.read(frame)``; where its file cannot be read, the frame as a sensor that saw
    nothing, counted on ``skips`` under its side (without ``skips``, the ``DatasetError``)."""
    try:
        return perception.read(frame)
    except DatasetError as e:
        if skips is None:
            raise
        skips.skip(frame.side, Skip.SENSOR, e)
        return frame.seeing_nothing()


@dataclass(frozen=True)
class BevFeatures:
    """What a detector's backbone made of one frame: ``(C, rows, cols)`` float32 features over
    its side's output grid, and the frame's ground height in the sensor frame (the heights the
    heads decode are above it)."""

    features: np.ndarray
    ground_z: float


@runtime_checkable
class BevStages(Perception, Protocol):
    """A backend whose detections are decoded from a BEV feature map, its stages apart:
    ``perceive(frame)`` is ``detect(frame, features(frame))``."""

    feature_channels: ClassVar[int]   # C of every side's features

    def features(self, frame: SensorFrame) -> BevFeatures:
        """The backbone's features of the frame (computed once per frame)."""
        ...

    def detect(self, frame: SensorFrame, features: BevFeatures) -> Detections:
        """Tracked detections of ``features``, over this backend's side's grid, for ``frame``
        (frames in time order, as perceive)."""
        ...

    def feature_grid(self, side: str) -> BevGrid:
        """The grid the features of a frame of ``side`` lie over (each cell's value at its centre)."""
        ...

    def fuse_features(self, own: BevFeatures, warped: np.ndarray, coverage: np.ndarray, T_inf_veh: np.ndarray,
                      age_s: float) -> BevFeatures:
        """Feature fusion's fused map: the vehicle's ``own`` features and a unit's map ``warped``
        into its grid (``models.fusion.warp_features_to_vehicle``), ``coverage`` ``(rows, cols)``
        where that map has the unit's cells, ``T_inf_veh`` its pose chain and ``age_s`` its age."""
        ...

    def confidence(self, features: BevFeatures) -> np.ndarray:
        """``(rows, cols)``: how sure the heads are, per cell of ``features``, that an object's
        centre is there (the largest class heat, in [0, 1]): Where2comm's confidence map."""
        ...

    def occupancy(self, features: BevFeatures, grid: BevGrid) -> np.ndarray:
        """P0, the occupancy probability now, of ``features`` (this backend's side's grid) over
        ``grid`` (the side's occupancy grid, same frame)."""
        ...

    def p0(self, frame: SensorFrame) -> np.ndarray:
        """P0 of the frame's own features over its side's BEV grid (``scenarios.dataset.BEV_GRIDS``),
        after ``perceive`` of the same frame."""
        ...


@dataclass(frozen=True)
class PerceptionSource:
    """What a backend is built from: the run's data set (for ``emulated``'s labels and the frames'
    paths), the side it perceives, the run's seed and scene, and where it tells the operator of
    a problem once."""

    dataset: Dataset
    side: str
    seed: int
    scene: str
    say: Callable[[str], None] = Console("perception").say

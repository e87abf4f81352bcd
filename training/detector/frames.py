"""What the detector trains and is evaluated on: the sample frames of each kind (a side's own,
``MERGED``, ``FUSED``) of each training source, rasterised, with their labels."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from models.fusion_modes.early import crop_to_grid, merge_clouds, unit_cloud
from models.lidar.raster import RASTERS, ground_height, rasterize
from models.perception import SensorFrame
from scenarios.classes import CLASS_INDEX
from scenarios.dataset import INFRASTRUCTURE, VEHICLE, Dataset
from scenarios.geometry import INFRA_GRID, transform_points
from scenarios.labels import LabelSet
from scenarios.resolve import resolve_scene
from training.samples import FromSource, TraceSource

from .gradient_mask import seen

FRAME_STRIDE = 2           # frames between samples of one side (neighbouring frames are much alike)
MERGED = "merged"   # early fusion's input: the vehicle's cloud with its paired unit's moved in
FUSED = "fused"     # feature fusion's: the vehicle's features with its paired unit's warped in


@dataclass
class Frames:
    """Sample frames of one kind (a side's own, ``MERGED`` or ``FUSED``) of one sequence, in time
    order: rasters as uint8 (their channels lie in [0, 1]) over the grid of ``side``, the ground of
    each, each frame's labelled boxes and classes in that side's sensor frame, and the sensor's
    world pose and capture time (what the tracker of the held-out evaluation needs). ``FUSED``
    frames also hold the paired unit's raster (over its own grid), ``T_inf_veh`` and which sensor
    saw each labelled object (``seen_by``)."""

    kind: str
    side: str
    rasters: list[np.ndarray] = field(default_factory=list)
    grounds: list[float] = field(default_factory=list)
    boxes: list[np.ndarray] = field(default_factory=list)
    classes: list[np.ndarray] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)   # T_sensor_world
    t_us: list[int] = field(default_factory=list)
    unit_rasters: list[np.ndarray] = field(default_factory=list)
    T_inf_veh: list[np.ndarray] = field(default_factory=list)
    seen_by: list[np.ndarray] = field(default_factory=list)   # (N, 2) bool: the vehicle's cloud, the unit's

    def __len__(self) -> int:
        return len(self.rasters)

    def add(self, points: np.ndarray, labels: LabelSet, sensor: SensorFrame) -> None:
        ground = ground_height(points)
        known = [o for o in labels.objects if o.category in CLASS_INDEX]
        self.rasters.append(_raster(points, self.side, ground))
        self.grounds.append(ground)
        self.poses.append(sensor.T_sensor_world)
        self.t_us.append(sensor.t_us)
        self.boxes.append(np.array([o.box for o in known], np.float64).reshape(-1, 7))
        self.classes.append(np.array([CLASS_INDEX[o.category] for o in known], np.int64))

    def add_unit(self, points: np.ndarray, T_inf_veh: np.ndarray, own_points: np.ndarray) -> None:
        """The unit's cloud of the frame added last (whose own cloud was ``own_points``), as its
        backbone sees it."""
        self.unit_rasters.append(_raster(points, INFRASTRUCTURE, ground_height(points)))
        self.T_inf_veh.append(T_inf_veh)
        boxes = self.boxes[-1]
        self.seen_by.append(np.stack([seen(boxes, own_points), seen(boxes, transform_points(T_inf_veh, points[:, :3]))],
                                     axis=1).reshape(-1, 2))



def _raster(points: np.ndarray, side: str, ground: float) -> np.ndarray:
    return np.round(rasterize(points, RASTERS[side], ground) * 255).astype(np.uint8)


def side_frames(dataset: Dataset, sequence: str | None, side: str, stride: int = FRAME_STRIDE) -> Frames:
    """A side's own frames, labelled with its own labels (what its sensor has returns on)."""
    out = Frames(side, side)
    for frame in dataset.sequence_frames(side, sequence)[::stride]:
        out.add(dataset.points(frame), dataset.labels(frame), SensorFrame.of(dataset, frame))
    return out


def cooperative_frames(dataset: Dataset, sequence: str | None, kind: str, stride: int = FRAME_STRIDE) -> Frames:
    """Each vehicle frame with its paired unit's, labelled with the cooperative labels (what either
    sensor has returns on): ``MERGED``, the clouds merged as early fusion merges them (the unit's
    cropped as it sends it, moved in through the pair's pose chain); ``FUSED``, the vehicle's cloud
    with the unit's whole one beside it, whose features the network warps in itself."""
    out = Frames(kind, VEHICLE)
    for pair in dataset.sequence_pairs(sequence)[::stride]:
        theirs = dataset.points(dataset.frame(INFRASTRUCTURE, pair.infrastructure_frame))
        T_inf_veh = dataset.pose_chain(pair).T_inf_veh
        ours = dataset.frame(VEHICLE, pair.vehicle_frame)
        points = dataset.points(ours)
        if kind == MERGED:
            points = merge_clouds(points, [unit_cloud(crop_to_grid(theirs, INFRA_GRID), T_inf_veh)])
        out.add(points, dataset.cooperative_labels(pair), SensorFrame.of(dataset, ours))
        if kind == FUSED:
            out.add_unit(theirs, T_inf_veh, points)
    return out


@dataclass
class SceneFrames(FromSource):
    """The sample frames of one training source (a built-in scene at a training seed, or a data-set
    root's sequence): each side's own, the merged and the fused ones."""

    source: TraceSource
    sides: list[Frames]


def scene_frames(source: TraceSource) -> SceneFrames:
    """A source's frames with their point clouds; a built-in scene is generated with them (or taken
    from the scene cache)."""
    resolved = resolve_scene(source.value, pointclouds=True)
    dataset = resolved.open()
    sequence = resolved.sequence
    return SceneFrames(source, [side_frames(dataset, sequence, VEHICLE), side_frames(dataset, sequence, INFRASTRUCTURE),
                                *(cooperative_frames(dataset, sequence, kind) for kind in (MERGED, FUSED))])

"""What the detector trains and is evaluated on: the sample frames of each kind (a side's own,
``MERGED``, ``FUSED``) of each training source, rasterised, with their labels. The cooperative
kinds pair each vehicle frame with a unit frame as old as the run's are (``LATENCY_FRAMES``, as
univ2x's fusion trains), compensated as the vehicle compensates it."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from models.detections import Detections
from models.fusion_modes.early import crop_to_grid, merge_clouds, unit_cloud
from models.lidar.raster import RASTERS, ground_height, rasterize
from models.perception import SensorFrame
from scenarios.classes import CLASS_INDEX
from scenarios.dataset import INFRASTRUCTURE, VEHICLE, CooperativePair, Dataset, SideFrame
from scenarios.geometry import INFRA_GRID, PoseHistory, invert, transform_points
from scenarios.labels import LabelSet
from scenarios.resolve import resolve_scene
from training.samples import FromSource, TraceSource

from .gradient_mask import seen

FRAME_STRIDE = 2           # frames between samples of one side (neighbouring frames are much alike)
LATENCY_FRAMES = (0, 1, 2, 3, 4, 5)   # unit frames older than the pair's: the run's ages (2 Hz, the newest fused)
MERGED = "merged"   # early fusion's input: the vehicle's cloud with its paired unit's moved in
FUSED = "fused"     # feature fusion's: the vehicle's features with its paired unit's warped in


@dataclass
class Frames:
    """Sample frames of one kind (a side's own, ``MERGED`` or ``FUSED``) of one sequence, in time
    order: rasters as uint8 (their channels lie in [0, 1]) over the grid of ``side``, the ground of
    each, each frame's labelled boxes and classes in that side's sensor frame, and the sensor's
    world pose and capture time (what the tracker of the held-out evaluation needs); the
    cooperative kinds the age of their unit frame. ``FUSED`` frames also hold the unit's raster
    (over its own grid), ``T_inf_veh`` and which sensor saw each labelled object (``seen_by``)."""

    kind: str
    side: str
    rasters: list[np.ndarray] = field(default_factory=list)
    grounds: list[float] = field(default_factory=list)
    boxes: list[np.ndarray] = field(default_factory=list)
    classes: list[np.ndarray] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)   # T_sensor_world
    t_us: list[int] = field(default_factory=list)
    ages_s: list[float] = field(default_factory=list)   # of the unit's frame, at the vehicle's capture
    unit_rasters: list[np.ndarray] = field(default_factory=list)
    T_inf_veh: list[np.ndarray] = field(default_factory=list)
    seen_by: list[np.ndarray] = field(default_factory=list)   # (N, 2) bool: the vehicle's cloud, the unit's

    def __len__(self) -> int:
        return len(self.rasters)

    def add(self, points: np.ndarray, labels: LabelSet, sensor: SensorFrame, age_s: float = 0.0) -> None:
        ground = ground_height(points)
        known = [o for o in labels.objects if o.category in CLASS_INDEX]
        self.rasters.append(_raster(points, self.side, ground))
        self.grounds.append(ground)
        self.poses.append(sensor.T_sensor_world)
        self.t_us.append(sensor.t_us)
        self.ages_s.append(age_s)
        self.boxes.append(np.array([o.box for o in known], np.float64).reshape(-1, 7))
        self.classes.append(np.array([CLASS_INDEX[o.category] for o in known], np.int64))

    def add_unit(self, points: np.ndarray, T_inf_veh: np.ndarray, own_points: np.ndarray,
                 at_t_v: np.ndarray) -> None:
        """The unit's cloud of the frame added last (whose own cloud was ``own_points``), as its
        backbone sees it; ``at_t_v`` the same cloud in the vehicle's frame compensated to its
        time (``unit_cloud``), which says which labelled objects the unit saw."""
        self.unit_rasters.append(_raster(points, INFRASTRUCTURE, ground_height(points)))
        self.T_inf_veh.append(T_inf_veh)
        boxes = self.boxes[-1]
        self.seen_by.append(np.stack([seen(boxes, own_points), seen(boxes, at_t_v)], axis=1).reshape(-1, 2))



def _raster(points: np.ndarray, side: str, ground: float) -> np.ndarray:
    return np.round(rasterize(points, RASTERS[side], ground) * 255).astype(np.uint8)


def side_frames(dataset: Dataset, sequence: str | None, side: str, stride: int = FRAME_STRIDE) -> Frames:
    """A side's own frames, labelled with its own labels (what its sensor has returns on)."""
    out = Frames(side, side)
    for frame in dataset.sequence_frames(side, sequence)[::stride]:
        out.add(dataset.points(frame), dataset.labels(frame), SensorFrame.of(dataset, frame))
    return out


def cooperative_frames(dataset: Dataset, sequence: str | None, kind: str, stride: int = FRAME_STRIDE) -> Frames:
    """Each vehicle frame with a unit frame ``LATENCY_FRAMES`` older than its paired one (in
    turn), labelled with the cooperative labels (what either sensor has returns on): ``MERGED``,
    the clouds merged as early fusion merges them (the unit's cropped as it sends it, its moving
    labelled objects' returns moved to the vehicle's time, as the vehicle moves its tracks', and
    into the vehicle's frame through the pose chain, without its returns off the ego then and
    now); ``FUSED``, the vehicle's cloud with the unit's whole one beside it, whose features the
    network warps in itself."""
    out = Frames(kind, VEHICLE)
    own_frames = dataset.sequence_frames(VEHICLE, sequence)
    poses = PoseHistory(keep_us=own_frames[-1].pointcloud_timestamp - own_frames[0].pointcloud_timestamp)
    for frame in own_frames:
        poses.add(frame.pointcloud_timestamp, dataset.calibration(frame).T_sensor_world)
    for i, pair in enumerate(dataset.sequence_pairs(sequence)[::stride]):
        aged, unit, tracked = aged_unit(dataset, pair, LATENCY_FRAMES[i % len(LATENCY_FRAMES)])
        theirs = dataset.points(unit)
        T_inf_veh = dataset.pose_chain(aged).T_inf_veh
        own = dataset.frame(VEHICLE, pair.vehicle_frame)
        ours = SensorFrame.of(dataset, own)
        age_s = (ours.t_us - unit.pointcloud_timestamp) / 1e6
        at_t_v = unit_cloud(crop_to_grid(theirs, INFRA_GRID), T_inf_veh, tracked, age_s,
                            poses.seen_from(unit.pointcloud_timestamp, ours.T_sensor_world))
        points = dataset.points(own)
        if kind == MERGED:
            points = merge_clouds(points, [at_t_v])
        out.add(points, dataset.cooperative_labels(pair), ours, age_s)
        if kind == FUSED:
            out.add_unit(theirs, T_inf_veh, points, at_t_v)
    return out


def aged_unit(dataset: Dataset, pair: CooperativePair, lag: int) -> tuple[CooperativePair, SideFrame, Detections]:
    """The pair with its unit frame ``lag`` frames older (the oldest there is, where fewer), that
    frame, and its labelled objects as the unit's tracks: boxes in its frame, velocities from the
    frame before (0 for an object new there, as a new track's)."""
    paired = dataset.frame(INFRASTRUCTURE, pair.infrastructure_frame)
    frames = sorted(dataset.sequence_frames(INFRASTRUCTURE, paired.sequence), key=lambda f: f.pointcloud_timestamp)
    j = max(frames.index(paired) - lag, 0)
    unit = frames[j]
    known = [o for o in dataset.labels(unit).objects if o.category in CLASS_INDEX]
    boxes = np.array([o.box for o in known], np.float64).reshape(-1, 7)
    velocities = np.zeros((len(known), 2))
    if j > 0:
        before = frames[j - 1]
        T_now_before = invert(dataset.calibration(unit).T_sensor_world) @ dataset.calibration(before).T_sensor_world
        dt_s = (unit.pointcloud_timestamp - before.pointcloud_timestamp) / 1e6
        was = {o.track_id: transform_points(T_now_before, np.array([o.box[:3]]))[0, :2]
               for o in dataset.labels(before).objects if o.track_id is not None}
        for k, o in enumerate(known):
            if o.track_id in was and dt_s > 0:
                velocities[k] = (boxes[k, :2] - was[o.track_id]) / dt_s
    tracked = Detections(boxes, velocities, np.ones(len(known)), np.array([CLASS_INDEX[o.category] for o in known],
                                                                          np.int64), np.arange(len(known)))
    return replace(pair, infrastructure_frame=unit.frame_id), unit, tracked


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

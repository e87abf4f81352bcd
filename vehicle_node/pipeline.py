"""One vehicle frame: own perception, then (with infrastructure data) the fusion its mode's
fuser does (``models.fusion_modes``), then planning; timed per stage (``STAGES``).

A unit's frame that carries no channel (a budget or the link's corruption left it nothing) is
no unit's view: the vehicle fuses what the others sent, or drives on its own perception.
"""
from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from models.detections import Detections
from models.fusion import MIN_FUSED_SCORE
from models.fusion_modes import STAGES, Fused, Stopwatch, UnitView, VehicleSide, mode, occupancy_of
from models.fusion_modes.placement import Placement
from models.fusion_modes.trust import Trust, guarded, most
from models.learned.occupancy import LearnedOccupancy
from models.learned.planner import LearnedPlanner
from models.learned.weights import weights_dir
from models.mapping import MAPPING_REACH_M, POLYLINE_POINTS, MapElements, MapPerception
from models.perception import Perception, SensorFrame, read_sensor
from models.planner import HISTORY_FRAMES
from scenarios.geometry import VEHICLE_GRID, PoseHistory
from scenarios.maps import HDMap
from scenarios.skips import SkipLedger

POSE_HISTORY_US = 3_000_000   # the ego's poses kept: a unit's frame older than this is fused at its oldest

__all__ = ["STAGES", "FrameResult", "FusedScene", "UnitView", "VehiclePipeline"]


@dataclass(frozen=True)
class FusedScene:
    """What fusion gives the planner (and the metrics) in one vehicle frame."""

    own: Detections                  # the vehicle's own perception, vehicle frame at t_v
    detections: Detections           # after fusion
    from_infra: np.ndarray           # (N,) bool: detections the vehicle had not seen itself
    lanes: MapElements
    occupancy: np.ndarray            # fused P(t_v), vehicle grid
    infra_cells_seen_free: int = 0   # infrastructure-occupied cells the ego's own sensor sees empty
    unit_trust: dict[str, Trust] = field(default_factory=dict)   # by unit, for its frame's age
    unit_placement: dict[str, Placement] = field(default_factory=dict)   # by unit, its pose's correction


@dataclass(frozen=True, kw_only=True)
class FrameResult(FusedScene):
    """A whole vehicle frame: the fused scene, its plan and what each stage took."""

    plan: np.ndarray                 # (10, 2) waypoints, vehicle frame
    stage_ms: dict[str, float]


@dataclass
class VehiclePipeline:
    fusion: str                      # the fusion mode's name
    hd_map: HDMap | None
    seed: int
    perception: Perception           # the vehicle's own, in its LiDAR frame
    # the mode's second instance of the vehicle's backend, run on the fused input (FusionMode.union_perception)
    union_perception: Perception | None = None
    flow: bool = True                # latency compensation, every mode's (off: --no-flow)
    rotation_aware: bool = True      # univ2x rotation-aware query transform (off: --no-rotation-aware)
    fusion_mlp: bool = False         # univ2x learned agent fusion of matched pairs (on: --fusion-mlp)
    age_trust: bool = True           # units' frames trusted by their age (off: --no-age-trust)
    pose_correction: bool = True     # units' pose errors estimated and corrected (off: --no-pose-correction)
    perception_name: str = ""        # its --perception value, for what the console says
    poses: PoseHistory = field(default_factory=lambda: PoseHistory(POSE_HISTORY_US))   # the ego's, by time

    def __post_init__(self):
        self.mapper = (MapPerception(self.hd_map, VEHICLE_GRID, self.seed + 1, reach_m=MAPPING_REACH_M)
                       if self.hd_map else None)
        self.weights = weights_dir(self.perception.weights_stack)
        self.occupancy = LearnedOccupancy.load(self.weights, self.perception)
        self.fuser = mode(self.fusion).fuser(VehicleSide(
            perception=self.perception, occupancy=self.occupancy, weights=self.weights,
            union_perception=self.union_perception, flow=self.flow, rotation_aware=self.rotation_aware,
            fusion_mlp=self.fusion_mlp, age_trust=self.age_trust, pose_correction=self.pose_correction,
            perception_name=self.perception_name))

    @functools.cached_property
    def planner(self) -> LearnedPlanner:  # loaded when first planned with: training fuses without one
        return LearnedPlanner.load(self.hd_map, VEHICLE_GRID, self.weights)

    def sensor(self, frame: SensorFrame, skips: SkipLedger) -> SensorFrame:
        """The frame as the vehicle's detectors get it, what its backend perceives it from read once;
        one that cannot be read is a sensor that saw nothing (``read_sensor``: no detections of the
        vehicle's own that frame; what the units sent is fused)."""
        return read_sensor(self.perception, frame, skips)

    def step(self, sensor: SensorFrame, command: str, units: Sequence[UnitView] = ()) -> FrameResult:
        clock = Stopwatch()
        scene = self.fuse(sensor, units, clock)
        past = slice(-HISTORY_FRAMES, None)
        plan = self.planner.plan(np.stack(self.poses.poses[past]), np.array(self.poses.times[past]),
                                 command, scene.occupancy, scene.detections, scene.lanes)
        clock.lap("plan")
        return FrameResult(**{f.name: getattr(scene, f.name) for f in fields(scene)}, plan=plan, stage_ms=clock.ms)

    def fuse(self, sensor: SensorFrame, units: Sequence[UnitView] = (), clock: Stopwatch | None = None) -> FusedScene:
        """Own perception, then the mode's fusion with every unit's frame, sequentially in the
        units' order (frames in time order: tracking, the id handover and the ego's pose history
        carry over)."""
        clock = clock or Stopwatch()
        self.poses.add(sensor.t_us, sensor.T_sensor_world)
        if self.union_perception is not None:  # read once, for both detectors
            sensor = sensor.with_cloud()
        own = self.perception.perceive(sensor)
        lanes = self.mapper.perceive(sensor.T_sensor_world) if self.mapper else \
            MapElements(np.zeros((0, POLYLINE_POINTS, 2), np.float32), np.zeros(0, np.uint8))
        occupancy = occupancy_of(self.occupancy, own, self.perception, sensor)
        clock.lap("perception")
        units = sorted((unit.with_ego_at_capture(self.poses, sensor.T_sensor_world) for unit in units
                        if unit.frame.channels()), key=lambda unit: unit.sender)
        placed = {unit.sender: self.fuser.placement(sensor, own, unit) for unit in units}
        units = [unit.placed(placed[unit.sender]) for unit in units]
        clock.lap("sync")   # the units' placement: where each frame is, before any mode synchronises it
        fused = self.fuser.fuse(sensor, Fused(own, None, lanes, occupancy), units, clock)
        detections, from_infra = fused.detections, fused.from_infra
        if from_infra is None:  # a mode that keeps the vehicle's ids for what it saw itself
            own_ids = set(own.track_ids.tolist())
            from_infra = np.array([t not in own_ids for t in detections.track_ids.tolist()], bool).reshape(-1)
        # the freshest unit's trust bounds the scene's: the fused rows do not say which unit each came from
        unit_trust = {unit.sender: self.fuser.trust(sensor, unit) for unit in units}
        detections, fused_occupancy = guarded(detections, from_infra, fused.occupancy, own, occupancy,
                                              most(unit_trust.values()))
        keep = detections.scores >= MIN_FUSED_SCORE  # the filter every mode ends with (models.fusion.confident)
        return FusedScene(own, detections.subset(keep), from_infra[keep], fused.lanes, fused_occupancy,
                          fused.seen_free_cells, unit_trust, placed)

"""One vehicle frame: own perception, then (with infrastructure data) the fusion its mode
names, then planning; timed per stage.

    univ2x  the learned modules: temporal sync (queries along their flow, reference points along
            the velocity they then decode to; P0 + dt P1), spatial sync (rotation-aware query
            transform, reference points through T_inf_veh), ego removal, Hungarian matching and
            the fusion MLP, lane queries decoded in the vehicle frame and fused, occupancy
            max-fusion
    late    the infrastructure's boxes as captured, spatial sync, ego removal, Hungarian
            (matched keep the vehicle's box, the rest join with a lowered score)
    early   a unit's raw point cloud through T_inf_veh into the vehicle frame, merged with the
            vehicle's own cloud, and the vehicle's detector (a second instance of its backend)
            run on the union; a unit's feature map warped into the vehicle grid, fused cell by
            cell with the map of what the vehicle detected, and decoded into detections
    feature a unit's detector backbone features (F-Cooper's, the paper's BEV feature baseline)
            warped into the vehicle's grid through T_inf_veh as captured (no latency
            compensation), max-fused with the vehicle's own backbone features, decoded by the same
            heads on the vehicle's ground (a second instance of its backend, for its tracker)
    none    the vehicle's own perception only

Several roadside units are fused sequentially, in the order of their ids: each unit's frame,
synchronised to ``t_v`` on its own (its flow over its own latency, its own pose chain, the ego
removed from it), is fused into the scene the units before it left, as if that scene were the
vehicle's own perception. Sequential rather than joint because the fusion modules are pairwise
(the fusion MLP was trained on one vehicle and one unit), and because fusing each unit into what
is already fused matches two units' views of one object to each other, so an object seen by both
is one object; the order is fixed so that a run decides the same whatever order frames arrived in.
"""
from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace

import numpy as np

from models import bev_features
from models.detections import Detections
from models.fusion import (MIN_FUSED_SCORE, TrackHandover, clear_ego_cells, fuse_agents, fuse_features, fuse_lanes,
                           fuse_occupancy, in_ego_region, match, remove_ego, spatial_sync, warp_features_to_vehicle,
                           warp_to_vehicle)
from models.learned.occupancy import LearnedOccupancy
from models.learned.planner import LearnedPlanner
from models.learned.queries import QueryModules
from models.learned.weights import weights_dir
from models.mapping import MAPPING_REACH_M, POLYLINE_POINTS, MapElements, MapPerception
from models.perception import BevFeatures, Perception, SensorFrame
from models.planner import HISTORY_FRAMES
from protocol.messages import Fusion, HybridFrame
from scenarios.dataset import INFRASTRUCTURE, VEHICLE
from scenarios.geometry import INFRA_GRID, VEHICLE_GRID, transform_points
from scenarios.maps import HDMap

from .plausibility import down_weight_seen_free

STAGES = ("perception", "sync", "match", "fuse", "occupancy", "plan")  # match: univ2x's, the others' is in fuse


def merge_clouds(own: np.ndarray, units: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """The vehicle's ``(N, 4)`` cloud and each unit's ``(cloud, T_inf_veh)``, moved into the
    vehicle frame, as one float32 cloud ``x y z intensity``. A unit's cloud goes as it was
    captured (a point has no flow to move it by), and without its returns off the ego itself,
    as late fusion leaves out the unit's box of the ego."""
    parts = [np.asarray(own, np.float32)]
    for cloud, T_inf_veh in units:
        moved = np.array(cloud, np.float32)
        moved[:, :3] = transform_points(T_inf_veh, cloud[:, :3])
        parts.append(moved[~in_ego_region(moved[:, :2])])
    return np.concatenate(parts)


@dataclass(frozen=True)
class UnitView:
    """One roadside unit's frame as a vehicle frame uses it, with the unit's pose chain to the
    vehicle at ``t_v``."""

    frame: HybridFrame
    T_inf_veh: np.ndarray

    @property
    def sender(self) -> str:
        return self.frame.sender


@dataclass(frozen=True)
class FusedScene:
    """What fusion gives the planner (and the metrics) in one vehicle frame."""

    own: Detections                  # the vehicle's own perception, vehicle frame at t_v
    detections: Detections           # after fusion
    from_infra: np.ndarray           # (N,) bool: detections the vehicle had not seen itself
    lanes: MapElements
    occupancy: np.ndarray            # fused P(t_v), vehicle grid
    infra_cells_seen_free: int = 0   # infrastructure-occupied cells the ego's own sensor sees empty


@dataclass(frozen=True)
class _Fused:
    """What a fusion mode makes of the vehicle's own perception and one infrastructure frame."""

    detections: Detections
    from_infra: np.ndarray | None    # None: told apart by the vehicle's own track ids
    lanes: MapElements
    occupancy: np.ndarray
    seen_free_cells: int = 0


@dataclass(frozen=True, kw_only=True)
class FrameResult(FusedScene):
    """A whole vehicle frame: the fused scene, its plan and what each stage took."""

    plan: np.ndarray                 # (10, 2) waypoints, vehicle frame
    stage_ms: dict[str, float]


class _Stopwatch:
    def __init__(self):
        self.ms: dict[str, float] = {}
        self._last = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.ms[stage] = self.ms.get(stage, 0.0) + (now - self._last) * 1e3
        self._last = now


@dataclass(frozen=True)
class _AgentsSoFar:
    """univ2x's agents while the units are fused in one after another: the rows so far, their
    queries and reference points (the next unit fuses into these), which of them only a unit
    saw, and each row's track of every source (None: the vehicle)."""

    detections: Detections
    queries: np.ndarray
    refs: np.ndarray
    from_infra: np.ndarray
    tracks: dict


@dataclass
class VehiclePipeline:
    fusion: Fusion
    hd_map: HDMap | None
    seed: int
    perception: Perception           # the vehicle's own, in its LiDAR frame
    # early fusion with a backend that reads points: another instance of it, run on the vehicle's
    # cloud merged with the units' (its tracker sees each merged frame once, the own-only ones never);
    # feature fusion: another instance of the BEV detector, whose heads and tracker read the fused features
    union_perception: Perception | None = None
    flow: bool = True                # univ2x latency compensation (off: --no-flow)
    rotation_aware: bool = True      # univ2x rotation-aware query transform (off: --no-rotation-aware)
    history: list = field(default_factory=list)   # (t_us, T_veh_world) of past frames
    next_id: int = field(default=2_000_000)        # ids of detections only early fusion's decoder made

    def __post_init__(self):
        self.mapper = (MapPerception(self.hd_map, VEHICLE_GRID, self.seed + 1, reach_m=MAPPING_REACH_M)
                       if self.hd_map else None)
        self.weights = weights_dir(self.perception.weights_stack)
        self.occupancy = LearnedOccupancy.load(self.weights, self.perception)
        self.queries = QueryModules.load(self.weights) if self.fusion == Fusion.UNIV2X else None
        self.handover = TrackHandover()

    @functools.cached_property
    def planner(self) -> LearnedPlanner:  # loaded when first planned with: training fuses without one
        return LearnedPlanner.load(self.hd_map, VEHICLE_GRID, self.weights)

    def step(self, sensor: SensorFrame, command: str, units: Sequence[UnitView] = ()) -> FrameResult:
        clock = _Stopwatch()
        scene = self.fuse(sensor, units, clock)
        self.history = (self.history + [(sensor.t_us, sensor.T_sensor_world)])[-HISTORY_FRAMES:]
        plan = self.planner.plan(np.stack([T for _, T in self.history]), np.array([t for t, _ in self.history]),
                                 command, scene.occupancy, scene.detections, scene.lanes)
        clock.lap("plan")
        return FrameResult(**{f.name: getattr(scene, f.name) for f in fields(scene)}, plan=plan, stage_ms=clock.ms)

    def fuse(self, sensor: SensorFrame, units: Sequence[UnitView] = (), clock: _Stopwatch | None = None) -> FusedScene:
        """Own perception, then the fusion of the mode with every unit's frame, sequentially in
        the units' order (frames in time order: tracking and the id handover carry over)."""
        clock = clock or _Stopwatch()
        if self.union_perception is not None and sensor.points is None:  # read once, for both detectors
            sensor = replace(sensor, points=sensor.cloud())
        own = self.perception.perceive(sensor)
        lanes = self.mapper.perceive(sensor.T_sensor_world) if self.mapper else \
            MapElements(np.zeros((0, POLYLINE_POINTS, 2), np.float32), np.zeros(0, np.uint8))
        occupancy = self._occupancy(own, self.perception, sensor)
        clock.lap("perception")
        alone = _Fused(own, None, lanes, occupancy)
        units = sorted(units, key=lambda unit: unit.sender)
        if units and self.fusion != Fusion.NONE:
            fused = self._FUSERS[self.fusion](self, sensor, alone, units, clock)
        elif self.fusion == Fusion.UNIV2X:  # no infrastructure frame: the ids the handover showed still stay
            fused = replace(alone, detections=self._own_only(own), from_infra=np.zeros(len(own), bool))
        else:
            fused = alone
        detections, from_infra = fused.detections, fused.from_infra
        if from_infra is None:  # late and early fusion keep the vehicle's ids for what it saw itself
            own_ids = set(own.track_ids.tolist())
            from_infra = np.array([t not in own_ids for t in detections.track_ids.tolist()], bool).reshape(-1)
        keep = detections.scores >= MIN_FUSED_SCORE  # the filter every mode ends with (models.fusion.confident)
        return FusedScene(own, detections.subset(keep), from_infra[keep], fused.lanes, fused.occupancy,
                          fused.seen_free_cells)

    def _dt_s(self, sensor: SensorFrame, unit: UnitView) -> float:
        """How far a unit's frame is synchronised forward: its own latency (0 without the flow)."""
        return (sensor.t_us - unit.frame.t_i) / 1e6 if self.flow else 0.0

    def _fuse_univ2x(self, sensor: SensorFrame, alone: _Fused, units: list[UnitView], clock: _Stopwatch) -> _Fused:
        detections, from_infra = self._univ2x_agents(sensor, alone.detections, units, clock)
        lanes = alone.lanes
        for unit in units:
            if unit.frame.lanes is not None:
                lanes = fuse_lanes(lanes, self._infra_lanes(unit.frame, unit.T_inf_veh))
        clock.lap("fuse")
        occupancy, seen_free_cells = alone.occupancy, 0
        for unit in units:
            if unit.frame.occupancy is not None:
                warped = warp_to_vehicle(unit.frame.occupancy.at(self._dt_s(sensor, unit)), unit.T_inf_veh,
                                         INFRA_GRID, VEHICLE_GRID)
                warped, seen_free = down_weight_seen_free(clear_ego_cells(warped, VEHICLE_GRID),
                                                          self.perception.obstacles(sensor), VEHICLE_GRID)
                occupancy, seen_free_cells = fuse_occupancy(occupancy, warped), seen_free_cells + seen_free
        clock.lap("occupancy")
        return _Fused(detections, from_infra, lanes, occupancy, seen_free_cells)

    def _fuse_late(self, sensor: SensorFrame, alone: _Fused, units: list[UnitView], clock: _Stopwatch) -> _Fused:
        detections = alone.detections
        for unit in units:
            detections = fuse_agents(detections, self._late_agents(unit.frame, unit.T_inf_veh), Fusion.LATE)
        clock.lap("fuse")
        occupancy = self._occupancy(detections, self.perception, sensor)   # boxes alone crossed the wire
        clock.lap("occupancy")
        return replace(alone, detections=detections, occupancy=occupancy)

    def _fuse_early(self, sensor: SensorFrame, alone: _Fused, units: list[UnitView], clock: _Stopwatch) -> _Fused:
        own = detected = alone.detections
        clouds = [(unit.frame.points.cloud(), unit.T_inf_veh) for unit in units if unit.frame.points is not None]
        perceived = (self.perception, sensor)   # what the occupancy's P0 is read from
        if clouds:
            if self.union_perception is None:  # the vehicle's intake refuses such frames before they get here
                raise ValueError("early fusion of point clouds needs a perception backend that reads points")
            merged = merge_clouds(sensor.cloud(), clouds)
            clock.lap("sync")
            perceived = (self.union_perception, replace(sensor, points=merged))
            detected = self.union_perception.perceive(perceived[1])
            clock.lap("perception")
        maps = [unit for unit in units if unit.frame.features is not None]
        if maps or not clouds:  # (no unit sent either: the vehicle's own map, decoded as with one)
            detected = self._fuse_maps(detected, maps, clock)
        detections = self._with_own_ids(detected, own)
        clock.lap("fuse")
        occupancy = self._occupancy(detections, *perceived)
        clock.lap("occupancy")
        return replace(alone, detections=detections, occupancy=occupancy)

    def _fuse_feature(self, sensor: SensorFrame, alone: _Fused, units: list[UnitView], clock: _Stopwatch) -> _Fused:
        sent = [unit for unit in units if unit.frame.bev_features is not None]
        if not sent:
            return alone
        own = self.perception.features(sensor)   # already run, for the vehicle's own detections
        unit_grid, own_grid = (self.perception.feature_grid(side) for side in (INFRASTRUCTURE, VEHICLE))
        warped = [warp_features_to_vehicle(unit.frame.bev_features.values("features"), unit.T_inf_veh, unit_grid,
                                           own_grid) for unit in sent]
        clock.lap("sync")
        fused = replace(own, features=functools.reduce(fuse_features, warped, own.features))
        clock.lap("fuse")
        detected = self.union_perception.detect(sensor, fused)
        clock.lap("perception")
        detections = self._with_own_ids(detected, alone.detections)
        clock.lap("fuse")
        occupancy = self._occupancy(detections, self.union_perception, sensor, fused)
        clock.lap("occupancy")
        return replace(alone, detections=detections, occupancy=occupancy)

    def _occupancy(self, detections: Detections, perception: Perception, sensor: SensorFrame,
                   features: BevFeatures | None = None) -> np.ndarray:
        """The vehicle's P0 of ``detections``. Where the occupancy heads take P0 (``takes_p0``), it is
        the detector's occupancy head's of ``features``, by default of ``perception``'s own of
        ``sensor`` (``p0``: the perception cache keeps it)."""
        p0 = None
        if self.occupancy.takes_p0:
            p0 = perception.p0(sensor) if features is None else perception.occupancy(features, VEHICLE_GRID)
        return self.occupancy.occupancy_now(detections, VEHICLE_GRID, p0)

    def _with_own_ids(self, detected: Detections, own: Detections) -> Detections:
        """``detected`` under the vehicle's own track ids where an object is one it tracks itself
        (matched to its own detections), and ids of their own (from ``next_id``) for the rest."""
        ids = np.full(len(detected), -1, np.int64)
        for d, o in match(detected, own):
            ids[d] = own.track_ids[o]
        fresh = ids < 0
        ids[fresh] = np.arange(self.next_id, self.next_id + fresh.sum())
        self.next_id += int(fresh.sum())
        return replace(detected, track_ids=ids)

    _FUSERS = {Fusion.UNIV2X: _fuse_univ2x, Fusion.LATE: _fuse_late, Fusion.EARLY: _fuse_early,
               Fusion.FEATURE: _fuse_feature}

    @staticmethod
    def _fuse_maps(detected: Detections, units: list[UnitView], clock: _Stopwatch) -> Detections:
        """Early fusion of feature maps: the map rendered from what the vehicle detected, each
        unit's warped into the vehicle grid and fused cell by cell into it, decoded."""
        fused_map = bev_features.render(detected, VEHICLE_GRID)
        clock.lap("perception")
        for unit in units:
            warped = warp_to_vehicle(unit.frame.features.features, unit.T_inf_veh, INFRA_GRID, VEHICLE_GRID,
                                     nearest=True)
            theirs = bev_features.to_frame(warped, unit.T_inf_veh)
            theirs[..., bev_features.HEAT] = clear_ego_cells(theirs[..., bev_features.HEAT], VEHICLE_GRID)
            fused_map = bev_features.fuse(fused_map, theirs)
        clock.lap("sync")
        return bev_features.decode(fused_map, VEHICLE_GRID)

    @staticmethod
    def _late_agents(infra: HybridFrame, T_inf_veh: np.ndarray) -> Detections:
        """The infrastructure's boxes in the vehicle frame, as they were captured, the ego removed."""
        if infra.boxes is None:
            return Detections.empty()
        b = infra.boxes
        agents = Detections(b.boxes.astype(np.float64), np.zeros((len(b.boxes), 2)), b.scores.astype(np.float64),
                            b.classes.astype(np.int64), b.track_ids.astype(np.int64))
        return remove_ego(spatial_sync(agents, T_inf_veh))

    def _univ2x_agents(self, sensor: SensorFrame, own: Detections, units: list[UnitView],
                       clock: _Stopwatch) -> tuple[Detections, np.ndarray]:
        """Every unit's agent queries, each synchronised to the vehicle at ``t_v`` on its own, fused
        one unit after the other into the vehicle's own queries; with which of the fused the vehicle
        had no match for. Each row carries the track it holds of every source (the vehicle, each
        unit; -1 for none), from which the handover gives it its id."""
        queries, refs = self.queries.encode_agents(own)
        clock.lap("perception")  # a learned detector's head puts out its queries itself
        fused = _AgentsSoFar(own, queries, refs, np.zeros(len(own), bool), {None: own.track_ids.astype(np.int64)})
        for unit in units:
            fused = self._univ2x_unit(sensor, fused, unit, clock)
        vehicle_ids = fused.tracks.pop(None)
        current = fused.detections
        return Detections(current.boxes, current.velocities, current.scores, current.classes,
                          self.handover.ids(vehicle_ids, fused.tracks)), fused.from_infra

    def _univ2x_unit(self, sensor: SensorFrame, current: _AgentsSoFar, unit: UnitView,
                     clock: _Stopwatch) -> _AgentsSoFar:
        """One unit's agent queries synchronised to ``t_v`` and fused into ``current``'s."""
        agents = unit.frame.agents
        if agents is None or agents.rows == 0:
            return replace(current, tracks={**current.tracks, unit.sender: np.full(len(current.queries), -1, np.int64)})
        dt_s = self._dt_s(sensor, unit)
        q, ref = agents.values("queries"), agents.ref_points
        flow = agents.values("flow")
        if agents.flow_coefficients is not None:
            flow = self.queries.flow_basis.flow(agents.values("flow_coefficients"))
        if dt_s:  # a frame sent without its flow (a tight budget) still has its reference points moved
            if flow is not None:
                q = q + np.float32(dt_s) * flow
            ref = self.queries.moved_ref_points(ref, q, dt_s)
        if self.rotation_aware:
            q = self.queries.rotate_agents(q, unit.T_inf_veh[:3, :3])
        ref = transform_points(unit.T_inf_veh, ref.astype(np.float64)).astype(np.float32)
        away = ~in_ego_region(ref[:, :2])  # the unit's view of the ego itself
        clock.lap("sync")
        # the rows of ``current`` go in under their row numbers, so that each fused row says which it was
        out = self.queries.fuse_agent_queries(current.queries, current.refs, np.arange(len(current.queries)), q[away],
                                              ref[away], agents.track_ids[away], matched=lambda: clock.lap("match"))
        row = np.where(out.from_infra, -1, out.track_ids)
        # what this unit did not see stays as it was, not as its query decodes
        alone = (out.infra_ids < 0) & ~out.from_infra
        detections = out.detections.with_rows(alone, current.detections.subset(row[alone]))

        def of_row(values: np.ndarray, fill) -> np.ndarray:   # each fused row's value in ``current``, or fill
            return np.append(values, fill)[np.where(row >= 0, row, len(values))]

        tracks = {source: of_row(ids, -1) for source, ids in current.tracks.items()}
        tracks[unit.sender] = out.infra_ids.astype(np.int64)
        return _AgentsSoFar(detections, out.queries, out.ref_points, of_row(current.from_infra, True), tracks)

    def _own_only(self, own: Detections) -> Detections:
        """The vehicle's own detections under the ids the handover has shown them with."""
        ids = self.handover.ids(own.track_ids, np.full(len(own), -1, np.int64))
        return Detections(own.boxes, own.velocities, own.scores, own.classes, ids)

    def _infra_lanes(self, infra: HybridFrame, T_inf_veh: np.ndarray) -> MapElements:
        """The infrastructure's lane queries decoded in the vehicle frame."""
        q = infra.lanes.values("queries")
        if self.rotation_aware:
            q = self.queries.rotate_lanes(q, T_inf_veh[:3, :3])
        ref = transform_points(T_inf_veh, infra.lanes.ref_points.astype(np.float64))
        return self.queries.decode_lanes(q, ref)

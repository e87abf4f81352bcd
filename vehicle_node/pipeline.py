"""One vehicle frame: own perception, then (with infrastructure data) the fusion its mode
names, then planning; timed per stage.

    univ2x  the learned modules: temporal sync (queries along their flow, reference points along
            the velocity they then decode to; P0 + dt P1), spatial sync (rotation-aware query
            transform, reference points through T_inf_veh), ego removal, Hungarian matching and
            the fusion MLP, lane queries decoded in the vehicle frame and fused, occupancy
            max-fusion
    late    the infrastructure's boxes as captured, spatial sync, ego removal, Hungarian
            (matched keep the vehicle's box, the rest join with a lowered score)
    early   the infrastructure's feature map warped into the vehicle grid, fused cell by cell
            with the vehicle's own, and decoded into detections
    none    the vehicle's own perception only
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field, fields, replace

import numpy as np

from models import bev_features
from models.detections import Detections
from models.fusion import (MIN_FUSED_SCORE, TrackHandover, clear_ego_cells, fuse_agents, fuse_lanes, fuse_occupancy,
                           in_ego_region, match, remove_ego, spatial_sync, warp_to_vehicle)
from models.learned.occupancy import LearnedOccupancy
from models.learned.planner import LearnedPlanner
from models.learned.queries import QueryModules
from models.mapping import MAPPING_REACH_M, POLYLINE_POINTS, MapElements, MapPerception
from models.perception import Perception, SensorFrame
from models.planner import HISTORY_FRAMES
from protocol.messages import Fusion, HybridFrame
from scenarios.geometry import INFRA_GRID, VEHICLE_GRID, transform_points
from scenarios.maps import HDMap

from .plausibility import down_weight_seen_free

STAGES = ("perception", "sync", "match", "fuse", "occupancy", "plan")  # match: univ2x's, the others' is in fuse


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


@dataclass
class VehiclePipeline:
    fusion: Fusion
    hd_map: HDMap | None
    seed: int
    perception: Perception           # the vehicle's own, in its LiDAR frame
    flow: bool = True                # univ2x latency compensation (off: --no-flow)
    rotation_aware: bool = True      # univ2x rotation-aware query transform (off: --no-rotation-aware)
    history: list = field(default_factory=list)   # (t_us, T_veh_world) of past frames
    next_id: int = field(default=2_000_000)        # ids of detections only early fusion's decoder made

    def __post_init__(self):
        self.mapper = (MapPerception(self.hd_map, VEHICLE_GRID, self.seed + 1, reach_m=MAPPING_REACH_M)
                       if self.hd_map else None)
        self.occupancy = LearnedOccupancy.load()
        self.queries = QueryModules.load() if self.fusion == Fusion.UNIV2X else None
        self.handover = TrackHandover()

    @functools.cached_property
    def planner(self) -> LearnedPlanner:  # loaded when first planned with: training fuses without one
        return LearnedPlanner.load(self.hd_map, VEHICLE_GRID)

    def step(self, sensor: SensorFrame, command: str, infra: HybridFrame | None,
             T_inf_veh: np.ndarray | None) -> FrameResult:
        clock = _Stopwatch()
        scene = self.fuse(sensor, infra, T_inf_veh, clock)
        self.history = (self.history + [(sensor.t_us, sensor.T_sensor_world)])[-HISTORY_FRAMES:]
        plan = self.planner.plan(np.stack([T for _, T in self.history]), np.array([t for t, _ in self.history]),
                                 command, scene.occupancy, scene.detections, scene.lanes)
        clock.lap("plan")
        return FrameResult(**{f.name: getattr(scene, f.name) for f in fields(scene)}, plan=plan, stage_ms=clock.ms)

    def fuse(self, sensor: SensorFrame, infra: HybridFrame | None, T_inf_veh: np.ndarray | None,
             clock: _Stopwatch | None = None) -> FusedScene:
        """Own perception, then the fusion of the mode (frames in time order: tracking and the
        id handover carry over)."""
        clock = clock or _Stopwatch()
        own = self.perception.perceive(sensor)
        lanes = self.mapper.perceive(sensor.T_sensor_world) if self.mapper else \
            MapElements(np.zeros((0, POLYLINE_POINTS, 2), np.float32), np.zeros(0, np.uint8))
        occupancy, _ = self.occupancy.occupancy_maps(own, VEHICLE_GRID)
        clock.lap("perception")
        alone = _Fused(own, None, lanes, occupancy)
        if infra is not None and self.fusion != Fusion.NONE:
            dt_s = (sensor.t_us - infra.t_i) / 1e6 if self.flow else 0.0
            fused = self._FUSERS[self.fusion](self, sensor, alone, infra, T_inf_veh, dt_s, clock)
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

    def _fuse_univ2x(self, sensor: SensorFrame, alone: _Fused, infra: HybridFrame, T_inf_veh: np.ndarray,
                     dt_s: float, clock: _Stopwatch) -> _Fused:
        detections, from_infra = self._univ2x_agents(alone.detections, infra, dt_s, T_inf_veh, clock)
        lanes = alone.lanes if infra.lanes is None else fuse_lanes(alone.lanes, self._infra_lanes(infra, T_inf_veh))
        clock.lap("fuse")
        occupancy, seen_free_cells = alone.occupancy, 0
        if infra.occupancy is not None:
            warped = warp_to_vehicle(infra.occupancy.at(dt_s), T_inf_veh, INFRA_GRID, VEHICLE_GRID)
            warped, seen_free_cells = down_weight_seen_free(clear_ego_cells(warped, VEHICLE_GRID),
                                                            self.perception.obstacles(sensor), VEHICLE_GRID)
            occupancy = fuse_occupancy(occupancy, warped)
        clock.lap("occupancy")
        return _Fused(detections, from_infra, lanes, occupancy, seen_free_cells)

    def _fuse_late(self, sensor: SensorFrame, alone: _Fused, infra: HybridFrame, T_inf_veh: np.ndarray,
                   dt_s: float, clock: _Stopwatch) -> _Fused:
        detections = fuse_agents(alone.detections, self._late_agents(infra, T_inf_veh), Fusion.LATE)
        clock.lap("fuse")
        occupancy, _ = self.occupancy.occupancy_maps(detections, VEHICLE_GRID)
        clock.lap("occupancy")
        return replace(alone, detections=detections, occupancy=occupancy)

    def _fuse_early(self, sensor: SensorFrame, alone: _Fused, infra: HybridFrame, T_inf_veh: np.ndarray,
                    dt_s: float, clock: _Stopwatch) -> _Fused:
        own = alone.detections
        mine = bev_features.render(own, VEHICLE_GRID)
        clock.lap("perception")
        fused_map = mine
        if infra.features is not None:
            warped = warp_to_vehicle(infra.features.features, T_inf_veh, INFRA_GRID, VEHICLE_GRID, nearest=True)
            theirs = bev_features.to_frame(warped, T_inf_veh)
            theirs[..., bev_features.HEAT] = clear_ego_cells(theirs[..., bev_features.HEAT], VEHICLE_GRID)
            fused_map = bev_features.fuse(mine, theirs)
        clock.lap("sync")
        decoded = bev_features.decode(fused_map, VEHICLE_GRID)
        # keep the vehicle's own track ids where a decoded object is one it tracks
        ids = np.full(len(decoded), -1, np.int64)
        for d, o in match(decoded, own):
            ids[d] = own.track_ids[o]
        fresh = ids < 0
        ids[fresh] = np.arange(self.next_id, self.next_id + fresh.sum())
        self.next_id += int(fresh.sum())
        detections = Detections(decoded.boxes, decoded.velocities, decoded.scores, decoded.classes, ids)
        clock.lap("fuse")
        occupancy, _ = self.occupancy.occupancy_maps(detections, VEHICLE_GRID)
        clock.lap("occupancy")
        return replace(alone, detections=detections, occupancy=occupancy)

    _FUSERS = {Fusion.UNIV2X: _fuse_univ2x, Fusion.LATE: _fuse_late, Fusion.EARLY: _fuse_early}

    @staticmethod
    def _late_agents(infra: HybridFrame, T_inf_veh: np.ndarray) -> Detections:
        """The infrastructure's boxes in the vehicle frame, as they were captured, the ego removed."""
        if infra.boxes is None:
            return Detections.empty()
        b = infra.boxes
        agents = Detections(b.boxes.astype(np.float64), np.zeros((len(b.boxes), 2)), b.scores.astype(np.float64),
                            b.classes.astype(np.int64), b.track_ids.astype(np.int64))
        return remove_ego(spatial_sync(agents, T_inf_veh))

    def _univ2x_agents(self, own: Detections, infra: HybridFrame, dt_s: float, T_inf_veh: np.ndarray,
                       clock: _Stopwatch) -> tuple[Detections, np.ndarray]:
        """The infrastructure's agent queries synchronised to the vehicle at ``t_v`` and fused with
        its own; with which of the fused the vehicle had no match for."""
        own_q, own_ref = self.queries.encode_agents(own)
        clock.lap("perception")  # a learned detector's head puts out its queries itself
        if infra.agents is None or infra.agents.rows == 0:
            return self._own_only(own), np.zeros(len(own), bool)
        q, ref = infra.agents.values("queries"), infra.agents.ref_points
        flow = infra.agents.values("flow")
        if infra.agents.flow_coefficients is not None:
            flow = self.queries.flow_basis.flow(infra.agents.values("flow_coefficients"))
        if dt_s:  # a frame sent without its flow (a tight budget) still has its reference points moved
            if flow is not None:
                q = q + np.float32(dt_s) * flow
            ref = self.queries.moved_ref_points(ref, q, dt_s)
        if self.rotation_aware:
            q = self.queries.rotate_agents(q, T_inf_veh[:3, :3])
        ref = transform_points(T_inf_veh, ref.astype(np.float64)).astype(np.float32)
        away = ~in_ego_region(ref[:, :2])  # the infrastructure's view of the ego itself
        clock.lap("sync")
        out = self.queries.fuse_agent_queries(own_q, own_ref, own.track_ids, q[away], ref[away],
                                              infra.agents.track_ids[away], matched=lambda: clock.lap("match"))
        vehicle_ids = np.where(out.from_infra, -1, out.track_ids)
        # what only the vehicle saw stays as it perceived it, not as its query decodes
        alone = (out.infra_ids < 0) & ~out.from_infra
        row_of = {t: r for r, t in enumerate(own.track_ids.tolist())}
        rows = np.array([row_of[t] for t in vehicle_ids[alone].tolist()], np.int64)
        fused = out.detections.with_rows(alone, own.subset(rows))
        return Detections(fused.boxes, fused.velocities, fused.scores, fused.classes,
                          self.handover.ids(vehicle_ids, out.infra_ids)), out.from_infra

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

"""One vehicle frame: own perception, then (with infrastructure data) temporal sync, spatial
sync, ego removal, agent / lane / occupancy fusion, then planning; timed per stage."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from models.detections import Detections
from models.fusion import (LATE, NONE, UNIV2X, clear_ego_cells, fuse_agents, fuse_lanes, fuse_occupancy, remove_ego,
                           spatial_sync, temporal_sync, transform_map, warp_to_vehicle)
from models.mapping import MapElements, MapPerception
from models.occupancy import occupancy_from_detections
from models.perception import VEHICLE_NOISE, EmulatedPerception, SensorFrame
from models.planner import BaselinePlanner
from models.query_codec import decode_agents
from protocol.messages import HybridFrame
from scenarios.calib import PoseChain
from scenarios.geometry import INFRA_GRID, VEHICLE_GRID
from scenarios.maps import HDMap

STAGES = ("perception", "sync", "fuse", "occupancy", "plan")


@dataclass(frozen=True)
class FrameResult:
    detections: Detections           # fused, vehicle frame at t_v
    lanes: MapElements
    occupancy: np.ndarray            # fused P(t_v), vehicle grid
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
    fusion: str
    hd_map: HDMap | None
    seed: int
    history: list = field(default_factory=list)   # (t_us, T_veh_world) of past frames

    def __post_init__(self):
        self.perception = EmulatedPerception(VEHICLE_NOISE, self.seed)
        self.mapper = MapPerception(self.hd_map, VEHICLE_GRID, self.seed + 1) if self.hd_map else None
        self.planner = BaselinePlanner(self.hd_map, VEHICLE_GRID) if self.hd_map else None

    def step(self, sensor: SensorFrame, command: str, infra: HybridFrame | None, chain: PoseChain | None) -> FrameResult:
        clock = _Stopwatch()
        own = self.perception.perceive(sensor)
        lanes = self.mapper.perceive(sensor.T_sensor_world) if self.mapper else MapElements(np.zeros((0, 20, 2), np.float32), np.zeros(0, np.uint8))
        occupancy, _ = occupancy_from_detections(own, VEHICLE_GRID)
        clock.lap("perception")
        fused = own
        if infra is not None and self.fusion != NONE and chain is not None:
            T_inf_veh = chain.T_inf_veh
            dt_s = (sensor.t_us - infra.t_i) / 1e6
            agents = Detections.empty()
            if infra.agents is not None:
                agents = decode_agents(infra.agents.queries, infra.agents.ref_points, infra.agents.track_ids)
                if self.fusion == UNIV2X:  # late fusion takes the boxes as they were captured
                    agents = temporal_sync(agents, dt_s)
                agents = remove_ego(spatial_sync(agents, T_inf_veh))
            clock.lap("sync")
            fused = fuse_agents(own, agents, self.fusion)
            if self.fusion == UNIV2X and infra.lanes is not None:
                lanes = fuse_lanes(lanes, transform_map(MapElements(infra.lanes.polylines, infra.lanes.classes), T_inf_veh))
            clock.lap("fuse")
            if self.fusion == UNIV2X and infra.occupancy is not None:
                warped = warp_to_vehicle(infra.occupancy.at(dt_s), T_inf_veh, INFRA_GRID, VEHICLE_GRID)
                occupancy = fuse_occupancy(occupancy, clear_ego_cells(warped, VEHICLE_GRID))
            elif self.fusion == LATE:
                occupancy, _ = occupancy_from_detections(fused, VEHICLE_GRID)
            clock.lap("occupancy")
        self.history.append((sensor.t_us, sensor.T_sensor_world))
        self.history = self.history[-6:]
        if self.planner is not None:
            past = self.history[-6:]
            plan = self.planner.plan(np.stack([T for _, T in past]), np.array([t for t, _ in past]), command, occupancy)
        else:
            plan = np.zeros((10, 2))
        clock.lap("plan")
        return FrameResult(fused, lanes, occupancy, plan, clock.ms)

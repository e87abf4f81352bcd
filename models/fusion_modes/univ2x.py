"""UniV2X's sparse-dense hybrid: the unit sends the agent queries of its tracked agents (with
their query flow), the lane queries of the map elements it sees, and its occupancy map with its
flow. The vehicle synchronises each unit's frame to ``t_v`` on its own (queries along their
flow, reference points along the velocity they then decode to; P0 + dt P1), moves it through
the rotation-aware query transform and ``T_inf_veh``, removes the ego, and fuses: agents by
Hungarian matching, a matched pair at its robust mean (or by the fusion MLP, ``--fusion-mlp``),
the rows only the units saw at ``INFRA_ONLY_SCORE_FACTOR`` of their scores; lanes decoded in its
frame; occupancy by max-fusion with the cells its own sensor sees free down-weighted.

Several units are fused sequentially, in the order of their ids: each unit's frame is fused into
the scene the units before it left, as if that scene were the vehicle's own perception.
Sequential rather than joint because the fusion modules are pairwise (the fusion MLP was trained
on one vehicle and one unit), and because fusing each unit into what is already fused matches
two units' views of one object to each other, so an object seen by both is one object; the order
is fixed so that a run decides the same whatever order frames arrived in.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from models.detections import Detections
from models.free_space import down_weight_seen_free
from models.fusion import (INFRA_ONLY_SCORE_FACTOR, TrackHandover, clear_ego_cells, fuse_lanes, fuse_occupancy,
                           in_ego_region, warp_to_vehicle)
from models.learned.occupancy import LearnedOccupancy
from models.learned.queries import QUERY_DIM, QueryModules, previous_by_track
from models.learned.weights import weights_dir
from models.mapping import MapElements, MapPerception
from models.perception import SensorFrame
from protocol.messages import AgentChannel, Channel, HybridFrame, LaneChannel, OccupancyChannel
from scenarios.geometry import INFRA_GRID, VEHICLE_GRID, transform_points

from .base import Fused, Fuser, FusionMode, Sender, Stopwatch, UnitSide, UnitView, VehicleSide

# 8 bits hold a probability to 1/255 and the flow to 1/127 of its peak, far finer than either is
# known; the map is 2.4 times smaller on the wire than at float32 and decodes twice as fast
OCCUPANCY_PRECISION = "uint8"


@dataclass(frozen=True)
class Queried:
    """What the unit keeps of a capture: its agents' queries, reference points and query flow
    (per second), and P0 where the occupancy heads take it from the detector's occupancy head."""

    queries: np.ndarray
    ref_points: np.ndarray
    flow: np.ndarray
    p0: np.ndarray | None


class HybridSender(Sender):
    def __init__(self, side: UnitSide):
        super().__init__(side)
        dataset, sequence = side.dataset, side.sequence
        self.mapper = MapPerception(dataset.hd_map(sequence), INFRA_GRID, side.seed + 1) \
            if dataset.map_path_or_none(sequence) else None
        if self.mapper is None:
            side.say("the data set has no map: no lane channel is sent")
        stack = weights_dir(side.perception.weights_stack)
        self.query_modules = QueryModules.load(stack)
        self.occupancy = LearnedOccupancy.load(stack, side.perception)
        self._previous = (np.zeros(0, np.int64), np.zeros((0, QUERY_DIM), np.float32))  # the last frame's ids, queries

    def keep(self, sensor: SensorFrame, detections: Detections) -> Queried:
        queries, ref_points = self.query_modules.encode_agents(detections)
        # QueryFlowNet pairs each query with its track's in the previous frame, 0.1 s before
        flow = self.query_modules.agent_flow(queries,
                                             previous_by_track(detections.track_ids, queries, *self._previous))
        self._previous = (detections.track_ids, queries)
        p0 = self.side.perception.p0(sensor) if self.occupancy.takes_p0 else None
        return Queried(queries, ref_points, flow, p0)

    def channels(self, detections: Detections, kept: Queried, T_inf_world: np.ndarray) -> dict[str, Channel]:
        out: dict[str, Channel] = {}
        if len(detections):
            flow = {"flow_coefficients": self.query_modules.flow_basis.coefficients(kept.flow)} \
                if self.side.compact_flow else {"flow": kept.flow}
            out["agents"] = AgentChannel(kept.queries, kept.ref_points, detections.track_ids.astype(np.int32),
                                         detections.scores.astype(np.float32), detections.classes.astype(np.uint8),
                                         **flow)
        if self.mapper is not None:
            elements = self.mapper.perceive(T_inf_world)
            if len(elements):
                out["lanes"] = LaneChannel(*self.query_modules.encode_lanes(elements.polylines, elements.classes),
                                           elements.classes, elements.ids)
        p0, p1 = self.occupancy.occupancy_maps(detections, INFRA_GRID, kept.p0)
        out["occupancy"] = OccupancyChannel.quantised(p0, p1, OCCUPANCY_PRECISION)
        return out


@dataclass(frozen=True)
class _AgentsSoFar:
    """The agents while the units are fused in one after another: the rows so far, their queries
    and reference points (the next unit fuses into these), which of them only a unit saw, and
    each row's track of every source (None: the vehicle)."""

    detections: Detections
    queries: np.ndarray
    refs: np.ndarray
    from_infra: np.ndarray
    tracks: dict


class HybridFuser(Fuser):
    synchronised_by = "query flow"

    def __init__(self, side: VehicleSide):
        super().__init__(side)
        self.query_modules = QueryModules.load(side.weights)
        self.handover = TrackHandover()

    def fuse(self, sensor: SensorFrame, alone: Fused, units: Sequence[UnitView], clock: Stopwatch) -> Fused:
        if not units:  # the ids the handover showed still stay
            own = alone.detections
            ids = self.handover.ids(own.track_ids, np.full(len(own), -1, np.int64))
            return replace(alone, detections=Detections(own.boxes, own.velocities, own.scores, own.classes, ids),
                           from_infra=np.zeros(len(own), bool))
        detections, from_infra = self._agents(sensor, alone.detections, units, clock)
        lanes = alone.lanes
        for unit in units:
            if unit.frame.lanes is not None:
                lanes = fuse_lanes(lanes, self._unit_lanes(unit.frame, unit.T_inf_veh))
        clock.lap("fuse")
        occupancy, seen_free_cells = alone.occupancy, 0
        obstacles = self.side.perception.obstacles(sensor)
        for unit in units:
            if unit.frame.occupancy is not None:
                warped = warp_to_vehicle(unit.frame.occupancy.at(self.dt_s(sensor, unit)), unit.T_inf_veh,
                                         INFRA_GRID, VEHICLE_GRID)
                warped, seen_free = down_weight_seen_free(clear_ego_cells(warped, VEHICLE_GRID), obstacles,
                                                          VEHICLE_GRID)
                occupancy, seen_free_cells = fuse_occupancy(occupancy, warped), seen_free_cells + seen_free
        clock.lap("occupancy")
        return Fused(detections, from_infra, lanes, occupancy, seen_free_cells)

    def _agents(self, sensor: SensorFrame, own: Detections, units: Sequence[UnitView],
                clock: Stopwatch) -> tuple[Detections, np.ndarray]:
        """Every unit's agent queries, each synchronised to the vehicle at ``t_v`` on its own, fused
        one unit after the other into the vehicle's own queries; with which of the fused the vehicle
        had no match for. Each row carries the track it holds of every source (the vehicle, each
        unit; -1 for none), from which the handover gives it its id."""
        queries, refs = self.query_modules.encode_agents(own)
        clock.lap("perception")  # a learned detector's head puts out its queries itself
        fused = _AgentsSoFar(own, queries, refs, np.zeros(len(own), bool), {None: own.track_ids.astype(np.int64)})
        for unit in units:
            fused = self._unit_agents(sensor, fused, unit, clock)
        vehicle_ids, current = fused.tracks.pop(None), fused.detections
        scores = np.where(fused.from_infra, INFRA_ONLY_SCORE_FACTOR * current.scores, current.scores)
        return Detections(current.boxes, current.velocities, scores, current.classes,
                          self.handover.ids(vehicle_ids, fused.tracks)), fused.from_infra

    def _unit_agents(self, sensor: SensorFrame, current: _AgentsSoFar, unit: UnitView,
                     clock: Stopwatch) -> _AgentsSoFar:
        """One unit's agent queries synchronised to ``t_v`` and fused into ``current``'s."""
        agents, modules = unit.frame.agents, self.query_modules
        if agents is None or agents.rows == 0:
            return replace(current, tracks={**current.tracks, unit.sender: np.full(len(current.queries), -1, np.int64)})
        q, ref = self._synced_agents(sensor, unit)
        if self.side.rotation_aware:
            q = modules.rotate_agents(q, unit.T_inf_veh[:3, :3])
        ref = transform_points(unit.T_inf_veh, ref.astype(np.float64)).astype(np.float32)
        away = ~in_ego_region(ref[:, :2])  # the unit's view of the ego itself
        clock.lap("sync")
        # the rows of ``current`` go in under their row numbers, so that each fused row says which it was
        out = modules.fuse_agent_queries(current.queries, current.refs, np.arange(len(current.queries)), q[away],
                                         ref[away], agents.track_ids[away], matched=lambda: clock.lap("match"),
                                         learned=self.side.fusion_mlp)
        row = np.where(out.from_infra, -1, out.track_ids)
        # what this unit did not see stays as it was, not as its query decodes
        alone = (out.infra_ids < 0) & ~out.from_infra
        detections = out.detections.with_rows(alone, current.detections.subset(row[alone]))

        def of_row(values: np.ndarray, fill) -> np.ndarray:   # each fused row's value in ``current``, or fill
            return np.append(values, fill)[np.where(row >= 0, row, len(values))]

        tracks = {source: of_row(ids, -1) for source, ids in current.tracks.items()}
        tracks[unit.sender] = out.infra_ids.astype(np.int64)
        return _AgentsSoFar(detections, out.queries, out.ref_points, of_row(current.from_infra, True), tracks)

    def _synced_agents(self, sensor: SensorFrame, unit: UnitView) -> tuple[np.ndarray, np.ndarray]:
        """A unit's agent queries and reference points moved along their flow to ``t_v``, in its frame."""
        agents, modules, dt_s = unit.frame.agents, self.query_modules, self.dt_s(sensor, unit)
        q, ref = agents.values("queries"), agents.ref_points
        flow = agents.values("flow")
        if agents.flow_coefficients is not None:
            flow = modules.flow_basis.flow(agents.values("flow_coefficients"))
        if dt_s:  # a frame sent without its flow (a tight budget) still has its reference points moved
            if flow is not None:
                q = q + np.float32(dt_s) * flow
            ref = modules.moved_ref_points(ref, q, dt_s)
        return q, ref

    def unit_rows(self, sensor: SensorFrame, unit: UnitView) -> Detections | None:
        if unit.frame.agents is None or unit.frame.agents.rows == 0:
            return None
        return self.query_modules.decode_agents(*self._synced_agents(sensor, unit), unit.frame.agents.track_ids)

    def _unit_lanes(self, frame: HybridFrame, T_inf_veh: np.ndarray) -> MapElements:
        """A unit's lane queries decoded in the vehicle frame."""
        q = frame.lanes.values("queries")
        if self.side.rotation_aware:
            q = self.query_modules.rotate_lanes(q, T_inf_veh[:3, :3])
        ref = transform_points(T_inf_veh, frame.lanes.ref_points.astype(np.float64))
        return self.query_modules.decode_lanes(q, ref)


class UniV2X(FusionMode):
    name = "univ2x"
    summary = "the sparse-dense hybrid: agent and lane queries, and the occupancy map with its flow"
    channels = ("agents", "lanes", "occupancy")
    SENDER = HybridSender
    FUSER = HybridFuser

    @property
    def infra_args(self) -> tuple[str, ...]:
        return ()   # the nodes' own default: the plain run every suite of the bench shares

    @property
    def vehicle_args(self) -> tuple[str, ...]:
        return ()


MODE = UniV2X()

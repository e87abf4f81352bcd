"""What the infrastructure sends for one capture: its perception heads' output as a hybrid frame."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from models import bev_features
from models.detections import Detections
from models.mapping import MapPerception
from models.perception import Perception, SensorFrame
from models.learned.occupancy import LearnedOccupancy
from models.learned.queries import QUERY_DIM, QueryModules, previous_by_track
from models.learned.weights import weights_dir
from protocol.messages import (POINT_REACH_M, AgentChannel, BevFeatureChannel, BoxChannel, FeatureChannel, Fusion,
                               HybridFrame, LaneChannel, OccupancyChannel, PointChannel)
from scenarios.dataset import Dataset, SideFrame
from scenarios.geometry import INFRA_GRID, BevGrid

# 8 bits hold a probability to 1/255 and the flow to 1/127 of its peak, far finer than either is
# known; the map is 2.4 times smaller on the wire than at float32 and decodes twice as fast
OCCUPANCY_PRECISION = "uint8"


@dataclass(frozen=True)
class Capture:
    """One perceived infrastructure frame: its detections by descending score, the sensor pose,
    and for univ2x their queries, reference points and query flow (per second), and P0 where the
    occupancy heads take it from the detector's occupancy head."""

    detections: Detections
    T_inf_world: np.ndarray
    queries: np.ndarray | None = None
    ref_points: np.ndarray | None = None
    flow: np.ndarray | None = None
    points: np.ndarray | None = None   # early fusion from a backend that reads points: the cloud it read
    bev_features: np.ndarray | None = None   # feature fusion: the backbone's features of the frame
    p0: np.ndarray | None = None             # over INFRA_GRID, the unit's BEV grid


def crop_to_grid(points: np.ndarray, grid: BevGrid) -> np.ndarray:
    """The points of an ``(N, 4)`` cloud over ``grid`` (x-y) within the wire's reach in z.

    Early fusion sends the unit's cloud over its BEV grid (``INFRA_GRID``: 100 m ahead of the
    pole, 50 m to each side), the area every other mode sends its view of: the junction and its
    arms, where the vehicles it serves drive, their detectors reaching about 50 m around them.
    Returns beyond it (the roadside LiDAR reaches 280 m) would be sent at every frame for
    little; on occluded-crossing the crop keeps 99.7 % of the points."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    inside = (x >= grid.x_min) & (x < grid.x_max) & (y >= grid.y_min) & (y < grid.y_max) & \
        (np.abs(z) <= POINT_REACH_M)
    return points[inside]


@dataclass
class HybridProducer:
    """Runs the perception heads on every infrastructure frame (tracking and the query flow need
    them all) and builds the full-precision frame for the ones that are published: the hybrid of
    univ2x, the decoded boxes of late fusion, or for early fusion the raw point cloud (cropped
    to the unit's grid) when its backend reads points, else the dense map rendered from its
    detections (a backend that reads labels or files has no cloud to send), or for feature fusion
    its detector backbone's BEV features (a backend with a BEV detector, ``BevStages``)."""

    dataset: Dataset
    sequence: str | None
    rsu_id: str
    seed: int
    perception: Perception       # the unit's own, in its virtual LiDAR frame
    fusion: Fusion = Fusion.UNIV2X
    feature_channels: int = bev_features.DEFAULT_CHANNELS
    compact_flow: bool = False   # the query flow as its coefficients in the flow basis (an eighth of the bytes)

    def __post_init__(self):
        self.mapper = MapPerception(self.dataset.hd_map(self.sequence), INFRA_GRID, self.seed + 1) \
            if self.dataset.map_path_or_none(self.sequence) else None
        stack = weights_dir(self.perception.weights_stack)
        self.queries = QueryModules.load(stack) if self.fusion == Fusion.UNIV2X else None
        self.occupancy = LearnedOccupancy.load(stack, self.perception) if self.fusion == Fusion.UNIV2X else None
        self._previous = (np.zeros(0, np.int64), np.zeros((0, QUERY_DIM), np.float32))  # the last frame's ids, queries
        self.sends_points = self.fusion == Fusion.EARLY and self.perception.reads_points

    def perceive(self, frame: SideFrame) -> Capture:
        sensor = SensorFrame.of(self.dataset, frame)
        if self.sends_points:  # read once, for the backend and for the wire
            sensor = replace(sensor, points=sensor.cloud())
        dets = self.perception.perceive(sensor)
        dets = dets.subset(np.argsort(-dets.scores, kind="stable"))
        if self.fusion == Fusion.FEATURE:  # the backbone ran once, for the detections above
            return Capture(dets, sensor.T_sensor_world, bev_features=self.perception.features(sensor).features)
        if self.queries is None:
            return Capture(dets, sensor.T_sensor_world, points=sensor.points)
        queries, ref_points = self.queries.encode_agents(dets)
        # QueryFlowNet pairs each query with its track's in the previous frame, 0.1 s before
        flow = self.queries.agent_flow(queries, previous_by_track(dets.track_ids, queries, *self._previous))
        self._previous = (dets.track_ids, queries)
        p0 = self.perception.p0(sensor) if self.occupancy.takes_p0 else None
        return Capture(dets, sensor.T_sensor_world, queries, ref_points, flow, p0=p0)

    def frame(self, seq: int, frame: SideFrame, capture: Capture) -> HybridFrame:
        return self._BUILDERS[self.fusion](self, seq, frame.pointcloud_timestamp, capture)

    def _late_frame(self, seq: int, t_i: int, capture: Capture) -> HybridFrame:
        dets = capture.detections
        boxes = BoxChannel(dets.boxes.astype(np.float32), dets.track_ids.astype(np.int32),
                           dets.scores.astype(np.float32), dets.classes.astype(np.uint8)) if len(dets) else None
        return HybridFrame(self.rsu_id, seq, t_i, capture.T_inf_world, boxes=boxes, fusion=Fusion.LATE)

    def _early_frame(self, seq: int, t_i: int, capture: Capture) -> HybridFrame:
        if capture.points is not None:
            points = PointChannel.of_cloud(crop_to_grid(capture.points, INFRA_GRID))
            return HybridFrame(self.rsu_id, seq, t_i, capture.T_inf_world, points=points, fusion=Fusion.EARLY)
        features = FeatureChannel(bev_features.render(capture.detections, INFRA_GRID, self.feature_channels))
        return HybridFrame(self.rsu_id, seq, t_i, capture.T_inf_world, features=features, fusion=Fusion.EARLY)

    def _feature_frame(self, seq: int, t_i: int, capture: Capture) -> HybridFrame:
        return HybridFrame(self.rsu_id, seq, t_i, capture.T_inf_world,
                           bev_features=BevFeatureChannel.of_features(capture.bev_features), fusion=Fusion.FEATURE)

    def _univ2x_frame(self, seq: int, t_i: int, capture: Capture) -> HybridFrame:
        dets, T_inf_world = capture.detections, capture.T_inf_world
        flow = {"flow_coefficients": self.queries.flow_basis.coefficients(capture.flow)} if self.compact_flow else \
            {"flow": capture.flow}
        agents = AgentChannel(capture.queries, capture.ref_points, dets.track_ids.astype(np.int32),
                              dets.scores.astype(np.float32), dets.classes.astype(np.uint8),
                              **flow) if len(dets) else None
        lanes = None
        if self.mapper is not None:
            elements = self.mapper.perceive(T_inf_world)
            if len(elements):
                lanes = LaneChannel(*self.queries.encode_lanes(elements.polylines, elements.classes), elements.classes,
                                    elements.ids)
        p0, p1 = self.occupancy.occupancy_maps(dets, INFRA_GRID, capture.p0)
        occupancy = OccupancyChannel.quantised(p0, p1, OCCUPANCY_PRECISION)
        return HybridFrame(self.rsu_id, seq, t_i, T_inf_world, agents, lanes, occupancy, fusion=Fusion.UNIV2X)

    _BUILDERS = {Fusion.UNIV2X: _univ2x_frame, Fusion.LATE: _late_frame, Fusion.EARLY: _early_frame,
                 Fusion.FEATURE: _feature_frame}

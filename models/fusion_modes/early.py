"""Early fusion: the unit sends its raw point cloud (cropped to its BEV grid) where its backend
reads points, else a dense map rendered from its detections (a backend that reads labels or
files has no cloud to send). The vehicle moves a unit's cloud through ``T_inf_veh`` into its
frame, merges it with its own and runs its detector (a second instance of its backend) on the
union; a unit's map it warps into the vehicle grid, fuses cell by cell with the map of what it
detected itself, and decodes into detections."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from models import bev_features
from models.detections import Detections
from models.fusion import clear_ego_cells, in_ego_region, warp_to_vehicle
from models.perception import Perception, SensorFrame, backend_class
from protocol.messages import POINT_REACH_M, Channel, FeatureChannel, HybridFrame, PointChannel
from scenarios.geometry import INFRA_GRID, VEHICLE_GRID, BevGrid, transform_points

from .base import Fused, Fuser, FusionMode, OwnIds, Refusal, Sender, Stopwatch, UnitView, occupancy_of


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


class CloudSender(Sender):
    def keep(self, sensor: SensorFrame, detections: Detections) -> np.ndarray | None:
        return sensor.points

    def channels(self, detections: Detections, kept: np.ndarray | None, T_inf_world: np.ndarray) -> dict[str, Channel]:
        if kept is not None:
            return {"points": PointChannel.of_cloud(crop_to_grid(kept, INFRA_GRID))}
        return {"features": FeatureChannel(bev_features.render(detections, INFRA_GRID, self.side.feature_channels))}


def fuse_maps(detected: Detections, units: Sequence[UnitView], clock: Stopwatch) -> Detections:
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


class CloudFuser(Fuser):
    def __init__(self, side):
        super().__init__(side)
        self.ids = OwnIds()

    def fuse(self, sensor: SensorFrame, alone: Fused, units: Sequence[UnitView], clock: Stopwatch) -> Fused:
        clouds = [(unit.frame.points.cloud(), unit.T_inf_veh) for unit in units if unit.frame.points is not None]
        maps = [unit for unit in units if unit.frame.features is not None]
        if not clouds and not maps:
            return alone
        own = detected = alone.detections
        perceived = (self.side.perception, sensor)   # what the occupancy's P0 is read from
        if clouds:
            union = self.side.union_perception
            merged = merge_clouds(sensor.cloud(), clouds)
            clock.lap("sync")
            perceived = (union, replace(sensor, points=merged))
            detected = union.perceive(perceived[1])
            clock.lap("perception")
        if maps:
            detected = fuse_maps(detected, maps, clock)
        detections = self.ids.assign(detected, own)
        clock.lap("fuse")
        occupancy = occupancy_of(self.side.occupancy, detections, *perceived)
        clock.lap("occupancy")
        return replace(alone, detections=detections, occupancy=occupancy)

    def refusal(self, frame: HybridFrame) -> Refusal | None:
        # a cloud the vehicle's backend cannot read is never fused as if it held nothing (--fusion none uses none)
        if frame.points is not None and self.side.union_perception is None:
            return Refusal("points_unread", f"{frame.sender} sends point clouds but this vehicle's perception "
                                            f"({self.side.perception_name}) reads no points: not using them")
        return None


class EarlyFusion(FusionMode):
    name = "early"
    summary = "the unit's raw point cloud, or a dense map rendered from its detections (a backend without points)"
    channels = ("points", "features")
    SENDER = CloudSender
    FUSER = CloudFuser

    def union_perception(self, perception: Perception) -> bool:
        return perception.reads_points

    def sent_with(self, perception: str) -> str:
        return "raw cloud" if backend_class(perception).reads_points else "rendered map"

    def malformed(self, frame: HybridFrame) -> str | None:
        if frame.features is not None and frame.points is not None:
            return "points: an early frame carries the feature map or the cloud, not both"
        return super().malformed(frame)


MODE = EarlyFusion()

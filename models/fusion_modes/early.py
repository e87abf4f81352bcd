"""Early fusion: the unit sends its raw point cloud (cropped to its BEV grid) with its tracked
boxes where its backend reads points, else a dense map rendered from its detections (a backend
that reads labels or files has no cloud to send). The vehicle moves the returns of the unit's
moving tracks along their velocities to ``t_v`` (points-level TCLF), the cloud through
``T_inf_veh`` into its frame, merges it with its own and runs its detector (a second instance
of its backend) on the union; a unit's map it moves to ``t_v`` cell by cell along the velocities the cells hold
(``bev_features.moved``), warps into the vehicle grid, fuses cell by cell with the map of what
it detected itself, and decodes into detections."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from models import bev_features
from models.detections import Detections
from models.tracker import MultiObjectTracker
from models.fusion import clear_ego_cells, in_ego_region, warp_to_vehicle
from models.perception import Perception, SensorFrame, backend_class
from protocol.messages import POINT_REACH_M, Channel, FeatureChannel, HybridFrame, PointChannel
from scenarios.geometry import INFRA_GRID, VEHICLE_GRID, BevGrid, inside_box, invert, transform_points

from .base import Fused, FusedIds, Fuser, FusionMode, Refusal, Sender, Stopwatch, UnitView, occupancy_of
from .late import box_channel, sent_boxes, synced_boxes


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


MOVING_MPS = 0.5      # a track slower than this stays where it was seen (a new track's velocity is 0)
BOX_MARGIN_M = 0.3    # around a tracked box: the returns of its object a tight box leaves out


def compensated(cloud: np.ndarray, tracked: Detections, dt_s: float) -> np.ndarray:
    """Points-level TCLF: ``cloud`` with the returns of each moving tracked object (inside its
    box, grown by a margin) moved along its velocity over ``dt_s``; the rest stay as captured.
    ``cloud`` and ``tracked`` in one frame; a return inside two boxes moves with the first."""
    moving = np.hypot(*tracked.velocities.T) >= MOVING_MPS if len(tracked) else np.zeros(0, bool)
    out = np.array(cloud, np.float32)
    if not dt_s or not moving.any():
        return out
    free = np.ones(len(cloud), bool)
    grow = np.array([0.0, 0.0, 0.0, 2 * BOX_MARGIN_M, 2 * BOX_MARGIN_M, 2 * BOX_MARGIN_M, 0.0])
    x, y = cloud[:, 0], cloud[:, 1]
    for box, velocity in zip(tracked.boxes[moving] + grow, tracked.velocities[moving]):
        # the returns within the box's circumscribed square first: a box holds a few hundred of 60 k
        reach = np.hypot(box[3], box[4]) / 2
        near = np.flatnonzero(free & (np.abs(x - box[0]) <= reach) & (np.abs(y - box[1]) <= reach))
        inside = near[inside_box(box, cloud[near])]
        out[inside, :2] += (velocity * dt_s).astype(np.float32)
        free[inside] = False
    return out


def unit_cloud(cloud: np.ndarray, T_inf_veh: np.ndarray, tracked: Detections | None = None, dt_s: float = 0.0,
               T_ego_then: np.ndarray | None = None) -> np.ndarray:
    """A unit's ``(N, 4)`` cloud in the vehicle frame at ``t_v``, float32 ``x y z intensity``:
    its moving tracked objects' returns moved to ``t_v`` (``compensated``: ``tracked`` its boxes,
    in its frame, ``dt_s`` the frame's age), the rest as captured; without its returns off the
    ego, where the ego was when the unit captured it (``T_ego_then``, in the vehicle frame at
    ``t_v``) and where it is now, as late fusion leaves out the unit's box of the ego."""
    at_capture = np.array(cloud, np.float32)
    at_capture[:, :3] = transform_points(T_inf_veh, cloud[:, :3])
    ego_then = np.zeros(len(cloud), bool) if T_ego_then is None else \
        in_ego_region(transform_points(invert(T_ego_then), at_capture[:, :2]))
    tracked = Detections.empty() if tracked is None else tracked.transformed(T_inf_veh)
    moved = compensated(at_capture, tracked, dt_s)
    return moved[~ego_then & ~in_ego_region(moved[:, :2])]


def merge_clouds(own: np.ndarray, units: Sequence[np.ndarray]) -> np.ndarray:
    """The vehicle's ``(N, 4)`` cloud and each unit's in the vehicle frame (``unit_cloud``) as one float32 cloud."""
    return np.concatenate([np.asarray(own, np.float32), *units])


class CloudSender(Sender):
    def keep(self, sensor: SensorFrame, detections: Detections) -> np.ndarray | None:
        return sensor.points

    def channels(self, detections: Detections, kept: np.ndarray | None, T_inf_world: np.ndarray) -> dict[str, Channel]:
        if kept is not None:   # with its tracked boxes, whose returns the vehicle moves to its own time
            return {"points": PointChannel.of_cloud(crop_to_grid(kept, INFRA_GRID)), **box_channel(detections)}
        return {"features": FeatureChannel(bev_features.render(detections, INFRA_GRID, self.side.feature_channels))}


def fuse_maps(detected: Detections, units: Sequence[tuple[UnitView, float]], clock: Stopwatch) -> Detections:
    """Early fusion of feature maps: the map rendered from what the vehicle detected, each
    unit's (with the seconds it is moved forward) moved to ``t_v``, warped into the vehicle grid
    and fused cell by cell into it, decoded."""
    fused_map = bev_features.render(detected, VEHICLE_GRID)
    clock.lap("perception")
    for unit, dt_s in units:
        at_t_v = bev_features.moved(unit.frame.features.features, INFRA_GRID, dt_s)
        warped = warp_to_vehicle(at_t_v, unit.T_inf_veh, INFRA_GRID, VEHICLE_GRID, nearest=True)
        theirs = bev_features.to_frame(warped, unit.T_inf_veh)
        theirs[..., bev_features.HEAT] = clear_ego_cells(theirs[..., bev_features.HEAT], VEHICLE_GRID)
        fused_map = bev_features.fuse(fused_map, theirs)
    clock.lap("sync")
    return bev_features.decode(fused_map, VEHICLE_GRID)


class CloudFuser(Fuser):
    unit_rows = synced_boxes

    def __init__(self, side):
        super().__init__(side)
        self.ids = FusedIds()
        self.map_tracker = MultiObjectTracker()   # a decoded map's detections have no track of their own

    def fuse(self, sensor: SensorFrame, alone: Fused, units: Sequence[UnitView], clock: Stopwatch) -> Fused:
        clouds = [unit for unit in units if unit.frame.points is not None]
        maps = [unit for unit in units if unit.frame.features is not None]
        if not clouds and not maps:
            return self.ids.alone(alone)
        own = detected = alone.detections
        perceived = (self.side.perception, sensor)   # what the occupancy's P0 is read from
        if clouds:
            union = self.side.union_perception
            merged = merge_clouds(sensor.cloud(), [
                unit_cloud(unit.frame.points.cloud(), unit.T_inf_veh, sent_boxes(unit.frame), self.dt_s(sensor, unit),
                           unit.T_ego_then) for unit in clouds])
            clock.lap("sync")
            perceived = (union, replace(sensor, points=merged))
            detected = union.perceive(perceived[1])
            clock.lap("perception")
        if maps:
            detected = fuse_maps(detected, [(unit, self.dt_s(sensor, unit)) for unit in maps], clock)
            world_xy = transform_points(sensor.T_sensor_world, detected.boxes[:, :3])[:, :2]
            detected = replace(detected, track_ids=self.map_tracker.update(sensor.t_us, world_xy, detected.classes)[0])
        detections, from_infra = self.ids.assign(detected, own)
        clock.lap("fuse")
        occupancy = occupancy_of(self.side.occupancy, detections, *perceived)
        clock.lap("occupancy")
        return replace(alone, detections=detections, from_infra=from_infra, occupancy=occupancy)

    def refusal(self, frame: HybridFrame) -> Refusal | None:
        # a cloud the vehicle's backend cannot read is never fused as if it held nothing (--fusion none uses none)
        if frame.points is not None and self.side.union_perception is None:
            return Refusal("points_unread", f"{frame.sender} sends point clouds but this vehicle's perception "
                                            f"({self.side.perception_name}) reads no points: not using them")
        return None


class EarlyFusion(FusionMode):
    name = "early"
    summary = ("the unit's raw point cloud with its tracked boxes, or a dense map rendered from its detections (a "
               "backend without points)")
    channels = ("points", "boxes", "features")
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

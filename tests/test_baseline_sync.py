"""The baselines synchronised to the vehicle's time as known answers: late fusion's boxes moved
along their tracked velocities over the frame's age (DAIR-V2X's TCLF), early fusion's returns of
moving tracks moved so and its returns off where the ego was at the unit's capture left out
(from the vehicle's pose history), ``--no-flow`` turning both off, and the ids early and feature
fusion keep through fusion."""
from __future__ import annotations

import numpy as np

from models.detections import Detections
from models.fusion import INFRA_TRACK_OFFSET
from models.fusion_modes import Fused
from models.fusion_modes.base import FusedIds
from models.fusion_modes.late import box_channel
from models.perception import SensorFrame
from protocol.messages import HybridFrame, PointChannel
from scenarios.geometry import PoseHistory, invert, yaw_transform
from test_early_points import CloudReader, car
from vehicle_node.pipeline import UnitView, VehiclePipeline

T_INF_WORLD = np.eye(4)   # the unit at the world's origin, its axes the world's


def moving_car(x: float, y: float, vx: float, track_id: int) -> Detections:
    return Detections(np.array([[x, y, -0.9, 4.5, 1.8, 1.6, 0.0]]), np.array([[vx, 0.0]]), np.array([0.9]),
                      np.array([0]), np.array([track_id]))


def sensor_at(t_us: int, x: float, cloud=np.zeros((0, 4), np.float32)) -> SensorFrame:
    """The vehicle at world (x, 0), facing along the world's x."""
    return SensorFrame("vehicle", f"{t_us:06d}", yaw_transform(x, 0.0, 0.0, 0.0), t_us, points=cloud)


def unit_view(frame: HybridFrame, sensor: SensorFrame) -> UnitView:
    return UnitView(frame, invert(sensor.T_sensor_world) @ T_INF_WORLD)


def test_late_fusion_moves_the_units_boxes_along_their_velocity_over_the_frames_age():
    """A car the unit saw at world x 30 at 8 m/s, 0.5 s before the vehicle frame: at 34 by then,
    where the vehicle sees it itself (one object); without the compensation 4 m off (two)."""
    sent = HybridFrame("rsu-0", 0, 500_000, T_INF_WORLD, **box_channel(moving_car(30.0, 5.0, 8.0, 3)), fusion="late")
    fused = {}
    for flow in (True, False):
        pipeline = VehiclePipeline("late", None, 0, CloudReader(found=car(24.0, 5.0, 7)), flow=flow)
        sensor = sensor_at(1_000_000, 10.0)
        fused[flow] = pipeline.fuse(sensor, [unit_view(sent, sensor)]).detections
    assert fused[True].track_ids.tolist() == [7]
    np.testing.assert_allclose(fused[False].boxes[:, 0], [24.0, 20.0])   # as captured: 30 - 10


def parked_cars(*cars: tuple[float, float, int]) -> Detections:
    return Detections.concatenate([moving_car(x, y, 0.0, track) for x, y, track in cars])


def test_late_fusion_of_two_units_shows_each_object_once_under_an_id_of_its_own():
    """Both units number their tracks from the same start: rsu-0's track 3 and rsu-1's track 4
    are one parked car (world x 50), rsu-1's track 3 another (x 60). Fused with the vehicle's own
    car, three objects under three ids, the same ids a frame later."""
    frames = {"rsu-0": parked_cars((50.0, 5.0, 3)), "rsu-1": parked_cars((60.0, -8.0, 3), (50.2, 5.1, 4))}
    pipeline = VehiclePipeline("late", None, 0, CloudReader(found=car(24.0, 5.0, 7)))
    shown = []
    for t_us in (1_000_000, 1_100_000):
        sensor = sensor_at(t_us, 10.0)
        units = [unit_view(HybridFrame(unit, 0, t_us, T_INF_WORLD, **box_channel(cars), fusion="late"), sensor)
                 for unit, cars in frames.items()]
        scene = pipeline.fuse(sensor, units)
        order = np.argsort(scene.detections.boxes[:, 0])
        np.testing.assert_allclose(scene.detections.boxes[order, 0], [24.0, 40.0, 50.0], atol=0.2)
        assert scene.from_infra[order].tolist() == [False, True, True]
        shown.append(scene.detections.track_ids[order].tolist())
    assert len(set(shown[0])) == 3 and shown[0][0] == 7
    assert shown[1] == shown[0]


def test_early_fusion_moves_a_moving_tracks_returns_and_leaves_out_the_ego_where_it_was_at_capture():
    """The ego drove from world x 0 (t 0.5 s, when the unit captured) to x 8 (t 1 s). Of the
    unit's returns: one on the ego where it was (left out), one on the road behind it (kept as
    it is), one on a car at 10 m/s (moved 5 m)."""
    cloud = np.array([[0.5, 0.2, -0.5, 1.0], [-5.0, 0.0, -1.5, 2.0], [20.0, 5.0, -0.5, 3.0]], np.float32)
    sent = HybridFrame("rsu-0", 0, 500_000, T_INF_WORLD, points=PointChannel.of_cloud(cloud),
                       **box_channel(moving_car(20.0, 5.0, 10.0, 3)), fusion="early")
    merged = {}
    for flow in (True, False):
        union = CloudReader()
        pipeline = VehiclePipeline("early", None, 0, CloudReader(), union_perception=union, flow=flow)
        pipeline.fuse(sensor_at(500_000, 0.0))          # the pose history: where the ego was
        sensor = sensor_at(1_000_000, 8.0)
        pipeline.fuse(sensor, [unit_view(sent, sensor)])
        merged[flow] = union.clouds[-1]
    np.testing.assert_allclose(merged[True], [[-13.0, 0.0, -1.5, 2.0], [17.0, 5.0, -0.5, 3.0]], atol=0.01)
    np.testing.assert_allclose(merged[False], [[-13.0, 0.0, -1.5, 2.0], [12.0, 5.0, -0.5, 3.0]], atol=0.01)


def test_the_pose_history_interpolates_the_position_and_keeps_what_it_is_asked_to():
    poses = PoseHistory(keep_us=1_000_000)
    assert poses.at(0) is None
    for t_us, x, yaw in ((0, 0.0, 0.0), (100_000, 1.0, 0.1), (1_100_000, 11.0, 0.2)):
        poses.add(t_us, yaw_transform(x, 2.0, 0.0, yaw))
    assert poses.times == [100_000, 1_100_000]   # the first was over a second before the newest
    np.testing.assert_allclose(poses.at(400_000), yaw_transform(4.0, 2.0, 0.0, 0.1))   # the nearer one's turn
    np.testing.assert_allclose(poses.at(900_000)[:3, 3], [9.0, 2.0, 0.0])
    np.testing.assert_allclose(poses.at(0), poses.poses[0])          # before the oldest: the oldest
    np.testing.assert_allclose(poses.at(2_000_000), poses.poses[-1])
    # where it was at 0.6 s (x 6 m, the newer frame's turn) seen from where it is at 1.1 s: 5 m back
    # along the world's x, in the axes of its 0.2 rad turn
    np.testing.assert_allclose(poses.seen_from(600_000, poses.poses[-1]),
                               yaw_transform(-5.0 * np.cos(0.2), 5.0 * np.sin(0.2), 0.0, 0.0), atol=1e-9)
    assert PoseHistory(keep_us=1).seen_from(0, np.eye(4)) is None


def test_an_object_keeps_its_id_when_the_vehicles_track_of_it_takes_over_and_with_no_unit_data():
    ids = FusedIds()
    union_only, _ = ids.assign(car(30.0, 0.0, 5), Detections.empty())   # the union's track 5, the vehicle sees nothing
    assert union_only.track_ids.tolist() == [5 + INFRA_TRACK_OFFSET]
    both, from_infra = ids.assign(car(20.0, 0.0, 5), car(20.3, 0.0, 7))  # now the vehicle's track 7 too
    assert both.track_ids.tolist() == [5 + INFRA_TRACK_OFFSET] and from_infra.tolist() == [False]
    alone = ids.alone(Fused(car(10.0, 0.0, 7), None, None, None))       # a frame with nothing from a unit
    assert alone.detections.track_ids.tolist() == [5 + INFRA_TRACK_OFFSET] and alone.from_infra.tolist() == [False]

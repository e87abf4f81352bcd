"""Early fusion of raw point clouds: the unit sends its cloud when its backend reads points, the
vehicle merges it through the pose chain and runs its second backend instance on the union, and
a vehicle whose backend reads no points refuses such frames, counted."""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import ClassVar

import numpy as np
import pytest

from infra_node.producer import HybridProducer
from models import bev_features
from models.fusion_modes.early import compensated, crop_to_grid, merge_clouds, unit_cloud
from models.detections import Detections
from models.perception import SensorFrame
from protocol.codec import encode
from protocol.messages import OCCUPANCY_SHAPE, POINT_STEP_M, FeatureChannel, HybridFrame, PointChannel
from protocol.process import Timeline
from protocol.transport import hybrid_key
from scenarios.dataset import INFRASTRUCTURE
from scenarios.geometry import INFRA_GRID, yaw_transform
from scenarios.pcd import write_pcd
from vehicle_node.config import VehicleConfig
from vehicle_node.inbox import Arrival
from vehicle_node.intake import Intake
from vehicle_node.pipeline import UnitView, VehiclePipeline


def car(x: float, y: float, track_id: int) -> Detections:
    return Detections(np.array([[x, y, -0.9, 4.5, 1.8, 1.6, 0.0]]), np.zeros((1, 2)), np.array([0.9]),
                      np.array([0]), np.array([track_id]))


@dataclass
class CloudReader:
    """A backend that reads points: it keeps every cloud it is given and answers ``found``."""

    reads_points: ClassVar[bool] = True
    weights_stack: ClassVar[str] = "emulated"
    found: Detections = field(default_factory=Detections.empty)
    clouds: list = field(default_factory=list)

    def read(self, frame: SensorFrame) -> SensorFrame:
        return frame.with_cloud()

    def perceive(self, frame: SensorFrame) -> Detections:
        self.clouds.append(frame.cloud())
        return self.found

    def obstacles(self, frame: SensorFrame) -> np.ndarray:
        return np.zeros((0, 7))

    def summary(self) -> dict:
        return {"backend": "cloud-reader"}


# the unit 10 m ahead and 5 m right of the vehicle, turned a quarter left, its sensor 1.5 m higher
T_INF_VEH = yaw_transform(10.0, -5.0, 1.5, np.pi / 2)
OWN_CLOUD = np.array([[1.0, 1.0, 1.0, 9.0]], np.float32)
UNIT_CLOUD = np.array([[2.0, 3.0, 0.5, 40.0],     # -> (10 - 3, -5 + 2, 2.0) = (7, -3, 2)
                       [5.2, 9.5, -1.5, 80.0]],   # -> (0.5, 0.2, 0): on the ego itself, left out
                      np.float32)


def test_a_units_cloud_merges_through_its_pose_chain_without_its_returns_off_the_ego():
    merged = merge_clouds(OWN_CLOUD, [unit_cloud(UNIT_CLOUD, T_INF_VEH)])
    assert merged.dtype == np.float32
    np.testing.assert_allclose(merged, [[1.0, 1.0, 1.0, 9.0], [7.0, -3.0, 2.0, 40.0]], atol=1e-5)


def test_the_returns_of_a_moving_track_move_along_its_velocity_over_the_age_and_nothing_else_does():
    cloud = np.array([[10.0, 0.0, -0.9, 1.0],    # inside the moving car
                      [12.4, 0.5, -0.5, 2.0],    # inside its box grown by the margin
                      [13.0, 0.0, -0.9, 3.0],    # beyond it
                      [30.0, 5.0, -0.9, 4.0]], np.float32)   # inside the parked car
    tracked = Detections(np.array([[10.0, 0.0, -0.9, 4.5, 1.8, 1.6, 0.0], [30.0, 5.0, -0.9, 4.5, 1.8, 1.6, 0.0]]),
                         np.array([[8.0, -2.0], [0.1, 0.0]]), np.array([0.9, 0.9]), np.array([0, 0]),
                         np.array([1, 2]))
    moved = compensated(cloud, tracked, 0.25)
    np.testing.assert_allclose(moved, [[12.0, -0.5, -0.9, 1.0], [14.4, 0.0, -0.5, 2.0], [13.0, 0.0, -0.9, 3.0],
                                       [30.0, 5.0, -0.9, 4.0]], atol=1e-6)
    np.testing.assert_array_equal(compensated(cloud, tracked, 0.0), cloud)   # no age, or compensation off


def test_the_units_returns_off_where_the_ego_was_at_its_capture_are_left_out():
    # the ego was 6 m behind where it is now when the unit captured its cloud (identity chain)
    then = yaw_transform(-6.0, 0.0, 0.0, 0.0)
    cloud = np.array([[-6.5, 0.3, 0.0, 1.0], [-12.0, 0.0, 0.0, 2.0], [0.4, 0.2, 0.0, 3.0]], np.float32)
    np.testing.assert_array_equal(unit_cloud(cloud, np.eye(4), T_ego_then=then)[:, 3], [2.0])
    np.testing.assert_array_equal(unit_cloud(cloud, np.eye(4))[:, 3], [1.0, 2.0])   # without the ego's history


def test_the_vehicle_runs_its_second_backend_on_the_merged_cloud_and_keeps_its_own_ids():
    own, union = CloudReader(found=car(20.0, 0.0, 7)), CloudReader()
    union.found = Detections(np.array([[20.3, 0.1, -0.9, 4.5, 1.8, 1.6, 0.0], [7.0, -3.0, -0.9, 4.5, 1.8, 1.6, 0.0]]),
                             np.zeros((2, 2)), np.array([0.9, 0.8]), np.array([0, 0]), np.array([55, 56]))
    pipeline = VehiclePipeline("early", None, 0, own, union_perception=union)
    sensor = SensorFrame("vehicle", "000001", np.eye(4), 1_000_000, points=OWN_CLOUD)
    unit = UnitView(HybridFrame("rsu-0", 3, 900_000, np.eye(4), points=PointChannel.of_cloud(UNIT_CLOUD),
                                fusion="early"), T_INF_VEH)
    scene = pipeline.fuse(sensor, [unit])
    assert len(own.clouds) == 1 and own.clouds[0] is OWN_CLOUD   # the vehicle's own backend: its own cloud
    expected = merge_clouds(OWN_CLOUD, [unit_cloud(unit.frame.points.cloud(), T_INF_VEH)])
    assert len(union.clouds) == 1
    np.testing.assert_array_equal(union.clouds[0], expected)
    # what it tracks keeps its id; what only the union saw shows the union's track, apart from the vehicle's
    assert scene.detections.track_ids.tolist() == [7, 1_000_056]
    assert scene.from_infra.tolist() == [False, True]
    pipeline.fuse(sensor, [])   # a frame with no unit's cloud never reaches the second backend
    assert len(own.clouds) == 2 and len(union.clouds) == 1


def test_a_unit_whose_backend_reads_points_sends_its_cloud_cropped_to_its_grid(make_root):
    root = make_root()
    dataset = root.dataset()
    frame = dataset.sequence_frames(INFRASTRUCTURE, root.sequence)[0]
    cloud = np.array([[10.0, 2.0, -6.0, 30.0], [99.99, -50.0, -6.5, 200.0],
                      [100.0, 0.0, -6.0, 10.0], [-0.1, 0.0, -6.0, 10.0], [40.0, 50.0, -6.0, 10.0]], np.float32)
    write_pcd(dataset.side_path(frame, frame.pointcloud_path), cloud)
    perception = CloudReader(found=car(30.0, 0.0, 4))
    producer = HybridProducer(dataset, root.sequence, "rsu-0", 0, perception, fusion="early")
    capture = producer.perceive(frame)
    assert len(perception.clouds) == 1   # the file read once, for the backend and for the wire
    sent = producer.frame(5, frame, capture)
    assert sent.fusion == "early" and sent.features is None
    np.testing.assert_allclose(sent.points.cloud(), cloud[:2], atol=POINT_STEP_M / 2 + 1e-5)
    np.testing.assert_array_equal(crop_to_grid(cloud, INFRA_GRID), cloud[:2])
    assert encode(sent).channel_bytes["points"] > 0


@pytest.mark.parametrize("fusion, reads_points", [("early", False), ("early", True), ("none", False)])
def test_a_vehicle_that_reads_no_points_refuses_clouds_and_counts_them(fusion, reads_points, capsys):
    # a vehicle whose backend reads points runs a second instance of it on the merged clouds
    pipeline = VehiclePipeline(fusion, None, 0, CloudReader(), union_perception=CloudReader() if reads_points else None)
    intake = Intake(VehicleConfig(scene="s", fusion=fusion), Timeline("lockstep", t0_us=0, epoch_wall_us=0),
                    fuser=pipeline.fuser)
    for seq in range(2):
        frame = HybridFrame("rsu-0", seq, 1_000_000, np.eye(4), points=PointChannel.of_cloud(UNIT_CLOUD),
                            fusion="early")
        intake.take_in(Arrival(hybrid_key("s", "rsu-0"), encode(frame).payload, None, 0), 1_000_000)
    if reads_points or fusion == "none":   # (a vehicle fusing nothing takes frames in and uses none)
        assert len(intake.held) == 2 and not intake.wire.rejected and intake.wire.bytes_by_channel["points"] > 0
    else:
        assert not intake.held and intake.wire.rejected == {"points_unread": 2}
        assert capsys.readouterr().err.count("reads no points") == 1   # one console line, the rest counted
        assert intake.wire.bytes_by_channel["points"] == 0


@pytest.mark.parametrize("fusion, channels", [("univ2x", ("points",)), ("early", ("points", "features"))])
def test_a_cloud_on_a_frame_that_may_not_carry_it_is_refused_as_no_frame_of_its_mode(fusion, channels):
    made = {"points": PointChannel.of_cloud(UNIT_CLOUD),
            "features": FeatureChannel(np.zeros((*OCCUPANCY_SHAPE, 1), np.float32))}
    frame = HybridFrame("rsu-0", 0, 1_000_000, np.eye(4), fusion=fusion, **{name: made[name] for name in channels})
    intake = Intake(VehicleConfig(scene="s", fusion=fusion), Timeline("lockstep", t0_us=0, epoch_wall_us=0))
    intake.take_in(Arrival(hybrid_key("s", "rsu-0"), encode(frame).payload, None, 0), 1_000_000)
    assert not intake.held and intake.wire.rejected == {"fusion_kind": 1}


def test_a_rendered_maps_cells_move_along_the_velocity_they_hold_and_static_ones_stay():
    moving, parked = car(20.0, 0.0, 1), car(40.0, 10.0, 2)
    moving = replace(moving, velocities=np.array([[6.0, -2.0]]))
    rendered = bev_features.render(Detections.concatenate([moving, parked]), INFRA_GRID)
    decoded = bev_features.decode(bev_features.moved(rendered, INFRA_GRID, 0.5), INFRA_GRID)
    order = np.argsort(decoded.boxes[:, 0])
    np.testing.assert_allclose(decoded.boxes[order, :2], [[23.0, -1.0], [40.0, 10.0]], atol=1e-5)
    before = bev_features.decode(rendered, INFRA_GRID)   # the object moved whole: its peak with it
    np.testing.assert_allclose(decoded.scores[order], before.scores[np.argsort(before.boxes[:, 0])], atol=1e-6)
    assert bev_features.moved(rendered, INFRA_GRID, 0.0) is rendered    # no age, or compensation off
    # a car driving onto the parked one's cells: the hotter keeps them
    onto = replace(car(37.0, 10.0, 3), velocities=np.array([[6.0, 0.0]]), scores=np.array([0.5]))
    both = bev_features.render(Detections.concatenate([onto, parked]), INFRA_GRID)
    landed = bev_features.moved(both, INFRA_GRID, 0.5)
    cell = tuple(np.floor(INFRA_GRID.to_pixels([40.0, 10.0])).astype(int)[::-1])
    assert landed[cell][bev_features.HEAT] == both[cell][bev_features.HEAT] > 0.5
    off = replace(car(99.0, 0.0, 4), velocities=np.array([[20.0, 0.0]]))   # past the grid's far edge
    assert not bev_features.moved(bev_features.render(off, INFRA_GRID), INFRA_GRID, 0.5)[..., 0].any()


@pytest.mark.parametrize("flow", [True, False])
def test_a_units_rendered_map_is_fused_at_the_vehicles_time(flow):
    pipeline = VehiclePipeline("early", None, 0, CloudReader(), flow=flow)
    unit_car = replace(car(30.0, 0.0, 5), velocities=np.array([[8.0, 0.0]]))
    frame = HybridFrame("rsu-0", 3, 500_000, np.eye(4), fusion="early",
                        features=FeatureChannel(bev_features.render(unit_car, INFRA_GRID)))
    scene = pipeline.fuse(SensorFrame("vehicle", "000001", np.eye(4), 1_000_000, points=OWN_CLOUD),
                          [UnitView(frame, np.eye(4))])
    # half a second old: 4 m further along, or where it was captured with the compensation off
    np.testing.assert_allclose(scene.detections.boxes[:, :2], [[34.0 if flow else 30.0, 0.0]], atol=1e-5)

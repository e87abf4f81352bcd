"""The vehicle's correction of a unit's pose (``models.fusion_modes.placement``) as known
answers: the rigid fit, the pairs it rests on and leaves out, when it refuses, and through the
pipeline a car only the unit sees put where it is, unless ``--no-pose-correction``."""
from __future__ import annotations

import numpy as np
import pytest

from models.detections import Detections
from models.fusion_modes.late import box_channel
from models.fusion_modes.placement import MIN_PAIRS, UNCONFIRMED, Placement, placement, rigid_2d
from protocol.messages import HybridFrame
from scenarios.geometry import invert, transform_points, yaw_transform
from test_baseline_sync import T_INF_WORLD, sensor_at
from test_early_points import CloudReader
from vehicle_node.pipeline import UnitView, VehiclePipeline

ERROR = yaw_transform(0.8, -0.5, 0.0, np.deg2rad(1.0))   # the unit's chain off by this, in the vehicle's frame


def cars(xy, first_id: int = 0) -> Detections:
    xy = np.asarray(xy, np.float64)
    boxes = np.column_stack([xy, np.full(len(xy), -0.9), np.full(len(xy), 4.5), np.full(len(xy), 1.8),
                             np.full(len(xy), 1.6), np.zeros(len(xy))])
    return Detections(boxes, np.zeros((len(xy), 2)), np.full(len(xy), 0.9), np.zeros(len(xy), np.int64),
                      np.arange(first_id, first_id + len(xy)))


def test_the_rigid_fit_recovers_a_turn_and_a_shift():
    src = np.array([[10.0, 0.0], [20.0, 5.0], [-5.0, 12.0], [30.0, -8.0]])
    c, s = np.cos(np.deg2rad(2.0)), np.sin(np.deg2rad(2.0))
    yaw, shift = rigid_2d(src, src @ np.array([[c, s], [-s, c]]) + [0.5, -0.3])
    assert np.rad2deg(yaw) == pytest.approx(2.0) and shift == pytest.approx([0.5, -0.3])


def test_the_placement_rests_on_the_pairs_that_agree_and_refuses_what_no_pose_error_explains():
    own = cars([[20.0, 5.0], [30.0, -6.0], [15.0, -3.0], [40.0, 8.0], [25.0, 12.0]])
    theirs = own.transformed(ERROR)
    theirs.boxes[4, :2] += [1.8, 0.0]    # one the unit misplaced on its own: not a pose error
    found = placement(own, theirs)
    assert found.pairs == 4
    np.testing.assert_allclose(found.correction @ ERROR, np.eye(4), atol=1e-9)
    assert placement(own.subset(np.arange(MIN_PAIRS - 1)), theirs.subset(np.arange(MIN_PAIRS - 1))) == UNCONFIRMED
    far = own.transformed(yaw_transform(0.0, 0.0, 0.0, np.deg2rad(5.0)))   # 5 degrees: more than a pose error
    assert placement(own, far) == UNCONFIRMED
    assert placement(own, own).pairs == 5 and placement(own, own).shift_m == pytest.approx((0.0, 0.0))
    # off by the detections' own noise only: the chain stands, confirmed
    noise = np.random.default_rng(4).normal(0.0, 0.2, own.boxes.shape) * [1, 1, 0, 0, 0, 0, 0]
    jittered = Detections(own.boxes + noise, own.velocities, own.scores, own.classes, own.track_ids)
    assert placement(own, jittered) == Placement((0.0, 0.0), 0.0, 5)


@pytest.mark.parametrize("correct", [True, False])
def test_a_units_car_lands_where_it_is_once_its_pose_is_corrected(correct):
    """Late fusion; the vehicle at world x 10 and the unit at the world's origin, its chain off by
    0.8 m, -0.5 m and 1 degree. Four parked cars both see place it; the fifth, at world (60, 2),
    only the unit sees: at (50, 2) in the vehicle's frame when corrected, 0.84 m off not."""
    world = [[30.0, 5.0], [40.0, -6.0], [25.0, -3.0], [50.0, 8.0]]
    sensor = sensor_at(1_000_000, 10.0)
    own = cars(np.asarray(world) - [10.0, 0.0])
    sent = HybridFrame("rsu-0", 0, 900_000, T_INF_WORLD, **box_channel(cars([*world, [60.0, 2.0]], first_id=50)),
                       fusion="late")
    truly = invert(sensor.T_sensor_world) @ T_INF_WORLD
    pipeline = VehiclePipeline("late", None, 0, CloudReader(found=own), pose_correction=correct)
    scene = pipeline.fuse(sensor, [UnitView(sent, ERROR @ truly)])
    only_unit = scene.detections.boxes[scene.from_infra, :2]
    assert len(only_unit) == 1
    off = np.linalg.norm(only_unit[0] - [50.0, 2.0])
    if correct:
        assert off < 1e-6 and scene.unit_placement["rsu-0"].pairs == 4
        assert scene.unit_placement["rsu-0"].turn_deg == pytest.approx(-1.0)
    else:
        assert off == pytest.approx(np.linalg.norm(transform_points(ERROR, np.array([[50.0, 2.0, 0.0]]))[0, :2]
                                                   - [50.0, 2.0]))
        assert off > 0.8 and scene.unit_placement["rsu-0"] == UNCONFIRMED

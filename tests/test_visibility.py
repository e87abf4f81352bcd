"""The LiDAR ray caster and the labels it gives, on hand-made layouts with known answers."""
from __future__ import annotations

import numpy as np
import pytest

from scenarios.geometry import inside_box, invert, transform_boxes, yaw_transform
from scenarios.synthetic.lidar import AGENT_MARGIN, COORDINATE_STEP, PANDAR40, ROADSIDE300, cast
from scenarios.synthetic.sensors import MIN_POINTS, SensorSpec, visibility

ROOF_HEIGHT, POLE_HEIGHT = 1.95, 6.5
ROOF = SensorSpec(height=ROOF_HEIGHT, fov=2 * np.pi, default_range=80.0, ranges={"pedestrian": 50.0})
POLE = SensorSpec(height=POLE_HEIGHT, fov=np.deg2rad(100.0), default_range=120.0)
CAR = (4.5, 1.8, 1.5)
BUS = (11.5, 2.6, 3.2)
PED = (0.6, 0.6, 1.7)
ASPHALT = 0.08


def boxes_on_ground(height: float, *objects) -> np.ndarray:
    """(x, y, (l, w, h), yaw) standing on the ground ``height`` below the sensor -> (N, 7) boxes."""
    return np.array([[x, y, -height + size[2] / 2, *size, yaw] for x, y, size, yaw in objects]).reshape(-1, 7)


def scan(model, height, boxes, seed=0):
    n = len(boxes)
    return cast(model, height, boxes, np.full(n, 0.3), np.full(n, AGENT_MARGIN),
                lambda xy: np.full(len(xy), ASPHALT), np.random.default_rng(seed))


def labels(model, height, spec, boxes, categories, seed=0):
    result = scan(model, height, boxes, seed)
    return result, visibility(result, spec, boxes, categories)


def test_a_box_at_a_known_range_and_bearing_is_hit_on_its_near_face():
    bearing, centre = np.deg2rad(30.0), 20.0
    u = np.array([np.cos(bearing), np.sin(bearing)])
    box = boxes_on_ground(ROOF_HEIGHT, (*(centre * u), CAR, bearing))  # facing away: its back towards the sensor
    result = scan(PANDAR40, ROOF_HEIGHT, box)
    p = result.points
    tolerance = PANDAR40.range_clip + COORDINATE_STEP
    above_ground = p[:, 2] + ROOF_HEIGHT > tolerance
    inside = inside_box(box[0], p)
    assert inside.sum() == result.in_box[0] > 100
    assert inside[above_ground].all()  # nothing but the car stands on the ground
    # every return in its box lies on its near faces, AGENT_MARGIN inside the box, within the noise: the
    # back, and the roof (the sensor is above it); or on the ground at its foot
    back = np.abs(p[:, :2] @ u - (centre - CAR[0] / 2 + AGENT_MARGIN)) <= tolerance
    roof = np.abs(p[:, 2] - (-ROOF_HEIGHT + CAR[2] - AGENT_MARGIN)) <= tolerance
    assert (back | roof | ~above_ground)[inside].all() and back[inside].sum() > 0.5 * inside.sum()
    assert roof[inside].sum() > 0
    half_angle = np.arctan2(CAR[1] / 2, centre - CAR[0] / 2)
    assert np.abs(np.arctan2(p[inside, 1], p[inside, 0]) - bearing).max() < half_angle
    # and about as many returns as the rays its face covers, less the dropout
    assert result.silhouette[0] == result.first_hit[0]
    assert 0.9 * result.silhouette[0] <= result.in_box[0] <= result.silhouette[0]


@pytest.mark.parametrize("model, height", [(PANDAR40, ROOF_HEIGHT), (ROADSIDE300, POLE_HEIGHT)])
def test_the_ground_is_at_the_sensors_height(model, height):
    p = scan(model, height, np.zeros((0, 7))).points
    assert len(p) > 10_000
    assert np.abs(p[:, 2] + height).max() <= model.range_clip + COORDINATE_STEP
    assert np.hypot(p[:, 0], p[:, 1]).max() <= model.max_range
    # dark asphalt at grazing incidence fades out with range: nearly all the ground is well inside the range
    assert np.quantile(np.hypot(p[:, 0], p[:, 1]), 0.999) < 0.5 * model.max_range
    if model is ROADSIDE300:
        assert np.abs(np.arctan2(p[:, 1], p[:, 0])).max() <= np.deg2rad(50.0)


def test_the_field_of_view_of_the_spinning_and_the_roadside_sensor():
    boxes = boxes_on_ground(POLE_HEIGHT, (-15.0, 0.0, CAR, 0.0), (15.0, 0.0, CAR, 0.0))
    pole = scan(ROADSIDE300, POLE_HEIGHT, boxes)
    assert pole.in_box[0] == 0 and pole.in_box[1] > MIN_POINTS  # behind a 100 degree sensor
    roof = scan(PANDAR40, ROOF_HEIGHT, boxes_on_ground(ROOF_HEIGHT, (-15.0, 0.0, CAR, 0.0), (15.0, 0.0, CAR, 0.0)))
    assert (roof.in_box > MIN_POINTS).all()  # 360 degrees


def test_a_pedestrian_behind_a_bus_is_hidden_from_the_roof_but_not_from_a_pole():
    world = boxes_on_ground(0.0, (20.0, 0.0, BUS, 0.0), (30.0, 0.0, PED, 0.0))  # on the ground at z = 0
    roof_frame = world.copy()
    roof_frame[:, 2] -= ROOF_HEIGHT
    roof, roof_vis = labels(PANDAR40, ROOF_HEIGHT, ROOF, roof_frame, ["car", "pedestrian"])
    assert roof_vis.visible[0] and not roof_vis.visible[1]
    assert roof.in_box[1] == 0 and roof.hit_share[1] == 0.0 and roof.silhouette[1] > 0
    # the same scene seen from a pole 30 m to the side, looking at it
    T_pole_world = yaw_transform(30.0, 30.0, POLE_HEIGHT, -np.pi / 2)
    pole_frame = transform_boxes(invert(T_pole_world), world)
    pole, pole_vis = labels(ROADSIDE300, POLE_HEIGHT, POLE, pole_frame, ["car", "pedestrian"])
    assert pole_vis.visible.all() and pole.in_box[1] >= 20
    assert pole_vis.occluded_state[1] == 0


def test_a_car_behind_a_car_is_partly_seen_over_it():
    boxes = boxes_on_ground(ROOF_HEIGHT, (10.0, 0.0, CAR, 0.0), (20.0, 0.0, CAR, 0.0))
    result, vis = labels(PANDAR40, ROOF_HEIGHT, ROOF, boxes, ["car", "car"])
    assert vis.fraction[0] == 1.0 and vis.occluded_state[0] == 0
    assert 0.0 < vis.fraction[1] < 0.8 and vis.occluded_state[1] in (1, 2)
    assert vis.visible[1]  # its roof, over the car in front


def test_labels_need_min_points_within_the_annotated_range():
    boxes = boxes_on_ground(ROOF_HEIGHT, (60.0, 0.0, PED, 0.0), (60.0, 5.0, CAR, 0.0), (-10.0, 0.0, CAR, 0.0),
                            (150.0, -30.0, (0.4, 0.4, 0.7), 0.0))
    result, vis = labels(PANDAR40, ROOF_HEIGHT, ROOF, boxes, ["pedestrian", "car", "car", "traffic_cone"])
    assert result.in_box[0] >= MIN_POINTS and not vis.visible[0]  # points, but pedestrians are labelled to 50 m
    assert list(vis.visible[1:3]) == [True, True]
    assert result.in_box[3] < MIN_POINTS and not vis.visible[3]  # a cone at 150 m: a stray point or two


def test_the_carrier_is_met_by_no_ray():
    boxes = boxes_on_ground(ROOF_HEIGHT, (0.0, 0.0, BUS, 0.0), (20.0, 0.0, PED, 0.0))
    result = scan(PANDAR40, ROOF_HEIGHT, boxes)
    assert result.in_box[0] == 0 and result.silhouette[0] == 0 and result.in_box[1] >= MIN_POINTS


def test_truncation_at_the_edge_of_the_field_of_view():
    # a bus straddling the 50 degree edge of the pole's view
    edge = np.deg2rad(50.0)
    boxes = boxes_on_ground(POLE_HEIGHT, (20.0 * np.cos(edge), 20.0 * np.sin(edge), BUS, np.pi / 2 + edge))
    result, vis = labels(ROADSIDE300, POLE_HEIGHT, POLE, boxes, ["car"])
    assert vis.truncated[0] and vis.visible[0]
    inside = np.abs(np.arctan2(result.points[:, 1], result.points[:, 0])) <= edge
    assert inside.all()


def test_a_scan_is_a_function_of_its_generator():
    boxes = boxes_on_ground(ROOF_HEIGHT, (12.0, 3.0, CAR, 0.4))
    a, b, c = (scan(PANDAR40, ROOF_HEIGHT, boxes, seed) for seed in (5, 5, 6))
    np.testing.assert_array_equal(a.points, b.points)
    assert len(a.points) != len(c.points) or not np.array_equal(a.points, c.points)


@pytest.mark.parametrize("model, height", [(PANDAR40, ROOF_HEIGHT), (ROADSIDE300, POLE_HEIGHT)])
def test_the_figures_are_the_same_without_the_points(model, height):
    """Tracing only the targets' windows gives what the whole sweep gives, boxes behind the
    spinning sensor's seam, beyond reach and merely occluding ones included."""
    rng = np.random.default_rng(7)
    n = 40
    xy = rng.uniform(-90.0, 90.0, (n, 2))
    xy[:3] = [[-20.0, 0.3], [-35.0, -0.2], [8.0, 30.0]]  # across the seam at 180 degrees, and near
    sizes = np.array([CAR, BUS, PED])[rng.integers(0, 3, n)]
    boxes = boxes_on_ground(height, *[(x, y, tuple(sz), yaw) for (x, y), sz, yaw in
                                      zip(xy, sizes, rng.uniform(-np.pi, np.pi, n))])
    figures = []
    for with_points in (True, False):
        result = cast(model, height, boxes, np.full(n, 0.3), np.full(n, AGENT_MARGIN),
                      lambda q: np.where(np.abs(q[:, 1]) < 3.0, 0.55, ASPHALT), np.random.default_rng(11),
                      with_points, targets=30, reach=70.0)
        figures.append(result)
    whole, windows_only = figures
    assert len(whole.points) > 10_000 and len(windows_only.points) == 0
    for name in ("in_box", "silhouette", "first_hit", "truncated"):
        np.testing.assert_array_equal(getattr(whole, name), getattr(windows_only, name), err_msg=name)
    assert (whole.in_box[:30] >= MIN_POINTS).sum() >= 3 and whole.in_box[30:].sum() == 0

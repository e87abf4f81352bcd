"""The sensor model on hand-made layouts with known answers."""
from __future__ import annotations

import numpy as np

from scenarios.synthetic.sensors import SensorSpec, visibility

ROOF = SensorSpec(height=1.95, fov=2 * np.pi, default_range=80.0, ranges={"pedestrian": 50.0})
POLE = SensorSpec(height=6.5, fov=np.deg2rad(100.0), default_range=120.0)
CAR = (4.5, 1.8, 1.5)
BUS = (11.5, 2.6, 3.2)
PED = (0.6, 0.6, 1.7)


def ground(*objects):
    """(x, y, (l, w, h), yaw) -> rows of (x, y, l, w, h, yaw)."""
    return np.array([[x, y, *size, yaw] for x, y, size, yaw in objects])


def test_a_pedestrian_behind_a_bus_is_hidden_from_the_roof_but_not_from_a_pole():
    boxes = ground((20.0, 0.0, BUS, 0.0), (30.0, 0.0, PED, 0.0))
    roof = visibility(np.zeros(2), 0.0, ROOF, boxes, ["car", "pedestrian"])
    assert roof.visible[0] and not roof.visible[1] and roof.fraction[1] == 0.0
    # the same scene seen from a pole 30 m to the side
    pole = visibility(np.array([30.0, 30.0]), -np.pi / 2, POLE, boxes, ["car", "pedestrian"])
    assert pole.visible.all()


def test_a_car_behind_a_car_is_partly_seen_over_it():
    boxes = ground((10.0, 0.0, CAR, 0.0), (20.0, 0.0, CAR, 0.0))
    vis = visibility(np.zeros(2), 0.0, ROOF, boxes, ["car", "car"])
    assert vis.fraction[0] == 1.0
    assert 0.0 < vis.fraction[1] < 0.8 and vis.occluded_state[1] in (1, 2)


def test_range_per_class_and_field_of_view():
    boxes = ground((60.0, 0.0, PED, 0.0), (60.0, 5.0, CAR, 0.0), (-10.0, 0.0, CAR, 0.0))
    vis = visibility(np.zeros(2), 0.0, ROOF, boxes, ["pedestrian", "car", "car"])
    assert list(vis.visible) == [False, True, True]  # pedestrians only to 50 m, a 360 degree sensor
    narrow = visibility(np.zeros(2), 0.0, POLE, boxes, ["pedestrian", "car", "car"])
    assert not narrow.visible[2]  # behind a 100 degree sensor


def test_the_carrier_neither_is_seen_nor_occludes():
    boxes = ground((0.0, 0.0, BUS, 0.0), (20.0, 0.0, PED, 0.0))
    vis = visibility(np.zeros(2), 0.0, ROOF, boxes, ["car", "pedestrian"], exclude=0)
    assert not vis.visible[0] and vis.visible[1]


def test_truncation_at_the_edge_of_the_field_of_view():
    # a bus straddling the 50 degree edge of the pole's view
    edge = np.deg2rad(50.0)
    boxes = ground((20.0 * np.cos(edge), 20.0 * np.sin(edge), BUS, np.pi / 2 + edge))
    vis = visibility(np.zeros(2), 0.0, POLE, boxes, ["car"])
    assert vis.truncated[0] and 0.0 < vis.fraction[0] < 1.0

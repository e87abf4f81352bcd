"""The corridor scene: two roadside units and four connected vehicles in one root, in the data
set's format (each unit an infrastructure sequence, each vehicle a vehicle sequence, a pairing
record per vehicle frame per unit), and how node ids name them."""
from __future__ import annotations

import json

import numpy as np
import pytest

from scenarios.dataset import INFRASTRUCTURE, VEHICLE
from scenarios.geometry import invert, transform_points
from scenarios.resolve import SceneError, resolve_scene
from scenarios.synthetic.corridor import build_corridor
from scenarios.synthetic.writer import GroundTruth, track_id

SCENE = "corridor@3s"   # the scene tests/test_fleet.py runs: one generation for both


@pytest.fixture(scope="session")
def corridor():
    return resolve_scene(SCENE)


def test_units_and_vehicles_are_sequences_paired_per_unit(corridor):
    dataset = corridor.open()
    vehicles = sorted(dataset.sequences)
    assert len(vehicles) == 4 and corridor.sequence == vehicles[0]
    units = dataset.units(corridor.sequence)
    assert len(units) == 2
    for sequence in vehicles:
        assert dataset.units(sequence) == units
        frames = dataset.sequence_frames(VEHICLE, sequence)
        assert len(frames) in (30, 31)  # 3 s at 10 Hz, the last capture jittered either side of 3 s
        for frame in frames:
            pairs = dataset.pairs_of(frame.frame_id)
            assert [p.infrastructure_sequence for p in pairs] == units
            for p in pairs:
                assert dataset.frame(INFRASTRUCTURE, p.infrastructure_frame).sequence == p.infrastructure_sequence
            assert dataset.pair(frame.frame_id) is pairs[0]   # a single pair asked for: the first unit's
    poses = [dataset.calibration(dataset.sequence_frames(INFRASTRUCTURE, u)[0]).T_sensor_world for u in units]
    assert np.linalg.norm(poses[0][:2, 3] - poses[1][:2, 3]) > 100.0   # two intersections, two poles


def test_node_ids_name_sequences(corridor):
    dataset = corridor.open()
    vehicles, units = sorted(dataset.sequences), dataset.units(corridor.sequence)
    assert [corridor.for_vehicle(f"veh-{k}").sequence for k in range(4)] == vehicles
    assert corridor.for_vehicle("ego").sequence == corridor.sequence
    assert [corridor.unit_sequence(f"rsu-{k}") for k in range(2)] == units
    with pytest.raises(SceneError, match="veh-0 to veh-3"):
        corridor.for_vehicle("veh-4")
    with pytest.raises(SceneError, match="rsu-0, rsu-1"):
        corridor.unit_sequence("north")


def test_a_root_with_one_unit_takes_any_unit_id():
    one_unit = resolve_scene("occluded-crossing@6s")   # the scene most tests run on, generated once
    assert one_unit.open().units(one_unit.sequence) == [one_unit.sequence]
    assert one_unit.unit_sequence("rsu-0") == one_unit.unit_sequence("north") == one_unit.sequence
    assert one_unit.for_vehicle("veh-0").sequence == one_unit.sequence


def test_each_side_sees_the_other_connected_vehicles_and_units_number_their_own_tracks(corridor):
    """A connected vehicle is an agent to everyone else: in the other vehicles' labels where
    they see it, never in its own; each unit's track ids lie in its own range."""
    dataset = corridor.open()
    scene = build_corridor("corridor", 0, 3.0)
    truth = GroundTruth(scene)
    vehicles = sorted(dataset.sequences)
    seen_connected = set()
    for v, sequence in enumerate(vehicles):
        for frame in dataset.sequence_frames(VEHICLE, sequence)[::5]:
            ids = {o.track_id for o in dataset.labels(frame).objects}
            assert track_id("veh", v) not in ids
            seen_connected |= {(v, w) for w in range(4) if track_id("veh", w) in ids}
    assert len(seen_connected) >= 4
    for u, unit in enumerate(dataset.units(corridor.sequence)):
        for frame in dataset.sequence_frames(INFRASTRUCTURE, unit)[::10]:
            for o in dataset.labels(frame).objects:
                assert int(o.track_id) // 10000 == 2 + u
    # the cooperative labels of a vehicle frame are where the agents truly are, in that vehicle's frame
    frame = dataset.sequence_frames(VEHICLE, vehicles[2])[20]
    T_veh_world = truth.ego_lidar_pose(2.0, scene.connected[2])   # frame 20 at 10 Hz, give or take its jitter
    coop = json.loads((dataset.root / dataset.pair(frame.frame_id).label_path).read_text())
    assert coop and all(o["veh_frame_id"] == frame.frame_id for o in coop)
    boxes, _, _ = truth.at(2.0)
    for o in coop[:5]:
        agent = int(o["track_id"])
        xy = transform_points(invert(T_veh_world), np.c_[boxes[agent:agent + 1, :2], [[0.0]]])[0, :2]
        assert np.hypot(xy[0] - o["3d_location"]["x"], xy[1] - o["3d_location"]["y"]) < 1.0

"""Synthetic scenes: written in the data set's format, read back at the right place, and what they must hold."""
from __future__ import annotations

import hashlib
import multiprocessing
import shutil
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from scenarios.dataset import INFRASTRUCTURE, SIDE_DIRS, VEHICLE, Dataset
from scenarios.resolve import resolve_scene
from scenarios.ego import EgoTrack
from evaluation.detection import bev_iou
from scenarios.geometry import VEHICLE_GRID, inside_box, invert, transform_boxes, wrap_angle
from scenarios.summary import summarize
from scenarios.synthetic.scenes import BUILTIN_SCENES, HIDDEN_PEDESTRIAN, INFRA_SENSOR, VEHICLE_SENSOR, build_scene
from scenarios.synthetic.sensors import MIN_POINTS
from scenarios.synthetic.traffic import PEDESTRIAN
from scenarios.synthetic.writer import GroundTruth, capture_times, track_id, write_scene


CLOUDS = "occluded-crossing@6s+clouds"  # the hidden pedestrian's frames, with both sides' point clouds


def _built(name: str):
    """A built-in scene at seed 0, or CLOUDS built and written with its point clouds."""
    if name != CLOUDS:
        return build_scene(name, 0)
    scene, root = build_scene("occluded-crossing", 0, first_s=6.0), Path(tempfile.mkdtemp(prefix="clouds-"))
    return scene, root, write_scene(scene, root, first_s=6.0, pointclouds=True)


WHOLE = "occluded-crossing"  # as the session's scene cache holds it: other modules' runs share it


@pytest.fixture(scope="module")
def built():
    """Every built-in scene at seed 0 (``scenes``: name -> scene), CLOUDS (``clouds``: scene,
    dataset, capture times) and WHOLE resolved (``whole``: its dataset), two at a time (each
    takes seconds)."""
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        resolved = pool.submit(resolve_scene, WHOLE)
        runs = {name: pool.submit(_built, name) for name in [CLOUDS, *BUILTIN_SCENES]}
        scenes = {name: run.result() for name, run in runs.items()}
        whole = resolved.result().open()
    scene, root, times = scenes[CLOUDS]
    del scenes[CLOUDS]
    yield SimpleNamespace(scenes=scenes, clouds=(scene, Dataset(root), times), whole=whole)
    shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="module")
def occluded(built):
    """WHOLE, without point clouds: scene, dataset, capture times."""
    scene = built.scenes[WHOLE]
    return scene, built.whole, capture_times(scene)


def _label_of(labels, tid):
    found = [o for o in labels.objects if o.track_id == tid]
    assert len(found) == 1, f"track {tid} appears {len(found)} times"
    return np.array(found[0].box)


def _assert_same_box(a, b):
    np.testing.assert_allclose(a[:6], b[:6], atol=1e-6)
    assert abs(wrap_angle(a[6] - b[6])) < 1e-6


def test_world_box_reads_back_in_both_frames(occluded):
    scene, ds, times = occluded
    truth = GroundTruth(scene)
    checked = 0
    for pair in ds.pairs[::15]:
        t_v = times["vehicle"][pair.vehicle_frame]
        t_i = times["infrastructure"][pair.infrastructure_frame]
        veh_labels = ds.labels(ds.frame(VEHICLE, pair.vehicle_frame))
        inf_labels = ds.labels(ds.frame(INFRASTRUCTURE, pair.infrastructure_frame))
        T_veh_world_true = truth.ego_lidar_pose(t_v)
        T_inf_world = ds.calibration(ds.frame(INFRASTRUCTURE, pair.infrastructure_frame)).T_sensor_world
        # the chain with the pair's offset recovers the true relative pose
        np.testing.assert_allclose(ds.pose_chain(pair).T_inf_veh, invert(T_veh_world_true) @ T_inf_world, atol=1e-6)
        boxes_v, _, active_v = truth.at(t_v)
        boxes_i, _, active_i = truth.at(t_i)
        for o in veh_labels.objects:
            agent = int(o.track_id) - int(track_id("veh", 0))
            assert active_v[agent]
            _assert_same_box(np.array(o.box), transform_boxes(invert(T_veh_world_true), boxes_v[agent])[0])
            checked += 1
        for o in inf_labels.objects:
            agent = int(o.track_id) - int(track_id("inf", 0))
            assert active_i[agent]
            _assert_same_box(np.array(o.box), transform_boxes(invert(T_inf_world), boxes_i[agent])[0])
            checked += 1
        # cooperative labels are the same boxes in the vehicle frame at the vehicle time
        for o in ds.cooperative_labels(pair).objects:
            _assert_same_box(np.array(o.box), transform_boxes(invert(T_veh_world_true), boxes_v[int(o.track_id)])[0])
    assert checked > 100


def test_without_pose_error_the_stored_vehicle_pose_is_the_true_one(tmp_path):
    scene = build_scene("straight", 1, first_s=6.0)
    scene.spec = replace(scene.spec, pose_error=0.0)
    times = write_scene(scene, tmp_path, first_s=6.0, pointclouds=False)
    ds = Dataset(tmp_path)
    truth = GroundTruth(scene)
    for frame in list(ds.frames[VEHICLE].values())[::20]:
        T = ds.calibration(frame).T_sensor_world
        np.testing.assert_allclose(T, truth.ego_lidar_pose(times["vehicle"][frame.frame_id]), atol=1e-6)
        boxes, _, _ = truth.at(times["vehicle"][frame.frame_id])
        for o in ds.labels(frame).objects:
            agent = int(o.track_id) - int(track_id("veh", 0))
            _assert_same_box(np.array(o.box), transform_boxes(invert(T), boxes[agent])[0])
    assert all(p.system_error_offset == (0.0, 0.0) for p in ds.pairs)


def _tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_output_is_a_pure_function_of_scene_and_seed(tmp_path):
    for folder, seed in (("once", 0), ("again", 0), ("other", 1)):  # the first seconds, written from scratch
        write_scene(build_scene("right-turn", seed, first_s=1.0), tmp_path / folder, first_s=1.0)
    assert len(list((tmp_path / "once").rglob("*.pcd"))) >= 18  # the point clouds too
    assert _tree_digest(tmp_path / "again") == _tree_digest(tmp_path / "once")
    assert _tree_digest(tmp_path / "other") != _tree_digest(tmp_path / "once")


def test_occluded_crossing_has_agents_only_the_infrastructure_sees(occluded):
    scene, ds, _ = occluded
    summary = summarize(ds)
    assert summary["infra_only_share"][ds.sequences[0]] > 0.05
    # the scripted pedestrian, hidden behind the bus, close ahead of the ego and seen by the infrastructure only
    hidden_close, tid = 0, track_id("coop", HIDDEN_PEDESTRIAN)
    for pair in ds.pairs:
        for o in ds.cooperative_labels(pair).objects:
            if o.track_id == tid and o.from_side == "inf" and 0 < o.box[0] < 40 and abs(o.box[1]) < 8:
                hidden_close += 1
    assert hidden_close >= 10  # at least a second of frames
    assert scene.agents[HIDDEN_PEDESTRIAN].kind == PEDESTRIAN and scene.agents[1].raw_type == "Bus"


def test_expert_yields_to_the_hidden_pedestrian(occluded):
    scene, _, _ = occluded
    traj = scene.trajectories
    ped_crossing = traj.v[2] > 0.5
    assert ped_crossing.any()
    # the ego slows to walking pace while the pedestrian is on the crosswalk
    assert traj.v[0][ped_crossing].min() < 1.0 < scene.spec.ego_speed


@pytest.mark.parametrize("name", sorted(BUILTIN_SCENES))
def test_scene_population_and_no_collisions(built, name):
    scene = built.scenes[name]
    assert 20 <= len(scene.agents) - 1 <= 80
    types = {a.raw_type for a in scene.agents[1:]}
    assert "Pedestrian" in types and types & {"Cyclist", "Motorcyclist", "Tricyclist"}
    assert types & {"Truck", "Bus"}
    size = np.array([a.size for a in scene.agents])
    pedestrian = np.array([a.kind == PEDESTRIAN for a in scene.agents])
    for t in np.arange(0.0, scene.spec.duration, 0.25):
        xy, yaw, _, active = scene.trajectories.poses_at(scene.agents, t)
        idx = np.flatnonzero(active)
        iou = bev_iou(*[np.column_stack([xy, np.zeros(len(xy)), size, yaw])[idx]] * 2)
        np.fill_diagonal(iou, 0.0)
        iou[np.ix_(pedestrian[idx], pedestrian[idx])] = 0.0  # pedestrians step around each other
        a, b = np.unravel_index(np.argmax(iou), iou.shape)
        assert iou[a, b] < 1e-6, f"{name}: agents {idx[a]} and {idx[b]} overlap at t={t:.2f}"


def test_labels_hold_only_what_each_sensor_can_see(occluded):
    _, ds, _ = occluded
    for frame in list(ds.frames[VEHICLE].values())[::10]:
        for o in ds.labels(frame).objects:
            assert np.hypot(o.box[0], o.box[1]) <= 80.0 + 1e-6
    for frame in list(ds.frames[INFRASTRUCTURE].values())[::10]:
        for o in ds.labels(frame).objects:
            assert np.hypot(o.box[0], o.box[1]) <= 120.0 + 1e-6
            # anything labelled has part of it inside the 100 degree field of view
            assert (abs(np.arctan2(o.box[1], o.box[0]))
                    < np.deg2rad(50.0) + np.arctan2(o.box[3], np.hypot(o.box[0], o.box[1])))


def test_timing_is_realistic(occluded):
    _, ds, _ = occluded
    for side in (VEHICLE, INFRASTRUCTURE):
        stamps = np.array([f.pointcloud_timestamp for f in ds.frames[side].values()])
        dt = np.diff(stamps)
        assert (dt > 80_000).all() and (dt < 120_000).all()
        assert len(set(dt.tolist())) > 10  # jittered, not a perfect clock
        assert 150 <= len(stamps) <= 200  # 15 to 20 s at 10 Hz
    offsets = np.array([p.system_error_offset for p in ds.pairs])
    assert np.abs(offsets).max() > 0.05 and np.abs(offsets).max() < 3.0
    gaps = [abs(ds.frame(VEHICLE, p.vehicle_frame).pointcloud_timestamp
                - ds.frame(INFRASTRUCTURE, p.infrastructure_frame).pointcloud_timestamp) for p in ds.pairs]
    assert max(gaps) <= 100_000 and len(set(gaps)) > 10  # within a frame period


def test_track_ids_are_stable(occluded):
    _, ds, _ = occluded
    frames = list(ds.frames[INFRASTRUCTURE].values())
    previous: dict[str, tuple] = {}
    continued = 0
    for k, frame in enumerate(frames):
        for o in ds.labels(frame).objects:
            if o.track_id in previous:
                raw_type, box, last = previous[o.track_id]
                assert raw_type == o.raw_type
                if last == k - 1:  # seen in the frame before: it moved at most a frame's worth
                    assert np.hypot(box[0] - o.box[0], box[1] - o.box[1]) < 2.0
                    continued += 1
            previous[o.track_id] = (o.raw_type, o.box, k)
    assert continued > 1000


@pytest.mark.parametrize("name, turn", [("left-turn", "left"), ("right-turn", "right"), ("straight", None)])
def test_driving_command_follows_the_route(built, name, turn):
    """The command of each frame of the ego's route (its true poses at its capture times)."""
    scene = built.scenes[name]
    truth, times = GroundTruth(scene), capture_times(scene)["vehicle"]
    track = EgoTrack(tuple(times), np.array([round(t * 1e6) for t in times.values()]),
                     np.stack([truth.ego_lidar_pose(t) for t in times.values()]))
    commands = [track.command(i) for i in range(len(track.frame_ids))]
    assert commands[0] == "straight"
    if turn is None:
        assert set(commands) == {"straight"}
    else:
        assert turn in commands and ({"left", "right"} - {turn}).isdisjoint(commands)


def test_the_ego_drives_on_the_drivable_area(occluded):
    _, ds, _ = occluded
    hd_map = ds.hd_map(ds.sequences[0])
    assert len(hd_map.lanes) > 20 and len(hd_map.crosswalks) == 4 and len(hd_map.junctions) == 1
    for frame in list(ds.frames[VEHICLE].values())[::30]:
        T = ds.calibration(frame).T_sensor_world
        layers = hd_map.rasterize(invert(T), VEHICLE_GRID)
        rows, cols = VEHICLE_GRID.shape
        assert layers["drivable"][rows // 2, cols // 2]  # the ego stands at the grid centre
        assert 0.05 < layers["drivable"].mean() < 0.6


@pytest.fixture(scope="module")
def clouds(built):
    return built.clouds


def test_the_hidden_pedestrian_has_no_vehicle_points_and_many_infrastructure_points(clouds):
    scene, ds, _ = clouds
    hidden = 0
    for pair in ds.pairs:
        ped = [o for o in ds.cooperative_labels(pair).objects if o.track_id == track_id("coop", HIDDEN_PEDESTRIAN)]
        # hidden from the vehicle within its pedestrians' annotated range: behind the bus, not too far
        if not ped or ped[0].from_side != "inf" or np.hypot(*ped[0].box[:2]) > VEHICLE_SENSOR.range_of("pedestrian"):
            continue
        hidden += 1
        veh_points = ds.points(ds.frame(VEHICLE, pair.vehicle_frame))
        assert inside_box(ped[0].box, veh_points).sum() == 0, pair.vehicle_frame
        inf_frame = ds.frame(INFRASTRUCTURE, pair.infrastructure_frame)
        seen = _label_of(ds.labels(inf_frame), track_id("inf", HIDDEN_PEDESTRIAN))
        assert inside_box(seen, ds.points(inf_frame)).sum() >= 20, pair.infrastructure_frame
    assert hidden >= 20  # two seconds of frames
    assert scene.agents[1].raw_type == "Bus"


@pytest.mark.parametrize("side", [VEHICLE, INFRASTRUCTURE])
def test_a_side_labels_what_its_cloud_has_min_points_on(clouds, side):
    """Every label holds at least MIN_POINTS of its side's points; every agent the labels leave out
    within the side's annotated range (the carrying ego aside) holds fewer."""
    scene, ds, times = clouds
    truth = GroundTruth(scene)
    spec, prefix = (VEHICLE_SENSOR, "veh") if side == VEHICLE else (INFRA_SENSOR, "inf")
    checked = left_out = 0
    for frame in list(ds.frames[side].values())[::3]:
        points = ds.points(frame)
        assert points.dtype == np.float32 and points.shape[1] == 4 and len(points) > 20_000
        labelled = {int(o.track_id) - int(track_id(prefix, 0)) for o in ds.labels(frame).objects}
        for o in ds.labels(frame).objects:
            assert inside_box(o.box, points).sum() >= MIN_POINTS, (frame.frame_id, o.track_id)
            checked += 1
        boxes, _, active = truth.at(times[side][frame.frame_id])
        local = transform_boxes(invert(ds.calibration(frame).T_sensor_world), boxes)
        for agent in np.flatnonzero(active):
            in_range = np.hypot(*local[agent, :2]) <= spec.range_of(truth.categories[agent])
            if agent in labelled or not in_range or (side == VEHICLE and agent == 0):
                continue
            assert inside_box(local[agent], points).sum() <= MIN_POINTS - 1, (frame.frame_id, agent)
            left_out += 1
    assert checked >= 50 and left_out >= 50  # 80 and 91 on the vehicle, 218 and 93 on the infrastructure


def test_the_labels_are_the_same_without_the_point_clouds(occluded, clouds):
    _, with_points, _ = clouds
    _, without, _ = occluded
    assert not list(without.root.rglob("*.pcd"))
    compared = 0
    for side in (VEHICLE, INFRASTRUCTURE):
        for frame in with_points.frames[side].values():
            assert with_points.has_points(frame)
            rel = f"{SIDE_DIRS[side]}/{frame.label_path}"
            assert (with_points.root / rel).read_bytes() == (without.root / rel).read_bytes(), rel
            compared += 1
    for pair in with_points.pairs:
        if without.pair(pair.vehicle_frame).infrastructure_frame == pair.infrastructure_frame:
            rel = pair.label_path
            assert (with_points.root / rel).read_bytes() == (without.root / rel).read_bytes(), rel
            compared += 1
    assert compared > 150

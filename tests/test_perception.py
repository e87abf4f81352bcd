"""Perception as a plug-in: the registry, the tracker, the ``results`` backend and its writer."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from evaluation.tracking import TrackingAccumulator
from models.detections import Detections
from models.perceive import main as perceive_main
from models.perceive import perceive_scene, records
from models.perception import (DEFAULT, PerceptionError, PerceptionSource, SensorFrame, backend_class,
                               build_perception, concrete, resolve_backend)
from models.perception.results import OBSTACLES_DIR
from models.tracker import MultiObjectTracker, TrackerConfig
from scenarios.classes import CLASS_INDEX
from scenarios.dataset import INFRASTRUCTURE, VEHICLE
from scenarios.errors import DatasetError
from scenarios.pcd import write_pcd
from scenarios.resolve import resolve_scene

SCENE = "occluded-crossing@6s"  # the scene most tests run on (its first seconds): generated once per session
CAR, PEDESTRIAN = CLASS_INDEX["car"], CLASS_INDEX["pedestrian"]


# --- the tracker ------------------------------------------------------------------------------
def _run(tracker, frames, classes=None, ids=None):
    out = []
    for k, xy in enumerate(frames):
        xy = np.asarray(xy, float).reshape(-1, 2)
        out.append(tracker.update(k * 100_000, xy, np.full(len(xy), CAR) if classes is None else classes,
                                  None if ids is None else ids))
    return out


def test_a_constant_velocity_target_keeps_its_id_and_the_filter_finds_its_velocity():
    rng = np.random.default_rng(0)
    frames = [[[10.0 + 1.2 * k, -3.0 - 0.5 * k] + rng.normal(0.0, 0.1, 2)] for k in range(30)]  # 12, -5 m/s
    out = _run(MultiObjectTracker(), frames)
    assert len({int(ids[0]) for ids, _ in out}) == 1
    assert np.allclose(out[0][1], 0.0)  # a new track's velocity is unknown: zero, as the emulated backend's
    assert np.allclose(out[-1][1][0], [12.0, -5.0], atol=0.6)


def test_two_crossing_targets_keep_their_ids_through_the_crossing():
    frames = [[[-10.0 + k, 0.0 + 0.05 * k], [10.0 - k, 0.5 - 0.05 * k]] for k in range(21)]
    out = _run(MultiObjectTracker(), frames)
    first = out[0][0]
    assert all((ids == first).all() for ids, _ in out)


def test_a_track_coasts_through_a_short_miss_and_ends_after_a_long_one():
    cfg = TrackerConfig(max_age_s=0.5)
    tracker = MultiObjectTracker(cfg)
    seen = lambda k: tracker.update(k * 100_000, np.array([[1.0 * k, 0.0]]), np.array([CAR]))[0][0]  # noqa: E731
    ids = [seen(k) for k in range(10)]
    tracker.update(1_000_000, np.zeros((0, 2)), np.zeros(0, np.int64))   # missed 0.2 s
    tracker.update(1_100_000, np.zeros((0, 2)), np.zeros(0, np.int64))
    assert seen(12) == ids[0]                                             # found where the filter said
    for k in range(13, 20):                                              # missed 0.8 s
        tracker.update(k * 100_000, np.zeros((0, 2)), np.zeros(0, np.int64))
    assert seen(20) != ids[0]


def test_detections_of_another_class_or_beyond_the_gate_start_new_tracks():
    tracker = MultiObjectTracker()
    [first] = tracker.update(0, np.array([[0.0, 0.0]]), np.array([CAR]))[0]
    ids, _ = tracker.update(100_000, np.array([[0.1, 0.0], [0.2, 0.0]]), np.array([PEDESTRIAN, CAR]))
    assert ids[1] == first and ids[0] != first
    far, _ = tracker.update(200_000, np.array([[9.0, 0.0]]), np.array([CAR]))
    assert far[0] not in (first, ids[0])


def test_the_detectors_own_ids_are_kept_and_its_other_objects_tracked():
    tracker = MultiObjectTracker()
    for k in range(5):
        ids, v = tracker.update(k * 100_000, np.array([[2.0 * k, 0.0], [0.0, 10.0 + k]]), np.array([CAR, CAR]),
                                np.array([7, -1]))
    assert ids[0] == 7 and ids[1] >= tracker.first_id
    assert v[0][0] == pytest.approx(20.0, abs=2.0) and v[1][1] == pytest.approx(10.0, abs=1.5)


def test_frames_out_of_time_order_are_refused():
    tracker = MultiObjectTracker()
    tracker.update(200_000, np.zeros((0, 2)), np.zeros(0, np.int64))
    with pytest.raises(ValueError, match="time order"):
        tracker.update(100_000, np.zeros((0, 2)), np.zeros(0, np.int64))


# --- the registry -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dataset():
    return resolve_scene(SCENE).open()


def _source(dataset, side=VEHICLE, say=None):
    return PerceptionSource(dataset, side, 0, SCENE, **({"say": say} if say else {}))


def test_a_backend_sees_no_labels():
    assert "labels" not in {f.name for f in dataclasses.fields(SensorFrame)}


@pytest.mark.parametrize("value, message", [("radar", "unknown backend 'radar'"),
                                            ("lidar:x", "takes no argument"),
                                            ("results", "needs a directory"),
                                            ("results:/nonexistent-dir", "is not a directory"),
                                            ("results:out/{sensor}", "only {side} and {scene}"),
                                            ("emulated:x", "takes no argument"),
                                            ("auto:lidar", "auto takes no argument")])
def test_a_bad_backend_is_named(dataset, value, message):
    with pytest.raises(PerceptionError, match=message.replace("{", r"\{").replace("}", r"\}")):
        build_perception(value, _source(dataset))


def test_auto_is_lidar_where_the_side_s_frames_have_their_clouds_else_emulated_and_says_so(make_root):
    root = make_root()
    write_pcd(root.path / "vehicle-side" / "velodyne" / f"{root.veh_id}.pcd", np.zeros((1, 4), np.float32))
    dataset, said = root.dataset(), []
    assert DEFAULT == "auto"
    assert resolve_backend("auto", dataset, VEHICLE, said.append) == "lidar"
    assert resolve_backend("auto", dataset, INFRASTRUCTURE, said.append) == "emulated"   # no cloud on that side
    assert said == ["--perception auto: lidar for the vehicle side (its frames have point clouds)",
                    "--perception auto: emulated for the infrastructure side (its frames have no point clouds)"]
    assert resolve_backend("results:out", dataset, VEHICLE, said.append) == "results:out" and len(said) == 2
    assert [concrete("auto", True), concrete("auto", False), concrete("emulated", True)] == ["lidar", "emulated",
                                                                                         "emulated"]
    built = build_perception("auto", _source(dataset, INFRASTRUCTURE, said.append))   # resolved as it is built
    assert built.summary()["backend"] == "emulated" and said[2:] == said[1:2]
    with pytest.raises(PerceptionError, match="resolve it"):   # no class of its own to read attributes of
        backend_class("auto")


def test_the_nodes_refuse_an_unknown_backend_at_once(capsys):
    with pytest.raises(SystemExit):
        perceive_main(["--scene", SCENE, "--side", VEHICLE, "--backend", "camera", "--out", "x"])
    assert "unknown backend 'camera'" in capsys.readouterr().err


# --- results: written by models.perceive, read back -------------------------------------------
@pytest.fixture(scope="module")
def written(tmp_path_factory, dataset):
    out = tmp_path_factory.mktemp("results")
    summaries = {side: perceive_scene(SCENE, side, "emulated", 0, out / side) for side in (VEHICLE, INFRASTRUCTURE)}
    perceive_scene(SCENE, VEHICLE, "emulated", 0, out / "bare", tracks=False)
    return out, summaries


def _replay(perception, dataset, side=VEHICLE):
    frames = dataset.sequence_frames(side, dataset.sequences[0])
    out = []
    for f in frames:
        sensor = SensorFrame.of(dataset, f)
        out.append((perception.perceive(sensor), perception.obstacles(sensor)))
    return out


def test_results_read_back_are_the_emulated_detections_exactly(written, dataset):
    out, summaries = written
    assert summaries[VEHICLE]["frames"] == len(dataset.sequence_frames(VEHICLE, dataset.sequences[0]))
    for side in (VEHICLE, INFRASTRUCTURE):
        emulated = _replay(build_perception("emulated", _source(dataset, side)), dataset, side)
        backend = build_perception(f"results:{out}/{{side}}", _source(dataset, side))
        read = _replay(backend, dataset, side)
        for (a, obstacles_a), (b, obstacles_b) in zip(emulated, read):
            for name in ("boxes", "velocities", "scores", "classes", "track_ids"):
                assert np.array_equal(getattr(a, name), getattr(b, name)), name
            assert np.array_equal(obstacles_a, obstacles_b)
        counts = backend.summary()
        assert counts["ids_from_tracker"] == 0 and counts["ids_from_file"] == counts["detections"] > 0


def _amota(dataset, detections):
    acc = TrackingAccumulator()
    for f, dets in zip(dataset.sequence_frames(VEHICLE, dataset.sequences[0]), detections):
        labels = [o for o in dataset.labels(f).objects if o.category == "car"]
        cars = dets.classes == CAR
        acc.add_frame(np.array([o.box for o in labels]).reshape(-1, 7), [o.track_id for o in labels],
                      dets.boxes[cars], dets.scores[cars], dets.track_ids[cars])
    return acc.summary()["amota"]


def test_without_ids_the_tracker_tracks_about_as_well_as_the_labels_ids(written, dataset):
    out, _ = written
    emulated = [d for d, _ in _replay(build_perception("emulated", _source(dataset)), dataset)]
    backend = build_perception(f"results:{out}/bare", _source(dataset))
    tracked = [d for d, _ in _replay(backend, dataset)]
    assert backend.summary()["ids_from_file"] == 0 and backend.summary()["ids_from_tracker"] > 0
    for a, b in zip(emulated, tracked):  # the same boxes, ids and velocities of the tracker's own
        assert np.array_equal(a.boxes, b.boxes) and (b.track_ids >= MultiObjectTracker.first_id).all()
    by_labels, by_tracker = _amota(dataset, emulated), _amota(dataset, tracked)
    assert by_tracker > 0.9 * by_labels and by_tracker > 0.5


def test_missing_and_malformed_files_are_counted_named_and_the_run_goes_on(written, dataset, tmp_path):
    out, _ = written
    frames = dataset.sequence_frames(VEHICLE, dataset.sequences[0])[:6]
    for f in frames:
        (tmp_path / f"{f.frame_id}.json").write_text((out / VEHICLE / f"{f.frame_id}.json").read_text())
    (tmp_path / f"{frames[1].frame_id}.json").unlink()
    (tmp_path / f"{frames[2].frame_id}.json").write_text("[{\"type\": \"Car\"")
    obj = json.loads((out / VEHICLE / f"{frames[3].frame_id}.json").read_text())
    obj[0]["score"] = 1.5
    (tmp_path / f"{frames[3].frame_id}.json").write_text(json.dumps(obj))
    obj[0]["score"], obj[1]["track_id"] = 0.5, obj[0]["track_id"]
    (tmp_path / f"{frames[4].frame_id}.json").write_text(json.dumps(obj))
    said = []
    backend = build_perception(f"results:{tmp_path}", _source(dataset, say=said.append))
    got = [backend.perceive(SensorFrame.of(dataset, f)) for f in frames]
    assert [len(d) > 0 for d in got] == [True, False, False, False, False, True]
    counts = backend.summary()
    assert counts["frames"] == 6 and counts["frames_missing"] == 1 and counts["frames_malformed"] == 3
    assert f"frame {frames[1].frame_id}" in said[0]
    assert f"{frames[2].frame_id}.json: not valid JSON" in said[1]
    assert "[0].score: must be in [0, 1]" in said[2] and "track_id: repeats within the frame" in said[3]


def test_string_ids_are_kept_apart_and_stable_and_velocities_come_from_the_file_or_the_filter(dataset, tmp_path):
    frames = dataset.sequence_frames(VEHICLE, dataset.sequences[0])[:3]
    for k, f in enumerate(frames):
        dets = Detections(np.array([[5.0 + k, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0], [0.0, 8.0, -1.0, 4.0, 1.8, 1.5, 0.0]]),
                          np.array([[3.0, 0.0], [0.0, 0.0]]), np.array([0.9, 0.8]), np.array([CAR, CAR]),
                          np.array([0, 0]))
        objects = records(dets, tracks=True)
        objects[0]["track_id"], objects[1]["track_id"] = "veh-a", "12"
        del objects[1]["velocity"]
        (tmp_path / f"{f.frame_id}.json").write_text(json.dumps(objects))
    backend = build_perception(f"results:{tmp_path}", _source(dataset))
    got = [backend.perceive(SensorFrame.of(dataset, f)) for f in frames]
    assert all(d.track_ids[1] == 12 for d in got)
    assert len({int(d.track_ids[0]) for d in got}) == 1 and got[0].track_ids[0] != 12
    assert all(np.array_equal(d.velocities[0], [3.0, 0.0]) for d in got)
    assert np.isfinite(got[-1].velocities[1]).all()


def test_obstacles_default_to_the_detections_where_no_obstacle_file_exists(written, dataset, tmp_path):
    out, _ = written
    f = dataset.sequence_frames(VEHICLE, dataset.sequences[0])[0]
    (tmp_path / f"{f.frame_id}.json").write_text((out / VEHICLE / f"{f.frame_id}.json").read_text())
    backend = build_perception(f"results:{tmp_path}", _source(dataset))
    sensor = SensorFrame.of(dataset, f)
    dets = backend.perceive(sensor)
    assert np.array_equal(backend.obstacles(sensor), dets.boxes)
    assert (out / VEHICLE / OBSTACLES_DIR / f"{f.frame_id}.json").is_file()


# --- what a backend reads of a frame -------------------------------------------------------------
def test_a_frame_s_cloud_is_the_one_given_else_its_file(tmp_path):
    points = np.array([[1.0, 2.0, -1.5, 40.0], [30.5, -7.25, 0.5, 255.0]], np.float32)
    write_pcd(tmp_path / "000001.pcd", points)
    frame = SensorFrame(VEHICLE, "000001", np.eye(4), 0, tmp_path / "000001.pcd")
    np.testing.assert_allclose(frame.cloud(), points, atol=1 / 256)
    merged = np.vstack([points, points + 1.0])
    assert dataclasses.replace(frame, points=merged).cloud() is merged
    with pytest.raises(DatasetError, match="000002.pcd: point cloud file not found"):
        dataclasses.replace(frame, pointcloud_path=tmp_path / "000002.pcd").cloud()
    with pytest.raises(DatasetError, match="vehicle frame 000001: no point cloud"):
        dataclasses.replace(frame, pointcloud_path=None).cloud()


def test_detection_features_follow_their_rows_and_stay_in_their_frame():
    boxes = np.array([[float(k), 0.0, 0.0, 4.0, 1.8, 1.5, 0.0] for k in range(3)])
    plain = Detections(boxes, np.zeros((3, 2)), np.full(3, 0.5), np.zeros(3, np.int64), np.arange(3))
    seen = Detections(boxes, np.zeros((3, 2)), np.full(3, 0.5), np.zeros(3, np.int64), np.arange(3),
                      np.arange(6, dtype=np.float32).reshape(3, 2))
    np.testing.assert_array_equal(seen.subset([2, 0]).features, [[4, 5], [0, 1]])
    assert plain.subset([0]).features is None
    assert Detections.concatenate([seen, seen]).features.shape == (6, 2)
    assert Detections.concatenate([seen, plain]).features is None   # not every row has them
    np.testing.assert_array_equal(seen.with_rows([1], seen.subset([0])).features, [[0, 1], [0, 1], [4, 5]])
    assert seen.with_rows([1], plain.subset([0])).features is None
    assert seen.transformed(np.eye(4)).features is None and seen.moved(1.0).features is not None
    with pytest.raises(ValueError, match="features"):
        Detections(boxes, np.zeros((3, 2)), np.full(3, 0.5), np.zeros(3, np.int64), np.arange(3), np.zeros((2, 4)))

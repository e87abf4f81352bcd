"""The ``lidar`` backend: the raster, the heads' decoding, the obstacles, the exported graph, and
that nothing it gives comes from a label."""
from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

from evaluation.pair import run_pairs
from evaluation.reports import VehicleReport
from models.fusion_modes import SENDING
from models.lidar.detector import FEATURES, BevDetector, fusion_context
from models.lidar.heads import (AXIS, DIRECTION, DIRECTION_CENTRE, HEADS, LOG_SIZE, NUM_CLASSES, OFFSET, Z, decode,
                                decode_heading, encode_heading)
from models.lidar.raster import (CHANNELS, DENSITY_FULL, MAX_HEIGHT_M, RASTERS, ground_height, obstacles,
                                 rasterize)
from models.perception import BevStages, PerceptionSource, SensorFrame, build_perception
from models.perception.lidar import heading_along_motion
from scenarios.classes import CLASS_INDEX
from scenarios.dataset import INFRASTRUCTURE, VEHICLE, Dataset
from scenarios.geometry import wrap_angle, yaw_transform
from scenarios.resolve import resolve_scene
from models.fusion import clear_ego_cells, warp_features_to_vehicle
from models.lidar.occupancy import OCCUPANCY_LOGITS
from training.detector import (FUSED, MERGED, SEEN_RETURNS, BevCenterNet, aged_unit, car_heading_errors,
                               fused_features, graph_outputs, graphs, heading_shares, held_out_ap, held_out_figures,
                               mirrored, scene_frames, seen, taught_cells, targets, train, unit_theta)
from training.samples import TraceSource
from vehicle_node.cli import parse
from vehicle_node.node import VehicleNode

CLOUDS = "occluded-crossing@2s"   # generated with its point clouds: a few seconds
VEH = RASTERS[VEHICLE]


def _cloud(*groups) -> np.ndarray:
    return np.vstack([np.asarray(g, np.float32).reshape(-1, 4) for g in groups])


def _ground(n: int = 400, z: float = -1.9, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-25, 25, (n, 2))
    return np.column_stack([xy, np.full(n, z), np.full(n, 20.0)])


# --- the raster ------------------------------------------------------------------------------
def test_the_ground_is_the_commonest_height_near_the_sensor():
    pole = [[10.0, 3.0, z, 50.0] for z in np.linspace(-1.5, 3.0, 60)]
    assert ground_height(_cloud(_ground(z=-6.4), [[p[0], p[1], p[2] - 4.5, p[3]] for p in pole])) == \
        pytest.approx(-6.4, abs=0.1)
    assert ground_height(np.zeros((0, 4), np.float32)) == 0.0


def test_each_cell_holds_its_points_slices_height_density_and_intensity():
    ground = -2.0
    # one cell (0.4 m) at x 10.1, y -4.9: a ground point, two at 0.5 m, one at 1.0 m, one at 3.0 m
    cell = [[10.1, -4.9, ground + h, i] for h, i in ((0.0, 10.0), (0.5, 40.0), (0.5, 60.0), (1.0, 90.0), (3.0, 50.0))]
    outside = [[60.0, 0.0, ground + 1.0, 99.0], [10.1, -4.9, ground + MAX_HEIGHT_M + 0.5, 99.0]]
    raster_map = rasterize(_cloud(cell, outside), VEH, ground)
    assert raster_map.shape == (len(CHANNELS), 256, 256) and raster_map.dtype == np.float32
    row, col = int((-4.9 + 51.2) / 0.4), int((10.1 + 51.2) / 0.4)
    got = dict(zip(CHANNELS, raster_map[:, row, col]))
    assert got["slice_0"] == pytest.approx(2 / 5) and got["slice_1"] == pytest.approx(1 / 5)
    assert got["slice_2"] == 0.0 and got["slice_3"] == pytest.approx(1 / 5)
    assert got["max_height"] == pytest.approx(3.0 / MAX_HEIGHT_M)
    assert got["density"] == pytest.approx(np.log1p(5) / np.log1p(DENSITY_FULL))
    assert got["intensity"] == pytest.approx(250.0 / 5 / 255)
    raster_map[:, row, col] = 0.0
    assert not raster_map.any()  # nothing else: the points outside the grid or too high are left out


def test_obstacles_are_the_groups_of_returns_above_the_ground():
    ground = -1.9
    car = [[x, y, ground + z, 30.0] for x in np.arange(20.0, 24.0, 0.2) for y in np.arange(-1.0, 0.8, 0.2)
           for z in (0.5, 1.4)]
    post = [[-10.1, 7.3, ground + z, 90.0] for z in (0.5, 2.0, 3.5)]
    raster_map = rasterize(_cloud(_ground(z=ground), car, post), VEH, ground)
    boxes = obstacles(raster_map, VEH, ground)
    assert len(boxes) == 2
    car_box, post_box = sorted(boxes, key=lambda b: -b[3])
    np.testing.assert_allclose(car_box[[0, 1]], [21.9, -0.1], atol=0.21)
    assert 3.6 <= car_box[3] <= 4.4 and 1.6 <= car_box[4] <= 2.4 and car_box[5] == pytest.approx(1.4, abs=1e-5)
    np.testing.assert_allclose(post_box[[0, 1, 3, 4]], [-10.0, 7.4, 0.4, 0.4], atol=0.21)
    assert post_box[2] == pytest.approx(ground + 3.5 / 2, abs=1e-5)


# --- the heads -------------------------------------------------------------------------------
def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, 1e-6, 1 - 1e-6)
    return np.log(p / (1 - p))


def test_a_heading_is_its_axis_and_which_way_along_it_the_object_faces():
    yaw = np.linspace(-np.pi, np.pi, 721)[:-1]
    s, c, direction = encode_heading(yaw)
    np.testing.assert_allclose([s, c], [np.sin(2 * yaw), np.cos(2 * yaw)])
    # "along" is the half circle centred on DIRECTION_CENTRE (its edges, where rounding decides, aside);
    # a heading and its reverse differ only there
    off_centre = np.abs(wrap_angle(yaw - DIRECTION_CENTRE))
    inside = np.abs(off_centre - np.pi / 2) > 1e-6
    np.testing.assert_array_equal((direction > 0)[inside], (off_centre < np.pi / 2)[inside])
    np.testing.assert_array_equal(encode_heading(wrap_angle(yaw + np.pi))[:2].round(9), np.stack([s, c]).round(9))
    np.testing.assert_allclose(wrap_angle(decode_heading(s, c, direction) - yaw), 0.0, atol=1e-9)
    # the network's axis outputs need not be of length 1
    np.testing.assert_allclose(decode_heading(3 * s, 3 * c, 5 * direction), wrap_angle(yaw), atol=1e-9)


# headings in all four quadrants, facing along their axis and against it
_BOXES = np.array([[12.3, -7.9, -1.1, 4.5, 1.9, 1.6, 0.4], [-30.2, 20.6, -1.0, 0.6, 0.6, 1.7, -2.5],
                   [40.0, 40.0, -0.9, 1.8, 0.7, 1.5, 3.0], [-5.0, -40.0, -1.0, 4.2, 1.8, 1.5, 1.2],
                   [25.0, 10.0, -1.0, 4.8, 2.0, 1.7, 2.0], [-44.0, 5.0, -1.0, 4.0, 1.7, 1.4, -0.7],
                   [5.0, 30.0, -1.0, 4.4, 1.8, 1.5, -1.9], [-20.0, -20.0, -1.0, 4.4, 1.8, 1.5, -3.1]])
_CLASSES = np.array([CLASS_INDEX[c] for c in ("car", "pedestrian", "bicycle", "car", "car", "car", "car", "car")])


def _decoded_targets(boxes: np.ndarray, classes: np.ndarray, ground: float, raster_map=None):
    heat, regression, mask = targets(boxes, classes, ground, VEH)
    assert heat.shape == (NUM_CLASSES, 64, 64) and regression.shape == (HEADS - NUM_CLASSES, 64, 64)
    assert mask.sum() == len(boxes) and (heat.max(axis=(1, 2))[classes] == 1.0).all()
    direction = regression[DIRECTION.start - NUM_CLASSES][mask > 0]
    assert set(direction) == {-1.0, 1.0}   # both ways along an axis are among the cases
    peaks = decode(np.concatenate([_logit(heat), regression]), VEH, ground, min_score=0.99)
    assert len(peaks) == len(boxes)
    order = np.lexsort((peaks.boxes[:, 1], peaks.boxes[:, 0]))
    return peaks.boxes[order], peaks.classes[order]


def test_the_training_targets_decode_back_to_their_boxes():
    ground = -1.9
    boxes, classes = _decoded_targets(_BOXES, _CLASSES, ground)
    expected = np.lexsort((_BOXES[:, 1], _BOXES[:, 0]))
    np.testing.assert_allclose(boxes[:, :6], _BOXES[expected, :6], atol=1e-5)
    np.testing.assert_allclose(wrap_angle(boxes[:, 6] - _BOXES[expected, 6]), 0.0, atol=1e-5)
    np.testing.assert_array_equal(classes, _CLASSES[expected])


def test_a_mirrored_frame_s_targets_decode_to_the_mirrored_boxes():
    raster_map = np.random.default_rng(0).random((len(CHANNELS), 256, 256), dtype=np.float32)
    flipped_map, flipped = mirrored(raster_map, _BOXES, VEH)
    np.testing.assert_array_equal(flipped_map[:, ::-1], raster_map)
    boxes, _ = _decoded_targets(flipped, _CLASSES, -1.9)
    expected = flipped[np.lexsort((flipped[:, 1], flipped[:, 0]))]
    np.testing.assert_allclose(boxes[:, [0, 1, 3, 4]], expected[:, [0, 1, 3, 4]], atol=1e-5)
    np.testing.assert_allclose(wrap_angle(boxes[:, 6] - expected[:, 6]), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.sort(expected[:, 6]), np.sort(-_BOXES[:, 6]))


def test_peaks_are_local_maxima_above_the_threshold_best_first():
    heads = np.full((HEADS, 64, 64), -10.0, np.float32)
    heads[OFFSET] = heads[Z] = heads[LOG_SIZE] = 0.0
    heads[AXIS] = 0.0
    heads[AXIS][1] = 1.0       # sin 0, cos 1 of twice the heading: the x axis
    heads[DIRECTION] = 2.0     # along it: heading 0
    car = CLASS_INDEX["car"]
    heads[car, 10, 10], heads[car, 10, 11] = 2.0, 1.0   # a neighbour of a stronger peak is no peak
    heads[car, 30, 40] = 0.5
    heads[AXIS.start:DIRECTION.stop, 30, 40] = (1.0, 0.0, -0.5)   # the 45 degree axis, the other way: -135
    heads[car, 20, 5] = 0.2
    # an axis of 0.5 atan2(-0.3, -0.6) = -76.7 degrees: along it, of its two ways, is the one in the
    # half circle around DIRECTION_CENTRE, 180 - 76.7 degrees
    heads[AXIS.start:DIRECTION.stop, 20, 5] = (-0.3, -0.6, 0.1)
    heads[car, 50, 50] = -3.0                            # below MIN_SCORE
    peaks = decode(heads, VEH, 0.0)
    np.testing.assert_array_equal(peaks.cells, [[10, 10], [30, 40], [20, 5]])
    assert (np.diff(peaks.scores) < 0).all()
    np.testing.assert_allclose(peaks.boxes[0], [-51.2 + 10.5 * 1.6, -51.2 + 10.5 * 1.6, 0.0, 1, 1, 1, 0.0])
    np.testing.assert_allclose(np.degrees(peaks.boxes[1:, 6]),
                               [-135.0, 180.0 + np.degrees(0.5 * np.arctan2(-0.3, -0.6))])


def test_heading_shares_count_the_detected_cars_near_a_labelled_one():
    car, pedestrian = CLASS_INDEX["car"], CLASS_INDEX["pedestrian"]
    truth = np.array([[0, 0, 0, 4, 2, 1.5, 3.0], [10, 0, 0, 4, 2, 1.5, 0.0], [20, 0, 0, 0.6, 0.6, 1.7, 0.0]])
    truth_classes = np.array([car, car, pedestrian])
    found = np.array([[0.5, 0.5, 0, 4, 2, 1.5, -3.0],     # 16.6 degrees (across the wrap), within 1 m
                      [10.3, 0, 0, 4, 2, 1.5, 0.2],      # 11.5 degrees
                      [9.9, 0, 0, 4, 2, 1.5, 3.0],       # 171.9 degrees: flipped
                      [11.5, 0, 0, 4, 2, 1.5, 0.0],      # 1.5 m from the nearest label: not scored
                      [20, 0, 0, 4, 2, 1.5, 0.0]])       # a car by a labelled pedestrian: not scored
    errors = car_heading_errors(found, np.full(5, car), truth, truth_classes)
    np.testing.assert_allclose(errors, np.degrees([2 * np.pi - 6.0, 0.2, 3.0]))
    assert heading_shares(errors) == {"cars": 3, "within_15": 0.333, "flipped_over_165": 0.333, "in_between": 0.333}
    assert heading_shares(np.zeros(0))["cars"] == 0
    assert len(car_heading_errors(found, np.full(5, pedestrian), truth, truth_classes)) == 0


def test_a_heading_against_its_track_s_motion_is_turned_round():
    boxes = np.array([[0, 0, 0, 4, 2, 1.5, 0.1], [0, 0, 0, 4, 2, 1.5, 3.0], [0, 0, 0, 4, 2, 1.5, 3.0],
                      [0, 0, 0, 0.6, 0.6, 1.7, -1.5]])
    velocities = np.array([[5.0, 0.0], [5.0, 0.0], [0.5, 0.0], [0.0, 1.2]])  # the third too slow to say
    turned, flipped = heading_along_motion(boxes, velocities)
    assert flipped == 2
    np.testing.assert_allclose(turned[:, 6], [0.1, 3.0 - np.pi, 3.0, np.pi - 1.5])
    np.testing.assert_array_equal(turned[:, :6], boxes[:, :6])


# --- the exported graph ----------------------------------------------------------------------
def test_the_exported_graph_computes_what_the_trained_network_does():
    torch.manual_seed(0)
    net = BevCenterNet()
    net.train()
    with torch.no_grad():  # batch statistics of their own, so that folding them is tested
        for _ in range(3):
            net(torch.rand(2, len(CHANNELS), 256, 256))
            net.fusion(torch.rand(2, FEATURES, 64, 64), torch.rand(2, FEATURES, 64, 64), torch.ones(2, 1, 64, 64),
                       torch.rand(2, 6))
    net.eval()
    raster_map = torch.rand(1, len(CHANNELS), 256, 256)
    with torch.no_grad():
        heads, occupancy = (out[0].numpy() for out in net(raster_map))
        torch.nn.init.normal_(net.fusion.body[-1].weight, std=0.1)   # trained, the correction is not 0
        coverage = (torch.rand(1, 1, 64, 64) > 0.3).float()
        unit = torch.rand(1, FEATURES, 64, 64) * coverage   # as warped: 0 where the unit's map has no cells
        context = torch.from_numpy(fusion_context(yaw_transform(3.0, -2.0, 0.0, 0.7), 0.3)[None])
    detector = BevDetector.from_graphs(graphs(net), VEH)
    features = detector.features(raster_map[0].numpy())
    np.testing.assert_allclose(detector.heads(features), heads, atol=2e-4)
    np.testing.assert_allclose(detector.occupancy(features), occupancy, atol=2e-4)
    with torch.no_grad():
        fused = net.fusion(torch.from_numpy(features[None]), unit, coverage, context)[0].numpy()
    got = detector.fuse(features, unit[0].numpy(), coverage[0, 0].numpy(), context[0].numpy())
    np.testing.assert_allclose(got, fused, atol=2e-4)
    # where the unit's map has no cells, the vehicle's features stay its own
    np.testing.assert_array_equal(got[:, coverage[0, 0].numpy() == 0], features[:, coverage[0, 0].numpy() == 0])
    assert np.abs(got - np.maximum(features, unit[0].numpy())).max() > 0.01   # and elsewhere more than the maxout


# --- the backend on a scene's clouds ---------------------------------------------------------
@pytest.fixture(scope="module")
def clouds():
    return resolve_scene(CLOUDS, pointclouds=True)


def _detect(root, sequence, side: str) -> list[tuple[np.ndarray, ...]]:
    dataset = Dataset(root)
    perception = build_perception("lidar", PerceptionSource(dataset, side, 0, CLOUDS))
    out = []
    for frame in dataset.sequence_frames(side, sequence):
        dets = perception.perceive(SensorFrame.of(dataset, frame))
        assert dets.features.shape == (len(dets), FEATURES)   # what each one's agent query is made of
        out.append((dets.boxes, dets.scores, dets.track_ids, dets.features))
        assert perception.obstacles(SensorFrame.of(dataset, frame)).shape[1] == 7
    assert perception.summary()["backend"] == "lidar" and perception.summary()["frames"] == len(out)
    return out


def test_no_detection_comes_from_a_label(clouds, tmp_path):
    """Every box of every label file moved 5 m, the clouds kept: the detections stay the same."""
    moved = tmp_path / "moved"
    shutil.copytree(clouds.root, moved)
    changed = 0
    for path in moved.rglob("label/*/*.json"):
        objects = json.loads(path.read_text())
        for obj in objects:
            obj["3d_location"]["x"] = float(obj["3d_location"]["x"]) + 5.0
            changed += 1
        path.write_text(json.dumps(objects))
    assert changed > 100
    for side in (VEHICLE, INFRASTRUCTURE):
        before, after = _detect(clouds.root, clouds.sequence, side), _detect(moved, clouds.sequence, side)
        assert sum(len(b[0]) for b in before) > 0
        for a, b in zip(before, after):
            for x, y in zip(a, b):
                np.testing.assert_array_equal(x, y)


def test_perceive_is_the_backbone_s_features_then_detections_of_them(clouds):
    """The stages apart give what perceive gives, the backbone run once per frame."""
    dataset = Dataset(clouds.root)
    whole, staged = (build_perception("lidar", PerceptionSource(dataset, VEHICLE, 0, CLOUDS)) for _ in range(2))
    assert isinstance(staged, BevStages) and staged.feature_grid(INFRASTRUCTURE) == RASTERS[INFRASTRUCTURE].output
    for frame in dataset.sequence_frames(VEHICLE, clouds.sequence)[:3]:
        sensor = SensorFrame.of(dataset, frame)
        expected = whole.perceive(sensor)
        features = staged.features(sensor)
        assert features.features.shape == (FEATURES, 64, 64) and staged.features(sensor) is features
        got = staged.detect(sensor, features)
        for name in ("boxes", "scores", "classes", "track_ids", "velocities", "features"):
            np.testing.assert_array_equal(getattr(got, name), getattr(expected, name), err_msg=name)
    assert staged.summary() == whole.summary()


@pytest.fixture(scope="module")
def lidar_out(tmp_path_factory):
    return tmp_path_factory.mktemp("lidar-runs")


@pytest.fixture(scope="module")
def lidar_runs(clouds, lidar_out):
    """Both nodes on the lidar backend in every mode that sends: univ2x, late, early fusion (the
    unit's raw cloud on the wire) and feature fusion (its backbone's BEV features): early fusion
    names the backend, the others take the default (auto), which on this scene's clouds is lidar.
    The vehicle records what arrived (``<mode>.rec``)."""
    out = lidar_out
    named = {mode: ["--perception", "lidar"] if mode == "early" else [] for mode in SENDING}
    runs = {mode: {"scene": CLOUDS, "out_dir": out, "tag": mode, "infra_args": [*args, "--fusion", mode],
                   "vehicle_args": [*args, "--fusion", mode, "--record", str(out / f"{mode}.rec")]}
            for mode, args in named.items()}
    return run_pairs(runs)


def _replayed(recording, *args) -> VehicleReport:
    """The vehicle's report of an offline replay of ``recording`` with ``args``, as ``vehicle-node
    --replay`` runs it (in this process: the wire's part of the run is in the recording)."""
    return VehicleNode(parse(["--replay", str(recording), "--clock", "lockstep", "--perception", "lidar", *args])).run()


def test_with_every_channel_dropped_every_mode_scores_as_no_fusion(lidar_runs, lidar_out):
    """``--query-drop 1.0`` drops every row of a channel sent by rows and every channel sent whole
    (a cloud, a feature map): of a unit's frames nothing is left, and each mode's replay of what
    arrived scores exactly as the vehicle's own perception does (``--fusion none``)."""
    recording = {mode: lidar_out / f"{mode}.rec" for mode in lidar_runs}
    alone = _replayed(recording["univ2x"], "--fusion", "none").metrics
    for mode, path in recording.items():
        dropped = _replayed(path, "--fusion", mode, "--query-drop", "1.0")
        assert dropped.frames.with_infra > 0, mode   # frames arrived, and none had anything left
        assert dropped.metrics == alone, mode
        assert lidar_runs[mode].vehicle.metrics != alone, mode   # what they sent did change the scene


def test_both_nodes_run_the_lidar_backend_across_the_wire(lidar_runs):
    for run in lidar_runs.values():
        for report in (run.infra, run.vehicle):
            assert report.perception["backend"] == "lidar" and report.perception["points"] > 0
        frames = run.vehicle.frames
        assert frames.vehicle == frames.in_sequence and frames.with_infra > 0
        assert run.vehicle.metrics.detection.car_gt > 0
    early = lidar_runs["early"].vehicle.wire
    assert {c for c, b in early.bytes_by_channel.items() if b} == {"points", "boxes", "header"}
    assert not early.messages_rejected


def test_by_default_both_nodes_run_lidar_on_a_scene_with_clouds_and_say_why_once(lidar_runs):
    for mode, auto in (("univ2x", True), ("feature", True), ("early", False)):
        for side, log in ((INFRASTRUCTURE, lidar_runs[mode].infra_log), (VEHICLE, lidar_runs[mode].vehicle_log)):
            said = f"--perception auto: lidar for the {side} side (its frames have point clouds)"
            assert log.count(said) == (1 if auto else 0), (mode, side, log[-2000:])


def test_feature_fusion_sends_the_backbone_s_features_and_the_vehicle_fuses_them(lidar_runs):
    run = lidar_runs["feature"]
    assert run.infra.fusion == run.vehicle.fusion == "feature"
    wire = run.vehicle.wire
    assert {c for c, b in wire.bytes_by_channel.items() if b} == {"bev_features", "header"}
    assert wire.bytes_by_channel == run.infra.bytes_by_channel and wire.bps_by_channel["bev_features"] > 0
    assert wire.messages_received == run.infra.messages_sent and not wire.messages_rejected
    assert not wire.channels_rejected
    assert run.vehicle.frames.with_infra >= run.vehicle.frames.vehicle - 2   # all but the first ones


def test_a_short_training_run_lowers_the_loss_and_exports_graphs_that_load(clouds):
    torch.set_num_threads(1)
    frames = scene_frames(TraceSource.builtin("occluded-crossing", 0, first_s=2.0))  # the clouds fixture's root
    assert [side.kind for side in frames.sides] == [VEHICLE, INFRASTRUCTURE, MERGED, FUSED]
    fused = frames.sides[-1]
    assert len(fused.unit_rasters) == len(fused.T_inf_veh) == len(fused.seen_by) == len(fused) > 0
    seen_by = np.concatenate(fused.seen_by)
    assert [len(s) for s in fused.seen_by] == [len(b) for b in fused.boxes]
    # the cooperative labels hold what either whole cloud has returns on; the unit's, as it sends it (cropped to its
    # grid), still sees most of the scene
    assert seen_by.any(axis=1).mean() > 0.8 and seen_by[:, 1].mean() > seen_by[:, 0].mean()
    # the unit's frames as old as the run's: the pair's, then up to five frames older, in turn
    ages = np.array(fused.ages_s)
    assert ages.max() - ages.min() > 0.45 and np.all(np.diff(ages[:6]) > 0.05)
    arrays, record = train([frames], budget_s=float("inf"), seed=0, max_steps=50, batch=2)
    assert record["steps"] == 50 and record["held_out"] is None  # one scene: nothing to hold out
    assert record["loss"][-1] < record["loss"][0] and record["direction_loss_last"] > 0
    assert record["occupancy_loss_last"] > 0
    detector = BevDetector.from_graphs(arrays["detector"], VEH)
    features = detector.features(frames.sides[0].rasters[0].astype(np.float32) / 255)
    assert detector.heads(features).shape == (HEADS, 64, 64)
    assert detector.occupancy(features).shape == (OCCUPANCY_LOGITS, 64, 64)
    # the held-out evaluation of the exported graphs, as the nodes run them, on the first frames of each kind
    lists = ("rasters", "grounds", "boxes", "classes", "poses", "t_us", "ages_s", "unit_rasters", "T_inf_veh",
             "seen_by")
    short = [replace(side, **{name: getattr(side, name)[:4] for name in lists}) for side in frames.sides]
    scores = held_out_figures(detector, short)   # the fused frames again as where2comm sends them
    assert set(scores) == {VEHICLE, INFRASTRUCTURE, MERGED, FUSED, "fused_sparse"}
    assert scores[FUSED] == held_out_ap(graph_outputs(detector), [s for s in short if s.kind == FUSED])[FUSED]
    for kind in scores.values():
        assert kind["frames"] == 4 and set(kind["car_heading"]) == {"raw", "along_motion"}
        assert set(kind["occupancy_p0"]) == {"iou_near", "iou_far"}
        for shares in kind["car_heading"].values():
            assert shares["cars"] == 0 or sum(v for k, v in shares.items() if k != "cars") == pytest.approx(1, abs=2e-3)


def test_a_cooperative_training_frame_s_unit_is_as_old_as_asked_and_its_tracks_move_to_the_vehicle_s_time():
    """``aged_unit``: the unit frame ``lag`` frames before the pair's, its labelled objects as
    tracks whose velocities (from the frame before) carry each moving one over the age to where
    the same label track is at the vehicle's time (the paired unit frame, within a capture's
    50 ms and the labels' own jitter)."""
    resolved = resolve_scene("occluded-crossing@4s", pointclouds=False)
    dataset, pairs = resolved.open(), resolved.open().sequence_pairs(resolved.sequence)
    pair = pairs[30]
    paired = dataset.frame(INFRASTRUCTURE, pair.infrastructure_frame)
    aged, unit, tracked = aged_unit(dataset, pair, 3)
    assert aged.infrastructure_frame == unit.frame_id != paired.frame_id
    age_s = (paired.pointcloud_timestamp - unit.pointcloud_timestamp) / 1e6
    assert age_s == pytest.approx(0.3, abs=0.02)
    now = {o.track_id: np.array(o.box[:2]) for o in dataset.labels(paired).objects}
    ids = [o.track_id for o in dataset.labels(unit).objects if o.category in CLASS_INDEX]
    moving = np.hypot(*tracked.velocities.T) > 3.0
    assert moving.sum() >= 2
    for k in np.flatnonzero(moving):
        moved = tracked.boxes[k, :2] + tracked.velocities[k] * age_s
        assert np.hypot(*(moved - now[ids[k]])) < 0.5 < np.hypot(*(tracked.boxes[k, :2] - now[ids[k]]))
    assert aged_unit(dataset, pairs[0], 5)[2].velocities.max() == 0   # the first frame


def test_training_warps_a_unit_s_features_as_the_vehicle_does():
    """The torch warp feature fusion trains through (``unit_theta``, ``grid_sample``) against the
    one the vehicle runs (``models.fusion``, OpenCV), on a map of random features and a chain that
    turns and moves the unit's grid."""
    rng = np.random.default_rng(3)
    unit = rng.uniform(0, 1, (FEATURES, 64, 64)).astype(np.float32)
    yaw = np.radians(37.0)
    T_inf_veh = np.eye(4)
    T_inf_veh[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T_inf_veh[:3, 3] = (-31.0, 12.5, -4.0)
    unit_grid, own_grid = RASTERS[INFRASTRUCTURE].output, VEH.output
    expected = warp_features_to_vehicle(unit, T_inf_veh, unit_grid, own_grid)
    theta = torch.from_numpy(unit_theta(T_inf_veh)[None].astype(np.float32))
    sampling = torch.nn.functional.affine_grid(theta, [1, FEATURES, 64, 64], align_corners=False)
    got = torch.nn.functional.grid_sample(torch.from_numpy(unit[None]), sampling, align_corners=False)[0].numpy()
    got = clear_ego_cells(np.moveaxis(got, 0, -1), own_grid)
    assert (expected > 0).mean() > 0.2   # much of the unit's grid lies in the vehicle's
    # OpenCV interpolates with weights of 1/32
    np.testing.assert_allclose(np.moveaxis(got, -1, 0), expected, atol=0.04)


def test_a_sparse_fused_sample_sends_only_the_cells_the_unit_s_heads_are_confident_in():
    """``fused_features`` with ``sparse``: a unit whose heads are sure of nothing sends no cell, so
    the fused map is the vehicle's own (the fusion's correction is 0 where no cell is, its maxout
    the own features); sent whole, the same unit's features change it."""
    torch.manual_seed(0)
    net = BevCenterNet().eval()
    with torch.no_grad():
        net.heads.bias[:NUM_CLASSES] = -50.0   # every class heat about 0: below the heads' threshold
        own_inputs, unit_inputs = torch.rand(1, len(CHANNELS), 256, 256), torch.rand(1, len(CHANNELS), 256, 256)
        theta = torch.from_numpy(unit_theta(np.eye(4))[None].astype(np.float32))
        context = torch.from_numpy(fusion_context(np.eye(4), 0.2)[None])
        own = torch.relu(net.backbone(own_inputs))
        sparse = fused_features(net, own_inputs, unit_inputs, theta, context, sparse=torch.ones(1))
        whole = fused_features(net, own_inputs, unit_inputs, theta, context, sparse=torch.zeros(1))
    np.testing.assert_allclose(sparse.numpy(), own.numpy(), atol=1e-6)
    assert (whole - own).abs().max() > 0.01


def test_a_sensor_saw_an_object_with_enough_returns_in_its_box():
    box = np.array([[10.0, 0.0, 1.0, 4.0, 2.0, 1.5, 0.0]])
    inside = np.array([[10.0 + 0.3 * k, 0.2, 1.0] for k in range(SEEN_RETURNS)])
    far = np.array([[30.0, 5.0, 1.0]] * 20)
    assert seen(box, np.vstack([inside, far])).tolist() == [True]
    assert seen(box, np.vstack([inside[1:], far])).tolist() == [False]
    assert seen(box, inside + [0.0, 0.0, 3.0]).tolist() == [False]   # above the box
    assert seen(np.zeros((0, 7)), far).shape == (0,)


def test_fused_training_teaches_a_side_s_features_nothing_of_objects_its_sensor_missed():
    """The gradient of the fused map's loss reaches the vehicle's features everywhere but on and
    next to the object only the unit saw; the unit's still reach it there."""
    grid = VEH.output
    unseen = np.array([[20.0, -8.0, 1.0, 4.5, 1.9, 1.6, 0.3]])
    taught = taught_cells(unseen, VEH)
    col, row = int((20.0 - grid.x_min) // grid.cell), int((-8.0 - grid.y_min) // grid.cell)
    assert taught[row, col] == 0 and taught[row, col + 3] == 0 and taught[row, col + 4] == 1
    assert taught.mean() > 0.97 and taught_cells(np.zeros((0, 7)), VEH).min() == 1
    assert taught_cells(np.array([[-500.0, 0, 0, 4, 2, 1.5, 0]]), VEH).min() == 1   # off the grid

    class Identity:
        backbone = staticmethod(lambda x: x)
        fusion = staticmethod(lambda own, warped, coverage, context: torch.maximum(own, warped))

    own = torch.ones(1, 2, *grid.shape, requires_grad=True)
    unit = torch.ones(1, 2, *RASTERS[INFRASTRUCTURE].output.shape, requires_grad=True)
    theta = torch.from_numpy(unit_theta(np.eye(4))[None].astype(np.float32))
    keep = torch.from_numpy(np.stack([taught, np.ones_like(taught)])[None])
    # the unit's features the larger, then the vehicle's: the maximum passes the gradient to each in turn
    net = Identity()
    context = torch.from_numpy(fusion_context(np.eye(4), 0.0)[None])
    both = fused_features(net, own, unit * 2, theta, context, taught=keep) + \
        fused_features(net, own * 2, unit, theta, context, taught=keep)
    both.sum().backward()
    assert own.grad[0, :, row, col].abs().max() == 0 and own.grad[0, :, row, col + 4].abs().min() > 0
    assert unit.grad.abs().sum() > 0

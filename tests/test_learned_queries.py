"""The learned query modules: numpy contracts, the shipped weights, weight-file errors, a short
training run, the rotation known answer and round-trip accuracy on an evaluation seed."""
from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from models.detections import Detections
from models.fusion import INFRA_TRACK_OFFSET, MIN_FUSED_SCORE
from models.lidar.detector import FEATURES
from models.learned.queries import (AGENT_IN, FLOW_BASIS_DIM, QUERY_DIM, SCORE, QueryModules, fused_ref_points,
                                    previous_by_track)
from models.learned.trainable import query_modules
from models.learned.weights import WeightsError, weights_dir
from models.mapping import POLYLINE_POINTS, MapElements
from scenarios.geometry import wrap_angle
from training import queries as training
from training.queries.evaluation import evaluate_agent_codec, evaluate_flow, evaluate_fusion, evaluate_lanes
from training.queries.labels import TrackLabels, track_labels
from training.queries.losses import agent_loss
from training.queries.samples import lane_pool, pair_label
from training.queries.schedule import STAGE_SHARE
from training.samples import SceneTrace, SideTrace, TraceSource, scene_trace, training_scenes

EVALUATION_SCENE = ("occluded-crossing", 0)   # an evaluation seed: never trained on


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def qm() -> QueryModules:
    return QueryModules.load()


@pytest.fixture(scope="module")
def evaluation_trace() -> SceneTrace:
    return scene_trace(TraceSource.builtin(*EVALUATION_SCENE, first_s=8.0))   # what the figures need


def rotation_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def detections(n: int, seed: int = 0) -> Detections:
    rng = np.random.default_rng(seed)
    boxes = np.column_stack([rng.uniform(-60, 60, (n, 2)), rng.uniform(-2, 0, n), rng.uniform(3.8, 5.0, n),
                             rng.uniform(1.7, 2.0, n), rng.uniform(1.4, 1.7, n), rng.uniform(-np.pi, np.pi, n)])
    return Detections(boxes, rng.uniform(-10, 10, (n, 2)), rng.uniform(0.3, 1.0, n), rng.integers(0, 4, n),
                      np.arange(n, dtype=np.int64))


def polylines(m: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    start, direction = rng.uniform(-40, 40, (m, 1, 2)), rng.uniform(-1, 1, (m, 1, 2))
    points = start + np.linspace(0, 30, POLYLINE_POINTS)[None, :, None] * direction
    return points.astype(np.float32), rng.integers(0, 2, m).astype(np.uint8)


@pytest.mark.parametrize("n", [0, 1, 7])
def test_agent_api_shapes_and_types(qm, n):
    dets = detections(n)
    q, ref = qm.encode_agents(dets)
    assert q.shape == (n, QUERY_DIM) and q.dtype == np.float32 and ref.shape == (n, 3) and ref.dtype == np.float32
    back = qm.decode_agents(q, ref, dets.track_ids)
    assert isinstance(back, Detections) and len(back) == n and np.array_equal(back.track_ids, dets.track_ids)
    rotated = qm.rotate_agents(q, rotation_z(0.4))
    flow = qm.agent_flow(q, q)
    moved = qm.moved_ref_points(ref, q, 0.3)
    for out, shape in ((rotated, (n, QUERY_DIM)), (flow, (n, QUERY_DIM)), (moved, (n, 3))):
        assert isinstance(out, np.ndarray) and out.shape == shape and out.dtype == np.float32
        assert np.isfinite(out).all()
    assert np.isfinite(back.boxes).all() and ((back.scores >= 0) & (back.scores <= 1)).all()


def test_previous_by_track_takes_the_same_track_or_the_query_itself():
    q, last = np.full((3, QUERY_DIM), 1.0, np.float32), np.full((2, QUERY_DIM), 2.0, np.float32)
    previous = previous_by_track(np.array([5, 6, 7]), q, np.array([7, 9]), last)
    assert previous[0, 0] == 1.0 and previous[1, 0] == 1.0 and previous[2, 0] == 2.0


@pytest.mark.parametrize("n_vehicle, n_infra", [(0, 0), (0, 3), (4, 0), (5, 5)])
def test_fusion_contract(qm, n_vehicle, n_infra):
    vehicle = detections(n_vehicle, seed=1)
    infra = detections(n_infra, seed=1)   # the same objects where both see them: every one matches
    qv, rv = qm.encode_agents(vehicle)
    qi, ri = qm.encode_agents(infra)
    out = qm.fuse_agent_queries(qv, rv, vehicle.track_ids, qi, ri, infra.track_ids + 100)
    assert out.queries.shape[1] == QUERY_DIM and out.queries.dtype == np.float32
    assert len(out.queries) == len(out.ref_points) == len(out.track_ids) == len(out.from_infra)
    decoded = qm.decode_agents(out.queries, out.ref_points, out.track_ids)
    assert (decoded.scores >= MIN_FUSED_SCORE).all()
    # the rows come decoded already, as a decode of the fused queries gives them
    np.testing.assert_allclose(out.detections.boxes, decoded.boxes, atol=1e-4)
    np.testing.assert_allclose(out.detections.scores, decoded.scores, atol=1e-5)
    assert (out.detections.track_ids == out.track_ids).all()
    appended = out.track_ids[out.from_infra]
    assert (appended >= INFRA_TRACK_OFFSET).all()
    if n_vehicle and n_infra:
        assert not out.from_infra.any() and set(out.track_ids) <= set(vehicle.track_ids)
    if n_vehicle == 0:
        assert out.from_infra.all()


def test_without_the_fusion_mlp_a_matched_pair_keeps_the_vehicle_s_query_and_the_larger_score(qm):
    vehicle, infra = detections(5, seed=1), detections(5, seed=1)
    qv, rv = qm.encode_agents(vehicle)
    qi, ri = qm.encode_agents(infra)
    learned = qm.fuse_agent_queries(qv, rv, vehicle.track_ids, qi, ri, infra.track_ids + 100)
    plain = qm.fuse_agent_queries(qv, rv, vehicle.track_ids, qi, ri, infra.track_ids + 100, learned=False)
    kept = np.searchsorted(vehicle.track_ids, plain.track_ids)   # every row a matched one, as above
    assert not plain.from_infra.any() and len(plain.queries) > 0
    np.testing.assert_array_equal(plain.queries, qv[kept])
    best = np.maximum(qm.decode_agents(qv, rv, vehicle.track_ids).scores,
                      qm.decode_agents(qi, ri, infra.track_ids).scores)
    np.testing.assert_allclose(plain.detections.scores, best[kept], atol=1e-6)
    assert not np.allclose(learned.queries, qv[np.searchsorted(vehicle.track_ids, learned.track_ids)])


def test_a_pair_s_unit_row_pulls_the_vehicle_s_detection_less_the_further_off_it_lies():
    """Equal scores: the plain mean halfway; with a 1 m spread, a row 1 m off pulls a quarter of
    the way (0.5 x 1 / (1 + 1)), one 3 m off a twentieth (0.5 x 1 / (1 + 9))."""
    vehicle, infra = np.zeros((2, 3)), np.array([[1.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    scores = np.array([0.5, 0.5])
    np.testing.assert_allclose(fused_ref_points(vehicle, scores, infra, scores), infra / 2, atol=1e-6)
    np.testing.assert_allclose(fused_ref_points(vehicle, scores, infra, scores, spread_m=1.0),
                               [[0.25, 0.0, 0.0], [0.0, 0.15, 0.0]], atol=1e-6)


@pytest.mark.parametrize("m", [0, 1, 6])
def test_lane_api_shapes_and_types(qm, m):
    points, classes = polylines(m)
    q, ref = qm.encode_lanes(points, classes)
    assert q.shape == (m, QUERY_DIM) and q.dtype == np.float32 and ref.shape == (m, 2) and ref.dtype == np.float32
    back = qm.decode_lanes(qm.rotate_lanes(q, rotation_z(1.0)), ref)
    assert isinstance(back, MapElements) and back.polylines.shape == (m, POLYLINE_POINTS, 2)
    assert back.polylines.dtype == np.float32 and back.classes.dtype == np.uint8 and np.isfinite(back.polylines).all()


def test_missing_weights_file_names_it(tmp_path):
    with pytest.raises(WeightsError, match="queries.npz"):
        QueryModules.load(tmp_path)


def test_a_missing_flow_basis_names_its_file(tmp_path):
    (tmp_path / "queries.npz").write_bytes((weights_dir() / "queries.npz").read_bytes())
    with pytest.raises(WeightsError, match="flow_basis.npz"):
        QueryModules.load(tmp_path)


def test_the_flow_in_its_basis_keeps_the_flow(qm):
    """Flows of real tracks through the 32 shipped coefficients and back: within a few percent
    (held out at training: median 1.9 %), while a random direction is not in the basis at all."""
    dets = detections(40, seed=3)
    q, _ = qm.encode_agents(dets)
    moved = Detections(dets.boxes + np.array([0.4, 0.1, 0, 0, 0, 0, 0.02]), dets.velocities, dets.scores, dets.classes,
                       dets.track_ids)
    flow = qm.agent_flow(qm.encode_agents(moved)[0], q)
    coefficients = qm.flow_basis.coefficients(flow)
    assert coefficients.shape == (40, FLOW_BASIS_DIM) and coefficients.dtype == np.float32
    back = qm.flow_basis.flow(coefficients)
    error = np.linalg.norm(back - flow, axis=1) / np.linalg.norm(flow, axis=1)
    assert np.median(error) < 0.1
    noise = np.random.default_rng(0).standard_normal((40, QUERY_DIM)).astype(np.float32)
    random = noise + qm.flow_basis.mean
    kept = qm.flow_basis.flow(qm.flow_basis.coefficients(random))
    assert np.median(np.linalg.norm(kept - random, axis=1) / np.linalg.norm(noise, axis=1)) > 0.5


def test_corrupt_weights_file_names_it(tmp_path):
    (tmp_path / "queries.npz").write_bytes(b"not a weights file" * 10)
    with pytest.raises(WeightsError, match="queries.npz"):
        QueryModules.load(tmp_path)


def test_rotation_known_answer(qm):
    """A query turned by yaw theta decodes to heading + theta, the untransformed one keeps the old
    heading (the --no-rotation-aware ablation); velocities turn along. Measured with the shipped
    weights over these 36 cases: heading error mean 0.09 deg, max 0.22 deg; velocity error mean
    0.034 m/s; the untransformed query's heading 0.03 deg off the old one."""
    car = Detections(np.array([[30.0, -12.0, -1.0, 4.5, 1.9, 1.6, 0.3]]), np.array([[8.0, 2.5]]), np.array([0.9]),
                     np.array([0]), np.array([1]))
    q, ref = qm.encode_agents(car)
    heading_errors, velocity_errors = [], []
    for theta in np.linspace(-np.pi, np.pi, 36, endpoint=False):
        R = rotation_z(theta)
        turned = qm.decode_agents(qm.rotate_agents(q, R), ref, car.track_ids)
        heading_errors.append(abs(np.degrees(wrap_angle(turned.boxes[0, 6] - (0.3 + theta)))))
        velocity_errors.append(np.linalg.norm(turned.velocities[0] - R[:2, :2] @ car.velocities[0]))
    assert max(heading_errors) < 1.0
    assert np.mean(velocity_errors) < 0.15
    kept = qm.decode_agents(q, ref, car.track_ids)
    assert abs(np.degrees(wrap_angle(kept.boxes[0, 6] - 0.3))) < 0.5


def test_agent_round_trip_accuracy(qm, evaluation_trace):
    """Both sides' detections of an evaluation scene's first 8 s through encode and decode (1349 of
    them). Measured with the shipped weights: heading error mean 0.045 deg, size 0.10 %, velocity
    0.012 m/s, class accuracy 1.0; after a random yaw, heading 0.12 deg and velocity 0.034 m/s."""
    figures = evaluate_agent_codec(qm, [evaluation_trace], seed=1)
    assert figures["heading_error_deg"]["mean"] < 0.2
    assert figures["size_error_pct"]["mean"] < 0.5
    assert figures["velocity_error_mps"]["mean"] < 0.05
    assert figures["class_accuracy"] > 0.999
    assert figures["rotated"]["heading_error_deg"]["mean"] < 0.5
    assert figures["rotated"]["velocity_error_mps"]["mean"] < 0.15


def test_lane_round_trip_accuracy(qm, evaluation_trace):
    """Polylines of the evaluation scene's map over its first 8 s through encode and decode, per
    point (936 polylines). Measured with the shipped weights: mean 0.074 m, p95 0.148 m; after a random yaw
    mean 0.135 m; class accuracy 1.0."""
    figures = evaluate_lanes(qm, lane_pool([evaluation_trace], seed=7), seed=7)
    assert figures["roundtrip_point_error_m"]["mean"] < 0.15
    assert figures["roundtrip_point_error_m"]["p95"] < 0.3
    assert figures["rotated_point_error_m"]["mean"] < 0.25
    assert figures["class_accuracy"] > 0.999


def test_flow_compensation_beats_no_compensation(qm, evaluation_trace):
    """0.5 s ahead on the first 6 s of an evaluation scene. Measured with the shipped weights:
    centre error mean 0.645 m with the flow, 1.002 m moved along the captured velocity (the interim
    rule), 1.726 m not moved (0.63, 0.99 and 1.69 m on generator version 1's labels)."""
    short = truncated(evaluation_trace, 60)
    figures = evaluate_flow(qm, [short], [track_labels(short)])
    learned = figures["learned_flow"]["centre_m"]["mean"]
    assert learned < 0.8 * figures["interim_velocity"]["centre_m"]["mean"]
    assert learned < 0.5 * figures["no_sync"]["centre_m"]["mean"]


def test_fusion_is_confident_in_pairs_of_an_object_and_not_in_pairs_of_none():
    """The matched pairs of the first 7 s of an evaluation scene, by what they see
    (``pair_label``), with the lidar stack. Measured with the shipped weights: fused score 0.5 or
    more for 0.96 of the 476 pairs of one object and 0.08 of the 165 pairs of two detections of no
    labelled object (median 0.21; the vehicle's own score is the floor); over the first 10 s 0.88
    of 1087 and 0.17 of 555. The fusion trained on pairs of one object alone scored 0.5 or more
    for all of both over the whole scene, about 1. No other test runs these 7 s: with their clouds
    in the run's scene cache, ``auto`` resolves to lidar for any run of the same seconds."""
    qm = QueryModules.load(weights_dir("lidar"))
    trace = scene_trace(TraceSource.builtin(*EVALUATION_SCENE, first_s=7.0), "lidar")
    pairs = evaluate_fusion(qm, [trace], [track_labels(trace)])["matched_pairs"]
    assert pairs["same_object"]["pairs"] > 400 and pairs["neither"]["pairs"] > 120
    assert pairs["same_object"]["confident"] > 0.7
    assert pairs["neither"]["confident"] < 0.4


def truncated(trace: SceneTrace, frames: int) -> SceneTrace:
    """The first ``frames`` frames of both sides (the pairs within them)."""
    def side(s: SideTrace) -> SideTrace:
        return SideTrace(s.t_us[:frames], s.T_sensor_world[:frames], s.detections[:frames], s.truth_boxes[:frames],
                         s.truth_classes[:frames], s.truth_of[:frames])
    pairs = [p for p in trace.pairs if p.vehicle_index < frames and p.infra_index < frames]
    return replace(trace, vehicle=side(trace.vehicle), infra=side(trace.infra), pairs=pairs)


@pytest.mark.parametrize("perception", ["emulated", "lidar"])
def test_short_training_run_lowers_every_loss(perception):
    """Of boxes (emulated) and of the detector's features (lidar), whose encoder reads them."""
    # the training scene the other groups' tests use; for lidar the scene with clouds the lidar tests use
    first = training_scenes(1)[0]
    source = TraceSource.builtin(first.name, first.seed, first_s=8.0) if perception == "emulated" else \
        TraceSource.builtin("occluded-crossing", 0, first_s=2.0)
    trace = truncated(scene_trace(source, perception), 40)
    modules, record = training.train([trace], budget_s=4.0, seed=3)
    assert set(record["curves"]) == set(STAGE_SHARE)
    for stage, curve in record["curves"].items():
        assert curve["loss"][-1] < curve["loss"][0], stage
    qm = query_modules(modules)
    assert qm.feature_dim == (FEATURES if perception == "lidar" else None)
    out = qm.encode_agents(trace.infra.detections[5])[0]
    assert np.isfinite(out).all()
    if perception == "lidar":   # the same boxes without the features they were trained on
        without = replace(trace.infra.detections[5], features=None)
        with pytest.raises(WeightsError, match="features"):
            qm.encode_agents(without)


def test_detections_with_rows_replaces_exactly_those_rows_in_order():
    def dets(first_id: int, n: int) -> Detections:
        k = np.arange(n, dtype=float)
        return Detections(np.tile(k[:, None], 7) + first_id, np.tile(k[:, None], 2), k / 10, np.zeros(n, np.int64),
                          np.arange(first_id, first_id + n))
    base, other = dets(0, 4), dets(100, 2)
    for rows in (np.array([False, True, False, True]), np.array([1, 3])):
        out = base.with_rows(rows, other)
        assert out.track_ids.tolist() == [0, 100, 2, 101]
        np.testing.assert_array_equal(out.boxes[[1, 3]], other.boxes)
        np.testing.assert_array_equal(out.boxes[[0, 2]], base.boxes[[0, 2]])
        assert base.track_ids.tolist() == [0, 1, 2, 3]  # the original is left as it was


def test_pair_label_known_answers():
    """Which object a matched pair's fused row should be, for each kind of pair; the vehicle's
    label wins where its detection is of one (the fused row keeps its track)."""
    def side(truth_of: list[int], boxes: np.ndarray) -> SimpleNamespace:
        return SimpleNamespace(truth_of=[np.array(truth_of)] * 2, truth_boxes=[boxes] * 2)
    vehicle_boxes = np.arange(14, dtype=float).reshape(2, 7)          # labels "a", "b"
    infra_boxes = 100 + np.arange(21, dtype=float).reshape(3, 7)      # labels "A", "B", "C"
    # vehicle detections: 0 -> a, 1 -> b, 2 none; infrastructure: 0 -> A, 1 -> B, 2 none, 3 -> C
    trace = SimpleNamespace(vehicle=side([0, 1, -1], vehicle_boxes), infra=side([0, 1, -1, 2], infra_boxes))
    links = {"a": "A", "b": "B"}
    labels = TrackLabels([["a", "b"]] * 2, [["A", "B", "C"], ["A", "B"]], links, {v: k for k, v in links.items()})
    T = np.eye(4)
    T[0, 3] = 10.0
    frame = SimpleNamespace(k=1, j=0, T_inf_veh=T)

    def label(v: int, i: int) -> tuple:
        out = pair_label(trace, labels, frame, 1, v, i)
        return out.kind, None if out.box is None else out.box[0], out.infra_track
    assert label(0, 0) == ("same_object", 0.0, "A")
    assert label(0, 1) == ("two_objects", 0.0, "A")      # the vehicle's object, and its own track's velocity
    assert label(1, 2) == ("vehicle_true", 7.0, "B")
    assert label(2, 1) == ("infra_true", 7.0, "B")       # the vehicle's label of the infrastructure's object
    assert label(2, 2) == ("neither", None, None)
    assert label(2, 3) == ("gone", None, None)           # "C" is not in the labels of infrastructure frame 1
    labels.infra[1].append("C")
    assert label(2, 3) == ("infra_true", 124.0, "C")     # its label at j_now (infra_boxes[2, 0] = 114) moved by T


def test_agent_loss_holds_an_unlabelled_row_to_its_score_alone():
    gen = torch.Generator().manual_seed(0)
    raw, target = torch.randn(4, AGENT_IN, generator=gen), torch.rand(4, AGENT_IN, generator=gen)
    labelled = torch.tensor([1.0, 1.0, 0.0, 1.0])
    other = target.clone()
    other[2] = torch.rand(AGENT_IN, generator=gen)
    other[2, SCORE] = target[2, SCORE]
    assert agent_loss(raw, target, labelled=labelled) == pytest.approx(agent_loss(raw, other, labelled=labelled).item())
    other[2, SCORE] = 1.0 - target[2, SCORE]
    assert agent_loss(raw, target, labelled=labelled) != pytest.approx(agent_loss(raw, other, labelled=labelled).item())
    assert agent_loss(raw, target, labelled=torch.ones(4)).item() == pytest.approx(agent_loss(raw, target).item())
    assert agent_loss(raw, target).item() != pytest.approx(agent_loss(raw, other).item())

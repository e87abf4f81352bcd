"""The learned occupancy heads: the numpy contract, the shipped weights, their errors, a short
training run, and what the trained flow does with a tracked car."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from threadpoolctl import threadpool_info, threadpool_limits

from models.detections import Detections
from models.learned.occupancy import GROUP, HEADS, LearnedOccupancy, cell_features
from models.learned.trainable import OccupancyHead, params_of
from models.learned.weights import NODE_THREADS, WeightsError, save, use_node_threads
from scenarios.classes import CLASS_INDEX
from scenarios.geometry import INFRA_GRID, VEHICLE_GRID, BevGrid
from training import occupancy as training
from training.samples import TraceSource, scene_trace


def _cars(xy, velocity, score=0.9) -> Detections:
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(xy)
    boxes = np.column_stack([xy, np.full(n, -1.0), np.full(n, 4.5), np.full(n, 1.9), np.full(n, 1.5), np.zeros(n)])
    return Detections(boxes, np.tile(np.asarray(velocity, float), (n, 1)), np.full(n, score),
                      np.full(n, CLASS_INDEX["car"]), np.arange(n))


def _crowd(n: int, grid: BevGrid, seed: int = 0) -> Detections:
    rng = np.random.default_rng(seed)
    boxes = np.column_stack([rng.uniform(grid.x_min, grid.x_max, n), rng.uniform(grid.y_min, grid.y_max, n),
                             np.full(n, -1.0), rng.uniform(0.5, 12.0, n), rng.uniform(0.5, 2.5, n), np.full(n, 1.5),
                             rng.uniform(-np.pi, np.pi, n)])
    return Detections(boxes, rng.normal(0.0, 6.0, (n, 2)), rng.uniform(0.05, 1.0, n), rng.integers(0, 4, n),
                      np.arange(n))


def _untrained() -> tuple[dict[str, OccupancyHead], LearnedOccupancy]:
    heads = {side: OccupancyHead() for side in HEADS}
    return heads, LearnedOccupancy({side: params_of(head) for side, head in heads.items()})


@pytest.fixture(scope="module")
def shipped() -> LearnedOccupancy:
    return LearnedOccupancy.load()


@pytest.mark.parametrize("grid", [VEHICLE_GRID, INFRA_GRID])
def test_maps_have_the_grid_shape_and_probabilities_stay_in_range(grid):
    p0, p1 = _untrained()[1].occupancy_maps(_crowd(100, grid), grid)
    assert p0.shape == p1.shape == grid.shape
    assert p0.dtype == p1.dtype == np.float32
    assert np.isfinite(p0).all() and np.isfinite(p1).all()
    assert p0.min() >= 0.0 and p0.max() <= 1.0


@pytest.mark.parametrize("grid", [VEHICLE_GRID, INFRA_GRID])
def test_no_detections_give_empty_maps(grid, shipped):
    p0, p1 = shipped.occupancy_maps(Detections.empty(), grid)
    assert p0.shape == grid.shape and not p0.any() and not p1.any()


def test_a_grid_without_a_head_is_refused():
    with pytest.raises(ValueError, match="no occupancy head"):
        _untrained()[1].occupancy_maps(_cars([0, 0], [0, 0]), BevGrid(0.0, 10.0, 0.0, 10.0))


def test_cells_far_from_every_detection_stay_exactly_zero(shipped):
    dets = _cars([[20.0, 0.0]], [5.0, 0.0])
    p0, p1 = shipped.occupancy_maps(dets, VEHICLE_GRID)
    features = cell_features(dets, VEHICLE_GRID)
    untouched = np.ones(VEHICLE_GRID.shape[0] * VEHICLE_GRID.shape[1], bool)
    untouched[features.cells] = untouched[features.between] = False
    assert not p0.reshape(-1)[untouched].any() and not p1.reshape(-1)[untouched].any()


def test_shipped_weights_give_finite_deterministic_maps(shipped):
    dets = _crowd(60, INFRA_GRID, seed=3)
    first = shipped.occupancy_maps(dets, INFRA_GRID)
    second = shipped.occupancy_maps(dets, INFRA_GRID)
    for a, b in zip(first, second):
        assert np.isfinite(a).all()
        np.testing.assert_array_equal(a, b)
    for t in (0.0, 0.5, 1.0, 2.0):
        p = np.clip(first[0] + t * first[1], 0.0, 1.0)
        assert p.min() >= 0.0 and p.max() <= 1.0


def _at(p: np.ndarray, grid: BevGrid, x: float, y: float) -> float:
    col, row = np.floor(grid.to_pixels(np.array([x, y]))).astype(int)
    return float(p[row, col])


def test_the_trained_flow_carries_a_tracked_car_forward(shipped):
    """A car at x = 20 m (4.5 m long) driving +x at 4 m/s: occupied where it is now, not yet 6 m
    ahead; after a second occupied where its centre then is and no longer where its tail was."""
    p0, p1 = shipped.occupancy_maps(_cars([[20.0, 0.0]], [4.0, 0.0]), VEHICLE_GRID)

    def at(t: float, x: float) -> float:
        return _at(np.clip(p0 + t * p1, 0.0, 1.0), VEHICLE_GRID, x, 0.0)

    assert at(0.0, 20.0) >= 0.5 and at(0.0, 26.0) < 0.5
    assert at(1.0, 24.0) >= 0.5 and at(1.0, 18.5) < 0.5


def test_a_parked_car_stays_occupied(shipped):
    p0, p1 = shipped.occupancy_maps(_cars([[60.0, 10.0]], [0.0, 0.0]), INFRA_GRID)
    assert _at(np.clip(p0 + 2.0 * p1, 0.0, 1.0), INFRA_GRID, 60.0, 10.0) >= 0.5


def test_missing_and_corrupt_weights_name_the_file(tmp_path):
    with pytest.raises(WeightsError, match="occupancy.npz") as missing:
        LearnedOccupancy.load(tmp_path)
    assert missing.value.path == tmp_path / "occupancy.npz"
    (tmp_path / "occupancy.npz").write_bytes(b"\x00not a weights file")
    with pytest.raises(WeightsError, match="occupancy.npz"):
        LearnedOccupancy.load(tmp_path)


def test_saved_heads_load_back(tmp_path):
    heads, model = _untrained()
    save(GROUP, heads, {"note": "test"}, tmp_path)
    loaded = LearnedOccupancy.load(tmp_path)
    dets = _crowd(30, VEHICLE_GRID, seed=5)
    for a, b in zip(model.occupancy_maps(dets, VEHICLE_GRID), loaded.occupancy_maps(dets, VEHICLE_GRID)):
        np.testing.assert_array_equal(a, b)


def _flow_only() -> LearnedOccupancy:
    return LearnedOccupancy({side: params_of(OccupancyHead(makes_p0=False)) for side in HEADS})


def test_heads_without_a_p0_net_take_the_detector_s_p0_and_add_the_flow_near_detections():
    model = _flow_only()
    assert model.takes_p0 and not _untrained()[1].takes_p0
    dets = _cars([[20.0, 0.0]], [5.0, 0.0])
    given = np.zeros(VEHICLE_GRID.shape, np.float32)
    given[10:20, 30:50] = 0.7   # somewhere no detection is: the detector's P0 is kept as it is
    p0, p1 = model.occupancy_maps(dets, VEHICLE_GRID, given)
    np.testing.assert_array_equal(p0, given)
    reached = np.zeros(VEHICLE_GRID.shape[0] * VEHICLE_GRID.shape[1], bool)
    features = cell_features(dets, VEHICLE_GRID)
    reached[features.cells] = reached[features.between] = True
    assert p1.reshape(-1)[reached].any() and not p1.reshape(-1)[~reached].any()


@pytest.mark.parametrize("grid", [VEHICLE_GRID, INFRA_GRID])
def test_p0_alone_is_the_maps_p0_to_the_bit(grid):
    dets = _crowd(60, grid, seed=2)   # moving boxes: cells their sweeps reach are interpolated
    given = np.random.default_rng(1).uniform(0, 1, grid.shape).astype(np.float32)
    for model, p0 in ((_untrained()[1], None), (_flow_only(), given)):
        now = model.occupancy_now(dets, grid, p0)
        np.testing.assert_array_equal(now, model.occupancy_maps(dets, grid, p0)[0])
        assert now.dtype == np.float32 and now.any()
    assert model.occupancy_now(dets, grid, given) is not given


def test_p0_is_given_exactly_where_the_heads_take_it():
    dets, given = _cars([[20.0, 0.0]], [5.0, 0.0]), np.zeros(VEHICLE_GRID.shape, np.float32)
    with pytest.raises(ValueError, match="take P0"):
        _flow_only().occupancy_maps(dets, VEHICLE_GRID)
    with pytest.raises(ValueError, match="make P0 themselves"):
        _untrained()[1].occupancy_maps(dets, VEHICLE_GRID, given)


def test_flow_only_heads_are_refused_for_a_backend_without_an_occupancy_head(tmp_path):
    save(GROUP, {side: OccupancyHead(makes_p0=False) for side in HEADS}, {"note": "test"}, tmp_path)
    assert LearnedOccupancy.load(tmp_path).takes_p0
    with pytest.raises(WeightsError, match="occupancy head, which the object backend has not"):
        LearnedOccupancy.load(tmp_path, object())


def test_a_short_training_run_lowers_both_losses():
    torch.set_num_threads(1)
    # the training scene the other groups' tests use
    trace = scene_trace(TraceSource.builtin("straight", 1000, first_s=8.0))
    _, curves = training.train_side([trace], "infra", float("inf"), float("inf"), seed=0,
                                    steps={"p0": 300, "flow": 300})
    assert curves["p0_bce"][-1] < curves["p0_bce"][0]
    assert curves["flow_loss"][-1] < curves["flow_loss"][0]


def test_a_lidar_trace_holds_its_detector_s_p0_and_trains_the_flow_alone():
    torch.set_num_threads(1)
    trace = scene_trace(TraceSource.builtin("occluded-crossing", 0, first_s=2.0), "lidar")  # with its clouds
    assert trace.vehicle.p0 is not None and len(trace.vehicle.p0) == len(trace.vehicle.t_us)
    assert trace.vehicle.p0[0].shape == VEHICLE_GRID.shape and trace.infra.p0[0].shape == INFRA_GRID.shape
    head, curves = training.train_side([trace], "vehicle", float("inf"), float("inf"), seed=0,
                                       steps={"p0": 300, "flow": 200})
    assert not hasattr(head, "p0_net") and curves["p0_bce"] is None
    assert curves["flow_loss"][-1] < curves["flow_loss"][0]


def test_loading_weights_leaves_the_blas_threads_as_the_program_set_them():
    def blas_threads() -> set[int]:
        return {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"}

    with threadpool_limits(NODE_THREADS + 1, user_api="blas"):
        LearnedOccupancy.load()
        assert blas_threads() == {NODE_THREADS + 1}
        use_node_threads()  # what each node does at start
        assert blas_threads() == {NODE_THREADS}

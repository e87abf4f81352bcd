"""The learned planner: the numpy contract, the shipped weights, their errors, a short training
run, the reference path, and known answers of the refinement."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from evaluation.planning import PlanningAccumulator
from models.detections import Detections
from models.learned.planner import LearnedPlanner, ReferencePath, ego_state
from models.learned.trainable import PlannerNet, params_of
from models.learned.weights import WeightsError
from models.mapping import LANE, POLYLINE_POINTS, MapElements
from models.plan_refinement import PlanRefiner
from scenarios.classes import CLASS_INDEX
from scenarios.geometry import VEHICLE_GRID, make_transform
from scenarios.maps import HDMap, Lane
from training import planner as training
from training.samples import TraceSource, scene_trace

STEP_US = 100_000


def _road(half_width: float = 1.75) -> HDMap:
    """One straight lane along world x, centred on y = 0."""
    x = np.linspace(-60.0, 200.0, 66)
    centre = np.column_stack([x, np.zeros_like(x)])
    lane = Lane("a", "CITY_DRIVING", centre + [0.0, half_width], centre - [0.0, half_width], centre)
    return HDMap(lanes={"a": lane})


def _history(speed: float, frames: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Poses driving +x at ``speed``, ending at the world origin."""
    t_us = np.arange(frames) * STEP_US
    poses = np.stack([make_transform(np.eye(3), np.array([speed * (t - t_us[-1]) / 1e6, 0.0, 0.0])) for t in t_us])
    return poses, t_us


def _no_lanes() -> MapElements:
    return MapElements(np.zeros((0, POLYLINE_POINTS, 2), np.float32), np.zeros(0, np.uint8))


def _lanes(n: int) -> MapElements:
    x = np.linspace(-20.0, 40.0, POLYLINE_POINTS)
    lines = np.stack([np.column_stack([x, np.full_like(x, 3.5 * (i - n / 2))]) for i in range(n)])
    return MapElements(lines.astype(np.float32), np.full(n, LANE, np.uint8))


def _crowd(n: int, seed: int = 0) -> Detections:
    rng = np.random.default_rng(seed)
    boxes = np.column_stack([rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), np.full(n, -1.0), np.full(n, 4.5),
                             np.full(n, 1.9), np.full(n, 1.5), rng.uniform(-np.pi, np.pi, n)])
    return Detections(boxes, rng.normal(0, 5, (n, 2)), rng.uniform(0.1, 1.0, n), rng.integers(0, 4, n), np.arange(n))


def _box(x: float, y: float, yaw: float = 0.0, length: float = 4.5, width: float = 1.9) -> np.ndarray:
    return np.array([x, y, -1.0, length, width, 1.5, yaw])


def _collisions(plan: np.ndarray, boxes_per_step: list[np.ndarray]) -> float:
    scores = PlanningAccumulator()
    clear_expert = np.tile([-40.0, 0.0], (10, 1))  # the metric forgives steps where the expert collides
    scores.add_frame(plan, clear_expert, boxes_per_step, lambda points: np.ones(len(points), bool))
    return scores.summary()["collision_rate"]["4.5s"]


def _offroad(plan: np.ndarray, drivable: np.ndarray) -> float:
    scores = PlanningAccumulator()
    scores.add_frame(plan, plan, [np.zeros((0, 7))] * 10, drivable)
    return scores.summary()["offroad_rate"]["4.5s"]


@pytest.fixture(scope="module")
def shipped() -> LearnedPlanner:
    return LearnedPlanner.load(_road(), VEHICLE_GRID)


@pytest.mark.parametrize("hd_map", [_road(), None], ids=["on a map", "off the map"])
@pytest.mark.parametrize("scene", ["empty", "crowded"])
def test_plan_is_ten_finite_waypoints(hd_map, scene):
    history, history_us = _history(8.0)
    occupancy = np.zeros(VEHICLE_GRID.shape, np.float32)
    dets, lanes = (Detections.empty(), _no_lanes()) if scene == "empty" else (_crowd(200), _lanes(60))
    if scene == "crowded":
        occupancy[90:110, 120:140] = 0.9
    untrained = params_of(PlannerNet())
    plan = LearnedPlanner(hd_map, VEHICLE_GRID, untrained).plan(history, history_us, "straight", occupancy, dets, lanes)
    assert plan.shape == (10, 2) and plan.dtype == np.float64 and np.isfinite(plan).all()


def test_a_single_pose_of_history_is_enough(shipped):
    history, history_us = _history(0.0, frames=1)
    plan = shipped.plan(history, history_us, "left", np.zeros(VEHICLE_GRID.shape, np.float32),
                        Detections.empty(), _no_lanes())
    assert plan.shape == (10, 2) and np.isfinite(plan).all()


def test_shipped_planner_drives_on_along_an_empty_road(shipped):
    history, history_us = _history(8.0)
    plan = shipped.plan(history, history_us, "straight", np.zeros(VEHICLE_GRID.shape, np.float32),
                        Detections.empty(), _lanes(2))
    assert np.isfinite(plan).all()
    assert (np.diff(plan[:, 0]) >= 0).all() and plan[-1, 0] > 15.0  # keeps going, forwards
    assert np.abs(plan[:, 1]).max() < 0.5                             # in its lane


def test_shipped_planner_stops_short_of_a_blocked_lane(shipped):
    history, history_us = _history(8.0)
    occupancy = np.zeros(VEHICLE_GRID.shape, np.float32)
    col, row = np.floor(VEHICLE_GRID.to_pixels(np.array([14.0, 0.0]))).astype(int)
    occupancy[row - 4:row + 4, col:col + 9] = 1.0  # a stopped car 14-18.5 m ahead in the ego's lane
    blocked = Detections(_box(16.25, 0.0)[None], np.zeros((1, 2)), np.array([0.95]),
                         np.array([CLASS_INDEX["car"]]), np.array([1]))
    plan = shipped.plan(history, history_us, "straight", occupancy, blocked, _lanes(2))
    assert plan[:, 0].max() < 14.0 - 2.0


def test_missing_and_corrupt_weights_name_the_file(tmp_path):
    with pytest.raises(WeightsError, match="planner.npz") as missing:
        LearnedPlanner.load(_road(), VEHICLE_GRID, tmp_path)
    assert missing.value.path == tmp_path / "planner.npz"
    (tmp_path / "planner.npz").write_bytes(b"garbage")
    with pytest.raises(WeightsError, match="planner.npz"):
        LearnedPlanner.load(_road(), VEHICLE_GRID, tmp_path)


def test_reference_path_coordinates_round_trip():
    theta = np.linspace(0.0, np.pi / 2, 40)
    path = ReferencePath.through(np.column_stack([20 * np.sin(theta), 20 * (1 - np.cos(theta))]))  # a left bend
    s = np.array([3.0, 12.5, 25.0, 60.0])
    points, tangents = path.frame_at(s)
    offset = np.array([0.4, -0.8, 0.0, 1.2])
    xy = points + offset[:, None] * np.column_stack([-tangents[:, 1], tangents[:, 0]])
    along, across = path.to_path_frame(xy)
    np.testing.assert_allclose(along, s, atol=0.05)
    np.testing.assert_allclose(across, offset, atol=0.05)


def test_ego_state_reads_speed_and_acceleration():
    history, history_us = _history(6.0)
    state = ego_state(history, history_us)
    assert state.speed == pytest.approx(6.0) and state.acceleration == pytest.approx(0.0, abs=1e-6)
    assert ego_state(history[-1:], history_us[-1:]).speed == 0.0


def test_refinement_leaves_a_clear_on_road_plan_alone():
    plan = np.column_stack([2.0 * np.arange(1, 11), np.zeros(10)])
    drivable = np.zeros(VEHICLE_GRID.shape, bool)
    drivable[80:120, :] = True  # |y| < 10 m
    refined = PlanRefiner(VEHICLE_GRID).refine(plan, np.zeros(VEHICLE_GRID.shape, np.float32), Detections.empty(),
                                               drivable)
    np.testing.assert_array_equal(refined, plan)


def test_refinement_moves_a_plan_out_of_an_occupied_blob():
    plan = np.column_stack([2.0 * np.arange(1, 11), np.zeros(10)])
    occupancy = np.zeros(VEHICLE_GRID.shape, np.float32)
    blob = _box(12.0, -0.5, length=2.0, width=2.0)  # cells x 11..13, y -1.5..0.5: across most of the ego's lane
    col, row = np.floor(VEHICLE_GRID.to_pixels(np.array([11.0, -1.5]))).astype(int)
    occupancy[row:row + 4, col:col + 4] = 1.0
    drivable = np.zeros(VEHICLE_GRID.shape, bool)
    drivable[80:120, :] = True
    assert _collisions(plan, [blob[None]] * 10) > 0
    refined = PlanRefiner(VEHICLE_GRID).refine(plan, occupancy, Detections.empty(), drivable)
    assert _collisions(refined, [blob[None]] * 10) == 0
    assert np.abs(refined - plan).max() < 6.0


def test_refinement_gives_way_to_a_crossing_car():
    plan = np.column_stack([2.0 * np.arange(1, 11), np.zeros(10)])
    # crossing from the right at 4 m/s, in the ego's path 12 m ahead after 3 s, when the ego is there
    crossing = Detections(_box(12.0, -12.0, yaw=np.pi / 2)[None], np.array([[0.0, 4.0]]), np.array([0.9]),
                          np.array([CLASS_INDEX["car"]]), np.array([7]))
    future = [crossing.moved(0.5 * (k + 1)).boxes for k in range(10)]
    drivable = np.ones(VEHICLE_GRID.shape, bool)
    assert _collisions(plan, future) > 0
    refined = PlanRefiner(VEHICLE_GRID).refine(plan, np.zeros(VEHICLE_GRID.shape, np.float32), crossing, drivable)
    assert _collisions(refined, future) == 0


def test_refinement_brings_a_plan_back_onto_the_road():
    plan = np.column_stack([2.0 * np.arange(1, 11), np.linspace(0.15, 1.5, 10)])  # drifting over the left kerb
    drivable = np.zeros(VEHICLE_GRID.shape, bool)
    drivable[96:104, :] = True  # |y| < 2 m
    assert _offroad(plan, drivable) > 0
    refined = PlanRefiner(VEHICLE_GRID).refine(plan, np.zeros(VEHICLE_GRID.shape, np.float32), Detections.empty(),
                                               drivable)
    assert _offroad(refined, drivable) == 0


def test_a_short_training_run_lowers_the_loss():
    torch.set_num_threads(1)
    # the training scene the other groups' tests use
    trace = scene_trace(TraceSource.builtin("straight", 1000, first_s=8.0))
    samples = training.samples_of(training.fused_frames(trace), LearnedPlanner(trace.hd_map, VEHICLE_GRID))
    assert len(samples.inputs) >= 30  # the frames of the 8 s with the expert's 5 s ahead of them
    _, curve = training.fit(samples, budget_s=float("inf"), seed=0, steps=300)
    assert curve[-1] < 0.85 * curve[0]

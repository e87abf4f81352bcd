"""L2, collision and off-road rates of plans, with known answers (UniAD / ST-P3 averaging)."""
from __future__ import annotations

import numpy as np
import pytest

from evaluation.detection import bev_iou
from evaluation.planning import EGO_LENGTH_M, EGO_WIDTH_M, PlanningAccumulator, ego_footprints, footprints_overlap
from scenarios.geometry import VEHICLE_GRID

HORIZONS = ("2.5s", "3.5s", "4.5s")
# 5 m/s straight ahead: waypoint k at 2.5 (k + 1) m
EXPERT = np.stack([2.5 * np.arange(1, 11), np.zeros(10)], axis=1)
NO_BOXES = [np.zeros((0, 7))] * 10
EVERYWHERE = np.ones(VEHICLE_GRID.shape, bool)


def lateral(trajectory: np.ndarray, dy) -> np.ndarray:
    out = trajectory.copy()
    out[:, 1] += dy
    return out


def summary_of(frames) -> dict:
    """The summary of ``(plan, expert, future_boxes, drivable)`` frames."""
    acc = PlanningAccumulator()
    for frame in frames:
        acc.add_frame(*frame)
    return acc.summary()


def by_horizon(values_per_step, scale: float = 1.0) -> dict:
    """Expected figures of one frame's per-step values: the mean up to each horizon, and their mean."""
    values = np.asarray(values_per_step, dtype=np.float64) * scale
    figures = {"2.5s": values[:5].mean(), "3.5s": values[:7].mean(), "4.5s": values[:9].mean()}
    return {**figures, "avg": np.mean(list(figures.values()))}


def approx(figures: dict) -> dict:
    return {k: pytest.approx(v) for k, v in figures.items()}


def box_at(point, length: float = 4.0, width: float = 2.0) -> np.ndarray:
    return np.array([[point[0], point[1], 0.8, length, width, 1.6, 0.0]])


def boxes_at_step(step: int, boxes: np.ndarray) -> list[np.ndarray]:
    return [boxes if k == step else np.zeros((0, 7)) for k in range(10)]


# --- footprint --------------------------------------------------------------------------------

def test_the_ego_footprint_heads_along_the_trajectory():
    plan = np.array([[0.05, 0.0], [0.05, 2.0], [2.05, 4.0], [2.1, 4.0]] + [[2.1, 4.0]] * 6)
    boxes = ego_footprints(plan)
    np.testing.assert_allclose(boxes[:, :2], plan)
    np.testing.assert_allclose(boxes[:, 3:5], np.tile([EGO_LENGTH_M, EGO_WIDTH_M], (10, 1)))
    # the first step is shorter than 0.1 m: the ego's own heading; then up, diagonal, and kept
    np.testing.assert_allclose(boxes[:, 6], [0.0, np.pi / 2, np.pi / 4] + [np.pi / 4] * 7)


# --- L2 ---------------------------------------------------------------------------------------

def test_the_expert_itself_scores_zero_everywhere():
    summary = summary_of([(EXPERT, EXPERT, NO_BOXES, EVERYWHERE)])
    assert set(summary) == {"l2_m", "collision_rate", "offroad_rate"}
    for figures in summary.values():
        assert figures == {"2.5s": 0.0, "3.5s": 0.0, "4.5s": 0.0, "avg": 0.0}


def test_a_constant_lateral_offset_is_its_l2():
    assert summary_of([(lateral(EXPERT, 1.0), EXPERT, NO_BOXES, EVERYWHERE)])["l2_m"] == approx(by_horizon([1.0] * 10))


def test_l2_at_a_horizon_averages_the_steps_up_to_it():
    drift = 0.1 * np.arange(1, 11)
    figures = summary_of([(lateral(EXPERT, drift), EXPERT, NO_BOXES, EVERYWHERE)])["l2_m"]
    assert figures == approx({"2.5s": 0.3, "3.5s": 0.4, "4.5s": 0.5, "avg": 0.4})


# --- collisions -------------------------------------------------------------------------------

def test_a_box_on_the_plan_at_3_s_counts_from_3_5_s_on():
    plan = lateral(EXPERT, 3.0)  # 3 m beside the expert: the box there misses the expert's path
    hit = [k == 5 for k in range(10)]
    figures = summary_of([(plan, EXPERT, boxes_at_step(5, box_at(plan[5])), EVERYWHERE)])["collision_rate"]
    assert figures == approx(by_horizon(hit, 100.0))
    assert figures["2.5s"] == 0.0 and figures["3.5s"] == pytest.approx(100 / 7)


def test_a_box_elsewhere_or_at_another_step_is_no_collision():
    plan = lateral(EXPERT, 3.0)
    assert summary_of([(plan, EXPERT, boxes_at_step(5, box_at(plan[5] + [0.0, 5.0])), EVERYWHERE)]
                      )["collision_rate"]["4.5s"] == 0.0
    assert summary_of([(plan, EXPERT, boxes_at_step(4, box_at(plan[7])), EVERYWHERE)])["collision_rate"]["4.5s"] == 0.0


def test_a_collision_of_the_expert_too_is_left_out_of_the_count_not_the_total():
    plan = lateral(EXPERT, 0.5)
    on_both = boxes_at_step(5, box_at(plan[5]))
    assert summary_of([(plan, EXPERT, on_both, EVERYWHERE)])["collision_rate"] == by_horizon([0] * 10)
    only_plan = lateral(EXPERT, 3.0)
    figures = summary_of([(plan, EXPERT, on_both, EVERYWHERE),
                          (only_plan, EXPERT, boxes_at_step(5, box_at(only_plan[5])), EVERYWHERE)])["collision_rate"]
    # one collision in 2 frames x 7 steps, as UniAD divides by every frame
    assert figures["3.5s"] == pytest.approx(100 / 14)


def test_a_box_that_only_the_turned_footprint_reaches_counts():
    """The footprint turns with the trajectory: a box beside the straight footprint hits the turned one."""
    plan = EXPERT.copy()
    plan[5:] = plan[4] + np.stack([np.zeros(5), 2.5 * np.arange(1, 6)], axis=1)  # turn left at step 5
    # 1.8 m ahead of the turned ego, which would leave it clear of a straight one (half width 0.925 m)
    side_box = box_at(plan[5] + [0.0, 1.8], length=0.5, width=0.5)
    figures = summary_of([(plan, EXPERT, boxes_at_step(5, side_box), EVERYWHERE)])["collision_rate"]
    assert figures["3.5s"] == pytest.approx(100 / 7)



def random_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.column_stack([rng.uniform(-4, 4, (n, 2)), np.zeros(n), rng.uniform(0.3, 5, (n, 2)), np.ones(n),
                            rng.uniform(-4, 4, n)])


def test_footprints_overlap_where_their_bev_iou_is_positive():
    rng = np.random.default_rng(0)
    a, b = random_boxes(rng, 3000), random_boxes(rng, 3000)
    expected = [bev_iou(x[None], y[None])[0, 0] > 0 for x, y in zip(a, b)]
    assert 0.1 < np.mean(expected) < 0.9
    np.testing.assert_array_equal(footprints_overlap(a, b), expected)


@pytest.mark.parametrize("dx, dy, overlap", [(4.0, 0.0, False), (0.0, 2.0, False), (4.0, 2.0, False),
                                             (-4.0, -2.0, False), (4.001, 0.0, False), (3.999, 0.0, True),
                                             (0.0, 1.999, True), (3.999, 1.999, True)])
def test_footprints_that_only_touch_do_not_overlap(dx, dy, overlap):
    """A 4 x 2 box and its copy beside it, edges or corners touching exactly: no area in common."""
    box = box_at((1.5, -2.25))
    other = box_at((1.5 + dx, -2.25 + dy))
    assert footprints_overlap(box, other)[0] == overlap == (bev_iou(box, other)[0, 0] > 0)


@pytest.mark.parametrize("yaw", [0.4, -2.3])
@pytest.mark.parametrize("along, overlap", [(1.0, True), (3.9, True), (4.1, False), (8.0, False)])
def test_yawed_footprints_with_collinear_edges(yaw, along, overlap):
    box = box_at((2.0, 1.0))[0]
    box[6] = yaw
    ahead = box.copy()
    ahead[:2] += along * np.array([np.cos(yaw), np.sin(yaw)])
    assert footprints_overlap(box, ahead)[0] == overlap == (bev_iou(box[None], ahead[None])[0, 0] > 0)

# --- off-road ---------------------------------------------------------------------------------

def road_within(half_width_m: float) -> np.ndarray:
    """A straight road along x: the cells whose centre lies within ``half_width_m`` of y = 0."""
    return np.abs(VEHICLE_GRID.cell_centres()[..., 1]) <= half_width_m


def test_a_plan_leaving_the_road_is_off_road_from_that_step():
    plan = EXPERT.copy()
    plan[7:, 1] = 6.0  # steps 7.. leave a 6 m wide road
    off = [k >= 7 for k in range(10)]
    assert summary_of([(plan, EXPERT, NO_BOXES, road_within(3.0))])["offroad_rate"] == approx(by_horizon(off, 100.0))


def test_a_corner_off_the_road_is_enough():
    # the footprint's corners lie at y = +-0.925: inside a 2 m wide road, outside a 1 m wide one
    assert summary_of([(EXPERT, EXPERT, NO_BOXES, road_within(1.0))])["offroad_rate"]["avg"] == 0.0
    assert summary_of([(EXPERT, EXPERT, NO_BOXES, road_within(0.5))])["offroad_rate"] == by_horizon([1] * 10, 100.0)


def test_leaving_the_grid_is_off_road():
    plan = np.stack([5.5 * np.arange(1, 11), np.zeros(10)], axis=1)  # front corners past 50 m from step 8
    figures = summary_of([(plan, plan, NO_BOXES, EVERYWHERE)])["offroad_rate"]
    assert figures == approx(by_horizon([k >= 8 for k in range(10)], 100.0))


def test_the_drivable_area_may_be_a_test_of_points():
    plan = EXPERT.copy()
    plan[7:, 1] = 6.0
    by_mask = summary_of([(plan, EXPERT, NO_BOXES, road_within(3.0))])["offroad_rate"]
    by_test = summary_of([(plan, EXPERT, NO_BOXES, lambda points: np.abs(points[:, 1]) <= 3.0)])["offroad_rate"]
    assert by_test == by_mask and by_test["4.5s"] > 0


# --- the rest ---------------------------------------------------------------------------------

def test_frames_average_together():
    summary = summary_of([(lateral(EXPERT, 1.0), EXPERT, NO_BOXES, EVERYWHERE),
                          (lateral(EXPERT, 3.0), EXPERT, NO_BOXES, EVERYWHERE)])
    assert summary["l2_m"] == approx(by_horizon([2.0] * 10))


def test_no_frames_leave_every_figure_undefined():
    empty = {"2.5s": None, "3.5s": None, "4.5s": None, "avg": None}
    assert PlanningAccumulator().summary() == {"l2_m": empty, "collision_rate": empty, "offroad_rate": empty}


def test_inputs_that_do_not_fit_are_refused():
    acc = PlanningAccumulator()
    with pytest.raises(ValueError):
        acc.add_frame(EXPERT[:6], EXPERT, NO_BOXES, EVERYWHERE)
    with pytest.raises(ValueError):
        acc.add_frame(EXPERT, EXPERT, NO_BOXES[:6], EVERYWHERE)
    with pytest.raises(ValueError):
        acc.add_frame(EXPERT, EXPERT, NO_BOXES, np.ones((100, 100), bool))
    assert acc.num_frames == 0

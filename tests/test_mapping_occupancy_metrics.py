"""Map rasterisation, lane / crosswalk IoU and occupancy IoU near and far, with known answers.

Shapes here keep their edges 0.1 m or more inside a 0.5 m cell, never on a cell side, so that
the touched cells are unambiguous: a span ``[a, b]`` in x touches the columns
``floor((a + 50) / 0.5)`` to ``floor((b + 50) / 0.5)`` of VEHICLE_GRID.
"""
from __future__ import annotations

import numpy as np
import pytest

from evaluation.mapping import MappingAccumulator, SummedIou, _join_ring, _widened, fill_polygons, rasterize_elements
from evaluation.occupancy import OccupancyAccumulator, occupancy_of_boxes
from models.mapping import CROSSWALK, LANE, MapElements, resample
from models.occupancy import footprint_map
from scenarios.geometry import VEHICLE_GRID

GRID = VEHICLE_GRID


def elements(*lines: tuple[int, list]) -> MapElements:
    """``MapElements`` of ``(class, points)``, resampled to 20 points as the mapping head gives them
    unless they are 20 already."""
    polylines = [points if len(points) == 20 else resample(np.asarray(points, dtype=np.float64)) for _, points in lines]
    return MapElements(np.array(polylines, np.float32).reshape(-1, 20, 2), np.array([c for c, _ in lines], np.uint8))


def lane_along_x(y: float) -> tuple[int, list]:
    return LANE, [(-10.1, y), (9.9, y)]


# x in [20.2, 23.8] -> columns 140..147; y in [-3.8, 3.8] -> rows 92..107: 8 x 16 cells. The closed
# outline's points repeated to make 20 keep its corners, which resampling would cut.
CROSSWALK_OUTLINE = (CROSSWALK,
                     np.repeat([(20.2, -3.8), (23.8, -3.8), (23.8, 3.8), (20.2, 3.8), (20.2, -3.8)], 4, axis=0))


def cells(mask: np.ndarray) -> tuple[list[int], list[int]]:
    rows, cols = np.nonzero(mask)
    return sorted(set(rows.tolist())), sorted(set(cols.tolist()))


# --- rasterisation ----------------------------------------------------------------------------

def test_a_straight_lane_covers_the_cells_its_width_touches():
    masks = rasterize_elements(elements(lane_along_x(0.1)), GRID, lane_width_m=1.0)
    assert masks["lane"].shape == GRID.shape and masks["lane"].dtype == bool
    # y in [-0.4, 0.6] touches rows 99..101; x in [-10.1, 9.9] columns 79..119
    assert cells(masks["lane"]) == ([99, 100, 101], list(range(79, 120)))
    assert masks["lane"].sum() == 3 * 41 and not masks["crosswalk"].any()
    wide = rasterize_elements(elements(lane_along_x(0.1)), GRID, lane_width_m=2.0)["lane"]
    assert cells(wide)[0] == [98, 99, 100, 101, 102]  # y in [-0.9, 1.1]


def test_a_crosswalk_is_filled_not_outlined():
    masks = rasterize_elements(elements(CROSSWALK_OUTLINE), GRID)
    assert cells(masks["crosswalk"]) == (list(range(92, 108)), list(range(140, 148)))
    assert masks["crosswalk"].sum() == 16 * 8 and not masks["lane"].any()


# A right-angle bend given as its 20 points, so that resampling does not round it off.
BENT_LANE = (LANE, np.concatenate([np.linspace((0.1, 0.1), (10.1, 0.1), 10),
                                   np.linspace((10.1, 0.1), (10.1, 10.1), 11)[1:]]))


@pytest.mark.parametrize("lane", [BENT_LANE, (LANE, [(0.1, 0.1), (10.1, 0.1), (10.1, 10.1)])],
                         ids=["sharp", "resampled"])
@pytest.mark.parametrize("width", [1.0, 3.0])
def test_a_bent_lane_has_no_gap_at_its_bend_and_stays_within_its_width(lane, width):
    lane = elements(lane)
    mask = rasterize_elements(lane, GRID, lane_width_m=width)["lane"]
    centres = GRID.cell_centres()
    points = lane.polylines[0].astype(np.float64)
    a, b = points[:-1][None, None], points[1:][None, None]
    along = np.clip(((centres[..., None, :] - a) * (b - a)).sum(-1) / ((b - a) ** 2).sum(-1), 0, 1)
    distance = np.linalg.norm(centres[..., None, :] - (a + along[..., None] * (b - a)), axis=-1).min(-1)
    # every cell whose centre lies within half the width, the bend's included, away from the flat ends
    away_from_ends = (centres[..., 0] > 0.1 + width / 2) & (centres[..., 1] < 10.1 - width / 2)
    assert mask[(distance <= width / 2) & away_from_ends].all()
    # and none a cell's touching reach (half its diagonal) beyond, nor a 2 % wider join
    assert not mask[distance > 1.02 * width / 2 + 0.5 / np.sqrt(2)].any()


def widened_polyline(points, half_width: float) -> list[np.ndarray]:
    """The convex pieces ``rasterize_elements`` fills for one ``(P, 2)`` lane: its rectangles, then its joins."""
    rectangles, vertices = _widened(np.asarray(points, dtype=np.float64)[None], half_width)
    return [*rectangles, *(vertices[:, None] + _join_ring(half_width))]


def test_widening_drops_repeated_points_and_a_single_point_has_no_area():
    pieces = widened_polyline(np.array([(0.0, 0.0), (0.0, 0.0), (4.0, 0.0)]), 0.5)
    assert len(pieces) == 1
    np.testing.assert_allclose(pieces[0], [(0, 0.5), (4, 0.5), (4, -0.5), (0, -0.5)])
    assert widened_polyline(np.zeros((3, 2)), 0.5) == []


def union_of_each(polygons) -> np.ndarray:
    return np.logical_or.reduce([fill_polygons([p], GRID) for p in polygons] + [np.zeros(GRID.shape, bool)])


def test_many_polygons_at_once_touch_the_cells_of_each_alone():
    """Overlapping ones included, which one cv2.fillPoly of them all would leave empty where they meet."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        polygons = [rng.uniform(-30, 30, 2) + rng.uniform(-4, 4, (rng.integers(3, 9), 2)) for _ in range(40)]
        np.testing.assert_array_equal(fill_polygons(polygons, GRID), union_of_each(polygons))
        same_size = np.stack([p[:3] for p in polygons])
        np.testing.assert_array_equal(fill_polygons(same_size, GRID), union_of_each(same_size))


def test_crossing_and_bending_lanes_are_the_cells_of_their_pieces():
    rng = np.random.default_rng(1)
    lanes = [(LANE, np.cumsum(rng.normal(0, 3, (rng.integers(3, 8), 2)), axis=0) + rng.uniform(-40, 40, 2))
             for _ in range(30)]
    lanes += [(LANE, [(-60.0, y), (60.0, -y)]) for y in (-5.3, 0.1, 7.7)]  # beyond the grid at both ends
    for width in (0.4, 1.0, 3.0):
        mask = rasterize_elements(elements(*lanes), GRID, lane_width_m=width)["lane"]
        pieces = [piece for points in elements(*lanes).polylines for piece in widened_polyline(points, width / 2)]
        np.testing.assert_array_equal(mask, union_of_each(pieces))


# --- mapping IoU ------------------------------------------------------------------------------

def masks_of(*lines) -> dict[str, np.ndarray]:
    return rasterize_elements(elements(*lines), GRID)


def mapping_summary(frames) -> dict:
    acc = MappingAccumulator()
    for pred, gt in frames:
        acc.add_frame(masks_of(*pred), masks_of(*gt))
    return acc.summary()


def test_a_perfect_map_scores_one():
    scene = [lane_along_x(0.1), lane_along_x(5.1), CROSSWALK_OUTLINE]
    assert mapping_summary([(scene, scene)]) == {"iou_lane": 1.0, "iou_crosswalk": 1.0}


def test_a_lane_shifted_by_its_width_overlaps_in_one_row_of_five():
    summary = mapping_summary([([lane_along_x(1.1), CROSSWALK_OUTLINE], [lane_along_x(0.1), CROSSWALK_OUTLINE])])
    # rows 101..103 against 99..101, 41 columns each
    assert summary == {"iou_lane": pytest.approx(41 / (5 * 41)), "iou_crosswalk": 1.0}


def test_an_empty_map_scores_zero_and_nothing_anywhere_is_undefined():
    assert mapping_summary([([], [lane_along_x(0.1), CROSSWALK_OUTLINE])]) == {"iou_lane": 0.0, "iou_crosswalk": 0.0}
    assert mapping_summary([([], [])]) == {"iou_lane": None, "iou_crosswalk": None}
    assert MappingAccumulator().summary() == {"iou_lane": None, "iou_crosswalk": None}


def test_a_duplicated_lane_covers_the_same_cells():
    summary = mapping_summary([([lane_along_x(0.1), lane_along_x(0.1)], [lane_along_x(0.1)])])
    assert summary["iou_lane"] == 1.0 and summary["iou_crosswalk"] is None


def test_iou_sums_cells_over_the_sequence_rather_than_averaging_frames():
    summary = mapping_summary([([lane_along_x(1.1)], [lane_along_x(0.1)]),  # 41 / 205
                               ([lane_along_x(0.1)], [lane_along_x(0.1)])])  # 123 / 123
    assert summary["iou_lane"] == pytest.approx((41 + 123) / (205 + 123))  # 0.5; the mean of frames is 0.6


def test_masks_that_do_not_fit_are_refused():
    with pytest.raises(ValueError):
        SummedIou().add(np.zeros((200, 200), bool), np.zeros((100, 100), bool))
    with pytest.raises(ValueError):
        rasterize_elements(elements(lane_along_x(0.1)), GRID, lane_width_m=0.0)


# --- occupancy --------------------------------------------------------------------------------

# x in [3.1, 7.1] -> columns 106..114; y in [-0.9, 1.1] -> rows 98..102: 9 x 5 cells
NEAR_CAR = np.array([5.1, 0.1, 0.8, 4.0, 2.0, 1.6, 0.0])
FAR_CAR = np.array([20.1, 0.1, 0.8, 4.0, 2.0, 1.6, 0.0])  # outside 15 m, inside 25 m


def shifted(box: np.ndarray, dx: float) -> np.ndarray:
    out = box.copy()
    out[0] += dx
    return out


def occupancy_summary(frames, **kwargs) -> dict:
    acc = OccupancyAccumulator(**kwargs)
    for pred, gt_boxes in frames:
        acc.add_frame(pred, np.reshape(gt_boxes, (-1, 7)))
    return acc.summary()


def probability_of(boxes, value: float = 1.0) -> np.ndarray:
    return occupancy_of_boxes(np.reshape(boxes, (-1, 7)), GRID) * value


def test_ground_truth_occupancy_is_the_cells_the_footprints_touch():
    mask = occupancy_of_boxes(NEAR_CAR[None], GRID)
    assert cells(mask) == (list(range(98, 103)), list(range(106, 115))) and mask.sum() == 45
    assert (occupancy_of_boxes(np.stack([NEAR_CAR, NEAR_CAR]), GRID) == mask).all()  # instance-agnostic
    assert not occupancy_of_boxes(np.zeros((0, 7)), GRID).any()


def test_perfect_occupancy_scores_one_near_and_far():
    gt = np.stack([NEAR_CAR, FAR_CAR])
    assert occupancy_summary([(probability_of(gt), gt)]) == {"iou_near": 1.0, "iou_far": 1.0}


def test_the_occupancy_head_draws_by_the_same_rule():
    """The map ``models.occupancy`` predicts from exact boxes, yawed ones included, scores 1."""
    gt = np.array([[4.3, -2.7, 0.8, 4.2, 1.9, 1.6, 0.4], [-11.0, 6.2, 0.9, 0.6, 0.6, 1.7, -2.1],
                   [18.4, 9.9, 0.8, 4.5, 1.8, 1.5, 1.2]])
    summary = occupancy_summary([(footprint_map(gt, np.full(len(gt), 0.9), GRID), gt)])
    assert summary == {"iou_near": 1.0, "iou_far": 1.0}


def test_occupancy_shifted_by_two_metres():
    # columns 110..118 against 106..114: 5 of 13 columns shared, 5 rows each
    summary = occupancy_summary([(probability_of(shifted(NEAR_CAR, 2.0)), NEAR_CAR)])
    assert summary == {"iou_near": pytest.approx(5 / 13), "iou_far": pytest.approx(5 / 13)}


def test_empty_occupancy_scores_zero_and_nothing_anywhere_is_undefined():
    assert occupancy_summary([(np.zeros(GRID.shape), NEAR_CAR)]) == {"iou_near": 0.0, "iou_far": 0.0}
    assert occupancy_summary([(np.zeros(GRID.shape), np.zeros((0, 7)))]) == {"iou_near": None, "iou_far": None}


def test_near_and_far_are_squares_about_the_ego():
    # the near car is missed, the far one found: near sees only the miss, far both
    summary = occupancy_summary([(probability_of(FAR_CAR), np.stack([NEAR_CAR, FAR_CAR]))])
    assert summary == {"iou_near": 0.0, "iou_far": pytest.approx(45 / 90)}
    # a car beyond 25 m counts nowhere; a false alarm only where it lies
    summary = occupancy_summary([(probability_of(FAR_CAR), shifted(FAR_CAR, 10.0))])
    assert summary == {"iou_near": None, "iou_far": 0.0}


def test_a_duplicated_prediction_changes_nothing_and_the_threshold_decides():
    assert occupancy_summary([(probability_of(np.stack([NEAR_CAR, NEAR_CAR])), NEAR_CAR)])["iou_near"] == 1.0
    assert occupancy_summary([(probability_of(NEAR_CAR, 0.4), NEAR_CAR)])["iou_near"] == 0.0
    assert occupancy_summary([(probability_of(NEAR_CAR, 0.5), NEAR_CAR)])["iou_near"] == 1.0
    assert occupancy_summary([(probability_of(NEAR_CAR, 0.5), NEAR_CAR)], threshold=0.6)["iou_near"] == 0.0


def test_occupancy_sums_cells_over_the_sequence():
    summary = occupancy_summary([(probability_of(shifted(NEAR_CAR, 2.0)), NEAR_CAR),  # 25 / 65
                                 (probability_of(NEAR_CAR), NEAR_CAR)])  # 45 / 45
    assert summary["iou_near"] == pytest.approx(70 / 110)


def test_an_occupancy_map_off_the_grid_is_refused():
    with pytest.raises(ValueError):
        OccupancyAccumulator().add_frame(np.zeros((100, 100)), NEAR_CAR[None])

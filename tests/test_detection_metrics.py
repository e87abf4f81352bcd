"""BEV / 3D IoU, the 11-point AP and the detection suite on hand-made cases with known answers."""
from __future__ import annotations

import numpy as np
import pytest

from evaluation.detection import (CAR_RANGES_M, HEADING_MATCH_M, DetectionAccumulator, DetectionSuite,
                                  HeadingErrorAccumulator, bev_iou, iou_3d)
from scenarios.classes import CLASSES

CAR = np.array([10.0, -3.0, 0.8, 4.0, 2.0, 1.6, 0.4])  # 4 x 2 footprint, yawed
SQUARE = np.array([0.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0])


def moved(box: np.ndarray, along: float = 0.0, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0,
          dyaw: float = 0.0) -> np.ndarray:
    """``box`` shifted ``along`` its heading and by ``(dx, dy, dz)``, turned by ``dyaw``."""
    out = box.copy()
    out[:3] += [dx + along * np.cos(box[6]), dy + along * np.sin(box[6]), dz]
    out[6] += dyaw
    return out


def cars_in_a_row(n: int) -> np.ndarray:
    """``n`` cars 10 m apart, far enough that no detection of one overlaps another."""
    return np.stack([moved(CAR, dx=10.0 * k) for k in range(n)])


def accumulate(frames, **kwargs) -> DetectionAccumulator:
    """An accumulator fed ``(det_boxes, det_scores, gt_boxes)`` frames."""
    acc = DetectionAccumulator(**kwargs)
    for det_boxes, det_scores, gt_boxes in frames:
        acc.add_frame(det_boxes, det_scores, gt_boxes)
    return acc


# --- IoU ------------------------------------------------------------------------------------

def test_bev_iou_of_identical_and_of_disjoint_boxes():
    iou = bev_iou([CAR, SQUARE], [CAR, moved(CAR, dx=30.0)])
    assert iou.shape == (2, 2)
    np.testing.assert_allclose(iou, [[1.0, 0.0], [0.0, 0.0]], atol=1e-6)


@pytest.mark.parametrize("origin", [(0.0, 0.0), (2636.19, 1745.02)])  # the second: world coordinates
def test_a_box_shifted_half_its_length_along_its_heading_overlaps_by_a_third(origin):
    box = moved(CAR, dx=origin[0], dy=origin[1])
    # intersection 2 x 2 = 4, union 8 + 8 - 4 = 12
    assert bev_iou([box], [moved(box, along=2.0)])[0, 0] == pytest.approx(1 / 3, abs=1e-6)


@pytest.mark.parametrize("yaw", [0.0, 0.4, -2.3])
@pytest.mark.parametrize("along, across", [(0.5, 0.0), (1.0, 0.0), (3.0, 0.0), (1.0, 0.5), (-0.3, -1.2)])
def test_bev_iou_of_boxes_offset_in_their_own_frame(yaw, along, across):
    """Same size and yaw: the overlap is ``(l - |along|) (w - |across|)``; collinear edges included."""
    box = CAR.copy()
    box[6] = yaw
    other = moved(box, along=along, dx=-across * np.sin(yaw), dy=across * np.cos(yaw))
    inter = (4.0 - abs(along)) * (2.0 - abs(across))
    expected = inter / (16.0 - inter)
    np.testing.assert_allclose(bev_iou([box, other], [other, box]), [[expected, 1.0], [1.0, expected]], atol=1e-9)



def test_the_iou_of_many_pairs_is_that_of_each_pair_alone():
    """All pairs are clipped at once, their polygons of different vertex counts side by side."""
    rng = np.random.default_rng(0)
    a = np.column_stack([rng.uniform(-3, 3, (12, 2)), rng.uniform(0, 1, 12), rng.uniform(0.5, 5, (12, 2)),
                         rng.uniform(1, 2, 12), rng.uniform(-4, 4, 12)])
    b = np.concatenate([a[:4] + [0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], a[4:8] + [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3],
                        np.stack([moved(box, along=1.0) for box in a[8:]])])
    for iou in (bev_iou, iou_3d):
        alone = np.array([[iou(x[None], y[None])[0, 0] for y in b] for x in a])
        assert (alone > 0).sum() > 20
        np.testing.assert_allclose(iou(a, b), alone, rtol=1e-12, atol=1e-15)

def test_bev_iou_under_rotation_about_the_centre():
    assert bev_iou([SQUARE], [moved(SQUARE, dyaw=np.pi / 2)])[0, 0] == pytest.approx(1.0, abs=1e-6)
    # a 4 x 2 box and the same box crossed over it: intersection 2 x 2, union 12
    assert bev_iou([CAR], [moved(CAR, dyaw=np.pi / 2)])[0, 0] == pytest.approx(1 / 3, abs=1e-6)
    # a square turned 45 degrees: a regular octagon of area 8 (sqrt 2 - 1), IoU 1 / sqrt 2
    assert bev_iou([SQUARE], [moved(SQUARE, dyaw=np.pi / 4)])[0, 0] == pytest.approx(1 / np.sqrt(2), abs=1e-9)


def test_bev_iou_of_a_box_inside_another_is_their_area_ratio():
    inner = SQUARE.copy()
    inner[3:5] = 1.0
    inner[6] = 0.3
    assert bev_iou([SQUARE], [inner])[0, 0] == pytest.approx(1 / 4, abs=1e-6)


def test_iou_of_no_boxes_keeps_the_other_dimension():
    assert bev_iou(np.zeros((0, 7)), [CAR, SQUARE]).shape == (0, 2)
    assert iou_3d([CAR], np.zeros((0, 7))).shape == (1, 0)


def test_iou_3d_with_the_same_footprint_and_half_the_height_overlapping():
    # overlap 8 * 0.8, union 2 * 8 * 1.6 - 8 * 0.8 -> 1/3; the footprint alone still matches fully
    assert iou_3d([CAR], [moved(CAR, dz=0.8)])[0, 0] == pytest.approx(1 / 3, abs=1e-6)
    assert bev_iou([CAR], [moved(CAR, dz=0.8)])[0, 0] == pytest.approx(1.0, abs=1e-6)
    assert iou_3d([CAR], [moved(CAR, dz=2.0)])[0, 0] == 0.0


# --- matching and AP ------------------------------------------------------------------------

def test_perfect_detections_give_ap_and_recall_one():
    gt = cars_in_a_row(3)
    acc = accumulate([(gt, [0.9, 0.8, 0.7], gt), (gt[:1], [0.5], gt[:1])])
    assert (acc.num_gt, acc.num_det) == (4, 4)
    assert acc.ap() == pytest.approx(1.0) and acc.recall() == pytest.approx(1.0)


def test_no_detections_give_ap_and_recall_zero():
    acc = accumulate([(np.zeros((0, 7)), [], cars_in_a_row(2))])
    assert (acc.num_gt, acc.num_det) == (2, 0)
    assert acc.ap() == 0.0 and acc.recall() == 0.0


def test_detections_shifted_below_the_threshold_are_all_false_positives():
    gt = cars_in_a_row(2)
    shifted = np.stack([moved(box, along=2.5) for box in gt])  # IoU 1.5 / 6.5 < 0.5
    acc = accumulate([(shifted, [0.9, 0.8], gt)])
    assert acc.ap() == 0.0 and acc.recall() == 0.0


def test_a_duplicate_ranked_between_two_hits_costs_precision_not_recall():
    gt = cars_in_a_row(2)
    acc = accumulate([(np.stack([gt[0], moved(gt[0], along=0.2), gt[1]]), [0.9, 0.8, 0.7], gt)])
    curve = acc.precision_recall()
    np.testing.assert_allclose(curve.precision, [1.0, 0.5, 2 / 3])
    np.testing.assert_allclose(curve.recall, [0.5, 0.5, 1.0])
    assert acc.recall() == 1.0
    # r = 0 .. 0.5 see precision 1, r = 0.6 .. 1.0 see 2/3
    assert acc.ap() == pytest.approx((6 * 1.0 + 5 * (2 / 3)) / 11)


def test_finding_half_the_objects_gives_six_recall_points():
    gt = cars_in_a_row(4)
    acc = accumulate([(gt[:2], [0.9, 0.4], gt)])
    assert acc.recall() == 0.5
    assert acc.ap() == pytest.approx(6 / 11)


def test_a_recall_exactly_on_a_recall_point_reaches_it():
    gt = cars_in_a_row(10)
    acc = accumulate([(gt[:3], [0.9, 0.8, 0.7], gt)])  # recall 3/10 reaches r = 0, 0.1, 0.2, 0.3
    assert acc.ap() == pytest.approx(4 / 11)


def test_detections_are_ranked_across_frames_not_within_each():
    gt = cars_in_a_row(1)
    miss = moved(gt[0], dx=30.0)
    acc = accumulate([(miss[None], [0.9], gt), (gt, [0.8], gt)])
    # ranked: FP (0.9) then TP (0.8): precision [0, 0.5], recall [0, 0.5]
    np.testing.assert_allclose(acc.precision_recall().precision, [0.0, 0.5])
    assert acc.ap() == pytest.approx(0.5 * 6 / 11)


def test_each_ground_truth_box_is_taken_once_by_the_higher_score():
    gt = cars_in_a_row(1)
    near, exact = moved(gt[0], along=0.5), gt[0]
    acc = accumulate([(np.stack([exact, near]), [0.6, 0.9], gt)])  # the nearer one is outranked
    np.testing.assert_allclose(acc.precision_recall().precision, [1.0, 0.5])


def test_a_detection_takes_the_ground_truth_box_it_overlaps_most():
    gt = np.stack([CAR, moved(CAR, along=1.0)])
    first = moved(CAR, along=0.9)  # IoU 3.1 / 4.9 with gt[0], 3.9 / 4.1 with gt[1]
    second = moved(CAR, along=-1.0)  # IoU 3 / 5 with gt[0], 1 / 3 with gt[1]
    acc = accumulate([(np.stack([first, second]), [0.9, 0.8], gt)])
    assert acc.recall() == 1.0  # had the first taken gt[0], the second would have found nothing



def test_a_detection_outranked_for_its_best_box_takes_the_next_one():
    gt = np.stack([CAR, moved(CAR, along=1.5)])
    second = moved(CAR, along=0.7)  # IoU 6.6 / 9.4 with gt[0], 6.4 / 9.6 with gt[1]
    acc = accumulate([(np.stack([CAR, second]), [0.9, 0.8], gt)])
    assert acc.recall() == 1.0
    acc = accumulate([(np.stack([CAR, moved(CAR, along=-0.7)]), [0.9, 0.8], gt)])  # no other box to take
    np.testing.assert_allclose(acc.precision_recall().precision, [1.0, 0.5])

def test_the_3d_iou_rejects_a_detection_at_the_wrong_height():
    gt = cars_in_a_row(1)
    frames = [(moved(gt[0], dz=0.8)[None], [0.9], gt)]
    assert accumulate(frames, iou="bev").ap() == pytest.approx(1.0)
    assert accumulate(frames, iou="3d").ap() == 0.0


def test_without_ground_truth_ap_and_recall_are_undefined():
    acc = accumulate([(cars_in_a_row(2), [0.9, 0.8], np.zeros((0, 7)))])
    assert (acc.num_gt, acc.num_det) == (0, 2)
    assert acc.ap() is None and acc.recall() is None and acc.precision_recall() is None
    assert DetectionAccumulator().ap() is None


def test_inputs_that_do_not_fit_are_refused():
    with pytest.raises(ValueError):
        DetectionAccumulator(iou="2d")
    with pytest.raises(ValueError):
        DetectionAccumulator().add_frame(cars_in_a_row(2), [0.9], cars_in_a_row(2))


# --- the suite ------------------------------------------------------------------------------

CAR_I, PEDESTRIAN_I = CLASSES.index("car"), CLASSES.index("pedestrian")
PEDESTRIAN = np.array([5.0, 5.0, 0.9, 0.6, 0.6, 1.7, 0.0])


def car_at(x: float, y: float = 0.0) -> np.ndarray:
    """A 4 x 2 car at ``(x, y)`` heading along +x."""
    return np.array([x, y, CAR[2], *CAR[3:6], 0.0])


def suite_of(frames) -> dict:
    """The summary of a suite fed ``(det_boxes, det_scores, det_classes, gt_boxes, gt_classes)`` frames."""
    suite = DetectionSuite()
    for frame in frames:
        suite.add_frame(*frame)
    return suite.summary()


# cars at 10, 40 and 70 m, one per range bin, and a pedestrian
SCENE_GT = np.stack([car_at(10.0), car_at(40.0), car_at(0.0, 70.0), PEDESTRIAN])
SCENE_CLASSES = np.array([CAR_I, CAR_I, CAR_I, PEDESTRIAN_I])
SCORES = np.array([0.9, 0.8, 0.7, 0.6])


def test_the_suite_reports_every_figure_of_a_perfect_detector():
    summary = suite_of([(SCENE_GT, SCORES, SCENE_CLASSES, SCENE_GT, SCENE_CLASSES)] * 2)
    assert set(summary) == {"car_ap", "car_ap_3d", "car_recall", "car_gt", "ap_by_class", "car_ap_by_range"}
    assert (summary["car_ap"], summary["car_ap_3d"], summary["car_recall"], summary["car_gt"]) == (1.0, 1.0, 1.0, 6)
    # classes without ground truth are undefined, not 0 or 1
    assert summary["ap_by_class"] == {"car": 1.0, "bicycle": None, "pedestrian": 1.0, "traffic_cone": None}
    assert summary["car_ap_by_range"] == {name: 1.0 for name in CAR_RANGES_M}


def test_the_suite_with_detections_shifted_off_their_objects():
    shifted = np.stack([moved(b, along=2.5) for b in SCENE_GT[:3]])  # IoU 1.5 / 6.5
    summary = suite_of([(shifted, SCORES[:3], SCENE_CLASSES[:3], SCENE_GT, SCENE_CLASSES)])
    assert (summary["car_ap"], summary["car_ap_3d"], summary["car_recall"]) == (0.0, 0.0, 0.0)
    assert summary["ap_by_class"]["pedestrian"] == 0.0
    raised = np.stack([moved(b, dz=0.8) for b in SCENE_GT[:3]])  # the footprint fits, the height does not
    summary = suite_of([(raised, SCORES[:3], SCENE_CLASSES[:3], SCENE_GT[:3], SCENE_CLASSES[:3])])
    assert (summary["car_ap"], summary["car_ap_3d"]) == (1.0, 0.0)


def test_the_suite_without_detections():
    summary = suite_of([(np.zeros((0, 7)), [], [], SCENE_GT, SCENE_CLASSES)])
    assert (summary["car_ap"], summary["car_ap_3d"], summary["car_recall"], summary["car_gt"]) == (0.0, 0.0, 0.0, 3)
    assert summary["ap_by_class"] == {"car": 0.0, "bicycle": None, "pedestrian": 0.0, "traffic_cone": None}
    assert summary["car_ap_by_range"] == {name: 0.0 for name in CAR_RANGES_M}


def test_the_suite_without_ground_truth():
    summary = suite_of([(SCENE_GT, SCORES, SCENE_CLASSES, np.zeros((0, 7)), [])])
    assert (summary["car_ap"], summary["car_ap_3d"], summary["car_recall"], summary["car_gt"]) == (None, None, None, 0)
    assert set(summary["ap_by_class"].values()) == {None} and set(summary["car_ap_by_range"].values()) == {None}


def test_a_duplicate_outranking_a_hit_costs_the_suite_precision():
    cars = SCENE_GT[:3]
    dets = np.stack([cars[0], moved(cars[0], along=0.2), cars[1], cars[2]])
    summary = suite_of([(dets, [0.9, 0.85, 0.8, 0.7], [CAR_I] * 4, cars, [CAR_I] * 3)])
    # precision [1, 1/2, 2/3, 3/4] at recall [1/3, 1/3, 2/3, 1]: r <= 0.3 see 1, the rest 3/4
    assert summary["car_ap"] == pytest.approx((4 + 7 * 0.75) / 11)
    assert summary["car_recall"] == 1.0
    # in 0-30 the duplicate comes after the only hit there, which costs nothing
    assert summary["car_ap_by_range"] == {"0-30": 1.0, "30-50": 1.0, "50-100": 1.0}


def test_a_detection_of_the_wrong_class_finds_nothing():
    summary = suite_of([(SCENE_GT[:1], [0.9], [PEDESTRIAN_I], SCENE_GT[:1], [CAR_I])])
    assert (summary["car_ap"], summary["car_recall"]) == (0.0, 0.0)
    assert summary["ap_by_class"]["pedestrian"] is None  # a false positive where there is nothing to find


def test_ranges_filter_ground_truth_and_detections_each_by_their_own_centre():
    gt = np.stack([car_at(29.5), car_at(40.0), car_at(60.0)])
    # the first detection is 1 m ahead of its object (IoU 3 / 5) but across the 30 m edge
    dets = np.stack([car_at(30.5), car_at(40.0), car_at(60.0)])
    summary = suite_of([(dets, [0.9, 0.8, 0.7], [CAR_I] * 3, gt, [CAR_I] * 3)])
    assert summary["car_ap"] == 1.0
    # 0-30: its object is missed; 30-50: the detection at 30.5 m is a false positive ranked first
    # (precision 0 then 1/2, recall 0 then 1: every recall point sees 1/2)
    assert summary["car_ap_by_range"] == {"0-30": 0.0, "30-50": 0.5, "50-100": 1.0}


def test_the_suite_refuses_inputs_that_do_not_fit():
    with pytest.raises(ValueError):
        DetectionSuite(classes=("pedestrian",))
    with pytest.raises(ValueError):  # class index out of range
        DetectionSuite().add_frame(SCENE_GT[:1], [0.9], [len(CLASSES)], SCENE_GT[:1], [CAR_I])
    with pytest.raises(ValueError):  # one class for two boxes
        DetectionSuite().add_frame(SCENE_GT[:2], [0.9, 0.8], [CAR_I], SCENE_GT[:1], [CAR_I])
    with pytest.raises(ValueError):  # classes as names, not indices
        DetectionSuite().add_frame(SCENE_GT[:1], [0.9], ["car"], SCENE_GT[:1], [CAR_I])


def test_heading_error_counts_the_full_circle_over_matched_pairs_only():
    gt = np.array([[0, 0, 0, 4, 2, 1.5, 0.1], [10, 0, 0, 4, 2, 1.5, -3.0], [30, 0, 0, 4, 2, 1.5, 0.0]])
    det = np.array([[0.5, 0, 0, 4, 2, 1.5, 0.1 + np.pi],             # turned round: 180 degrees
                    [10, 0.3, 0, 4, 2, 1.5, 3.0],                    # across the wrap: 2 pi - 6 rad
                    [30 + HEADING_MATCH_M + 0.1, 0, 0, 4, 2, 1.5, 1.0]])  # too far to be matched
    errors = HeadingErrorAccumulator()
    errors.add_frame(det, gt)
    errors.add_frame(np.zeros((0, 7)), gt)
    summary = errors.summary()
    assert summary["matched"] == 2
    assert summary["mean_deg"] == pytest.approx((180.0 + np.degrees(2 * np.pi - 6.0)) / 2)
    assert HeadingErrorAccumulator().summary() == {"matched": 0, "mean_deg": None, "median_deg": None}


def test_a_run_s_output_equal_to_the_vehicle_s_own_labels_scores_1_against_them_and_less_against_the_cooperative():
    """The own-labels control (``car_ap_own_labels``): the vehicle's own labels as its output are
    all of its own view, and miss the cars only the unit's sensor has returns on."""
    from types import SimpleNamespace

    from evaluation.run_metrics import RunMetrics
    from models.detections import Detections
    from models.mapping import MapElements
    from scenarios.geometry import VEHICLE_GRID
    from scenarios.resolve import resolve_scene

    resolved = resolve_scene("right-turn@6s", pointclouds=False)   # in its grid, 4-5 of the 5-6 cars the vehicle sees
    metrics = RunMetrics(resolved.open(), resolved.sequence)
    for k in range(0, 48, 3):
        truth = metrics.truth.at(k)
        n = len(truth.own_boxes)
        own = Detections(truth.own_boxes, np.zeros((n, 2)), np.ones(n), truth.own_classes, np.arange(n))
        metrics.add(k, 0, SimpleNamespace(detections=own, from_infra=np.zeros(n, bool),
                                          occupancy=np.zeros(VEHICLE_GRID.shape, np.float32),
                                          lanes=MapElements(np.zeros((0, 20, 2), np.float32), np.zeros(0, np.uint8)),
                                          plan=np.zeros((10, 2))))
    detection = metrics.summary()["detection"]
    assert detection["car_ap_own_labels"] == pytest.approx(1.0)
    assert detection["car_ap"] < 0.95

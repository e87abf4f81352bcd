"""Detection metrics: rotated-box IoU, the 11-point interpolated AP of one class, and the suite a
run reports (car first, per class beside it, car by range).

Boxes are ``(x, y, z, l, w, h, yaw)`` as in :mod:`scenarios.geometry`. AP follows the UniV2X
appendix: ``AP = 1/11 * sum_{r in {0, 0.1, ..., 1}} max_{r' >= r} precision(r')``, taken over the
detections of all frames ranked by score, a term being 0 where no recall reaches ``r``.

AP by range is as DAIR-V2X reports it: ground truth and detections are both kept only where the
BEV distance of the box centre from the sensor origin lies in ``[lo, hi)``, so a detection just
across a bin edge from its object is a false positive in one bin and a miss in the other.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import linear_sum_assignment

from scenarios.classes import CLASSES
from scenarios.geometry import box_corners_bev, wrap_angle

IouKind = Literal["bev", "3d"]

# ``i / 10`` rounds to the same double as a recall ``k / n`` equal to it; ``np.linspace(0, 1, 11)``
# gives 0.30000000000000004, which a recall of exactly 0.3 would fail to reach.
RECALL_POINTS = np.arange(11) / 10.0


def _as_boxes(boxes: ArrayLike) -> np.ndarray:
    return np.asarray(boxes, dtype=np.float64).reshape(-1, 7)


def _following(rows: np.ndarray) -> np.ndarray:
    """Each row's entries shifted back by one, the first last: every vertex's successor."""
    return np.concatenate([rows[:, 1:], rows[:, :1]], axis=1)


def _intersection_areas(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Areas ``(P,)`` of the parts of convex polygons ``subject`` ``(P, K, 2)`` inside the
    counter-clockwise convex polygons ``clip`` ``(P, L, 2)``, pair by pair.

    Sutherland-Hodgman on all pairs at once, a polygon a row of vertices padded with copies of its
    last one: edges between copies have no length, so they cross nothing and add no area. New
    vertices lie on subject edges, so edges collinear with a clip edge stay exact instead of being
    cut by a near-parallel crossing.
    """
    pairs = np.arange(len(subject))
    polygon = subject
    for start, end in zip(np.moveaxis(clip, 1, 0), np.moveaxis(_following(clip), 1, 0)):
        edge = (end - start)[:, None, :]
        # > 0 left of the edge, which is inside for a counter-clockwise clip polygon
        side = (edge[..., 0] * (polygon[..., 1] - start[:, None, 1])
                - edge[..., 1] * (polygon[..., 0] - start[:, None, 0]))
        side_next = _following(side)
        with np.errstate(divide="ignore", invalid="ignore"):  # on edges that do not cross, left unused
            crossed = polygon + (_following(polygon) - polygon) * (side / (side - side_next))[..., None]
        # each vertex gives itself where inside, then its edge's crossing where the edge crosses
        emitted = np.stack([side >= 0, side * side_next < 0], axis=2).reshape(len(subject), -1)
        points = np.stack([polygon, crossed], axis=2).reshape(len(subject), -1, 2)
        count = emitted.sum(axis=1)
        taken = np.argsort(~emitted, axis=1, kind="stable")[:, :max(int(count.max()), 1)]  # in order
        last = taken[pairs, np.maximum(count - 1, 0)]
        taken = np.where(np.arange(taken.shape[1]) < count[:, None], taken, last[:, None])
        # clipped away entirely: a point, which stays without area
        polygon = np.where((count > 0)[:, None, None], points[pairs[:, None], taken], 0.0)
    following = _following(polygon)
    return 0.5 * np.abs((polygon[..., 0] * following[..., 1] - polygon[..., 1] * following[..., 0]).sum(axis=1))


def _bev_intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Footprint intersection areas ``(N, M)`` in square metres.

    Not ``cv2.intersectConvexConvex`` nor ``cv2.rotatedRectangleIntersection``: in OpenCV 5.1 both
    return wrong areas for yawed boxes sharing an edge line, e.g. a 4 x 2 box at yaw 0.4 and its
    copy 1 m ahead overlap 6 m^2, and they give 1.89 (or 0 with the arguments swapped) and 6;
    at 0.5 m ahead, 0.18 and 5 for 7.
    """
    inter = np.zeros((len(a), len(b)))
    if len(a) == 0 or len(b) == 0:
        return inter
    half_diag_a = np.hypot(a[:, 3], a[:, 4]) / 2.0
    half_diag_b = np.hypot(b[:, 3], b[:, 4]) / 2.0
    centre_dist = np.linalg.norm(a[:, None, :2] - b[None, :, :2], axis=-1)
    # Footprints whose circumscribed circles are apart cannot meet.
    i, j = np.nonzero(centre_dist < half_diag_a[:, None] + half_diag_b[None, :])
    if len(i):
        inter[i, j] = _intersection_areas(box_corners_bev(a)[i], box_corners_bev(b)[j])
    return inter


def _overlap_ratio(inter: np.ndarray, size_a: np.ndarray, size_b: np.ndarray) -> np.ndarray:
    """``inter / union``, 0 where the union is empty (degenerate boxes)."""
    union = size_a[:, None] + size_b[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def _bev_iou(inter: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return _overlap_ratio(inter, a[:, 3] * a[:, 4], b[:, 3] * b[:, 4])


def _iou_3d(inter: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    top = np.minimum((a[:, 2] + a[:, 5] / 2.0)[:, None], (b[:, 2] + b[:, 5] / 2.0)[None, :])
    bottom = np.maximum((a[:, 2] - a[:, 5] / 2.0)[:, None], (b[:, 2] - b[:, 5] / 2.0)[None, :])
    return _overlap_ratio(inter * np.clip(top - bottom, 0.0, None),
                          a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5])


# Each IoU from the footprint intersections of (N, 7) and (M, 7) boxes, so that one intersection serves both.
IOU_OF_INTERSECTION: dict[str, Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]] = {
    "bev": _bev_iou, "3d": _iou_3d}


def bev_iou(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """IoU ``(N, M)`` of the rotated footprints of ``(N, 7)`` and ``(M, 7)`` boxes."""
    a, b = _as_boxes(a), _as_boxes(b)
    return _bev_iou(_bev_intersection(a, b), a, b)


def iou_3d(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """IoU ``(N, M)`` of upright boxes: footprint intersection times vertical overlap over volumes."""
    a, b = _as_boxes(a), _as_boxes(b)
    return _iou_3d(_bev_intersection(a, b), a, b)


@dataclass(frozen=True)
class PrecisionRecallCurve:
    """Precision and recall after each detection, detections ranked by descending score."""

    scores: np.ndarray
    precision: np.ndarray
    recall: np.ndarray


@dataclass
class DetectionAccumulator:
    """Matches and counts the detections of one class over frames.

    With no ground truth at all, recall and AP are undefined and reported as ``None``, not as 0
    or 1: averaging such a class in would reward or punish a detector for objects that were not
    there. With ground truth but no detections both are 0.0.
    """

    iou_threshold: float = 0.5
    iou: IouKind = "bev"
    num_gt: int = field(default=0, init=False)
    _scores: list[np.ndarray] = field(default_factory=list, init=False, repr=False)
    _is_tp: list[np.ndarray] = field(default_factory=list, init=False, repr=False)

    def __post_init__(self):
        if self.iou not in IOU_OF_INTERSECTION:
            raise ValueError(f"iou must be one of {sorted(IOU_OF_INTERSECTION)}, not {self.iou!r}")

    @property
    def num_det(self) -> int:
        return sum(len(s) for s in self._scores)

    def add_frame(self, det_boxes: ArrayLike, det_scores: ArrayLike, gt_boxes: ArrayLike) -> None:
        """Match one frame: by descending score, each detection takes the unmatched ground truth
        box of highest IoU if that IoU reaches the threshold; the others are false positives."""
        det_boxes, gt_boxes = _as_boxes(det_boxes), _as_boxes(gt_boxes)
        det_scores = np.asarray(det_scores, dtype=np.float64).reshape(-1)
        if len(det_scores) != len(det_boxes):
            raise ValueError(f"{len(det_boxes)} detection boxes but {len(det_scores)} scores")
        inter = _bev_intersection(det_boxes, gt_boxes)
        self.add_frame_ious(det_scores, IOU_OF_INTERSECTION[self.iou](inter, det_boxes, gt_boxes))

    def add_frame_ious(self, det_scores: np.ndarray, ious: np.ndarray) -> None:
        """:meth:`add_frame` given the frame's IoU ``(detections, ground truth)`` of this accumulator's kind."""
        is_tp = np.zeros(len(det_scores), dtype=bool)
        if ious.size:
            best = ious.argmax(axis=1)
            reaches = ious[np.arange(len(best)), best] >= self.iou_threshold
            if (np.bincount(best[reaches], minlength=1) <= 1).all():
                # no two detections want the same ground truth box: each takes its best
                is_tp = reaches
            else:
                gt_taken = np.zeros(ious.shape[1], dtype=bool)
                order = np.argsort(-det_scores, kind="stable")
                for d in order[reaches[order]]:  # the others are false positives whatever is taken
                    candidates = np.where(gt_taken, -np.inf, ious[d])
                    pick = int(np.argmax(candidates))
                    if candidates[pick] >= self.iou_threshold:
                        gt_taken[pick] = is_tp[d] = True
        self._scores.append(det_scores)
        self._is_tp.append(is_tp)
        self.num_gt += ious.shape[1]

    def precision_recall(self) -> PrecisionRecallCurve | None:
        """The curve over all frames; ``None`` without ground truth, where recall is undefined."""
        if self.num_gt == 0:
            return None
        # Seeded with empty arrays so that no frames at all still concatenate.
        scores = np.concatenate([np.zeros(0), *self._scores])
        is_tp = np.concatenate([np.zeros(0, dtype=bool), *self._is_tp])
        # Stable, so ties keep the order in which frames and detections were added.
        order = np.argsort(-scores, kind="stable")
        tp = np.cumsum(is_tp[order])
        return PrecisionRecallCurve(scores=scores[order], precision=tp / np.arange(1, len(order) + 1),
                                    recall=tp / self.num_gt)

    def recall(self) -> float | None:
        """True positives over ground truth boxes, every detection counted; ``None`` without ground truth."""
        if self.num_gt == 0:
            return None
        return sum(int(t.sum()) for t in self._is_tp) / self.num_gt

    def ap(self) -> float | None:
        """11-point interpolated average precision; ``None`` without ground truth."""
        curve = self.precision_recall()
        if curve is None:
            return None
        # Best precision at this recall or beyond, then looked up at the first recall >= r.
        best_precision_beyond = np.maximum.accumulate(curve.precision[::-1])[::-1]
        first_reaching = np.searchsorted(curve.recall, RECALL_POINTS, side="left")
        reached = first_reaching < len(curve.recall)
        return float(best_precision_beyond[first_reaching[reached]].sum() / len(RECALL_POINTS))


HEADING_MATCH_M = 2.0


@dataclass
class HeadingErrorAccumulator:
    """The heading error of detections matched to ground truth: Hungarian on BEV centre distance,
    pairs within HEADING_MATCH_M; the error over the full circle, so a box turned round by 180
    degrees counts as 180, not 0 (what a missing rotation into another frame does)."""

    _errors: list[np.ndarray] = field(default_factory=list, init=False, repr=False)

    def add_frame(self, det_boxes: ArrayLike, gt_boxes: ArrayLike) -> None:
        det_boxes, gt_boxes = _as_boxes(det_boxes), _as_boxes(gt_boxes)
        if len(det_boxes) == 0 or len(gt_boxes) == 0:
            return
        cost = np.linalg.norm(det_boxes[:, None, :2] - gt_boxes[None, :, :2], axis=2)
        rows, cols = linear_sum_assignment(cost)
        close = cost[rows, cols] <= HEADING_MATCH_M
        turn = np.abs(wrap_angle(det_boxes[rows[close], 6] - gt_boxes[cols[close], 6]))
        self._errors.append(np.degrees(turn))

    def summary(self) -> dict:
        errors = np.concatenate([np.zeros(0), *self._errors])
        if len(errors) == 0:
            return {"matched": 0, "mean_deg": None, "median_deg": None}
        return {"matched": len(errors), "mean_deg": float(errors.mean()), "median_deg": float(np.median(errors))}


# Bins of the BEV distance of a box centre from the sensor, metres, as ``[lo, hi)``.
CAR_RANGES_M: dict[str, tuple[float, float]] = {"0-30": (0.0, 30.0), "30-50": (30.0, 50.0), "50-100": (50.0, 100.0)}


def _as_class_indices(classes: ArrayLike, count: int, num_classes: int, what: str) -> np.ndarray:
    indices = np.asarray(classes).reshape(-1)
    if len(indices) != count:
        raise ValueError(f"{count} {what} boxes but {len(indices)} classes")
    if not np.issubdtype(indices.dtype, np.integer) and count:
        raise ValueError(f"{what} classes must be integer indices, not {indices.dtype}")
    if count and (indices.min() < 0 or indices.max() >= num_classes):
        raise ValueError(f"{what} class indices must lie in [0, {num_classes}), got {sorted(set(indices.tolist()))}")
    return indices.astype(np.int64)


@dataclass
class DetectionSuite:
    """Every detection figure of a run, over frames of boxes labelled with indices into ``classes``.

    ``car_ap`` and ``ap_by_class`` match on BEV IoU, ``car_ap_3d`` on 3D IoU, both at
    ``iou_threshold``; ``car_ap_by_range`` uses the BEV IoU within each bin of
    :data:`CAR_RANGES_M`. A figure without ground truth is ``None`` (see
    :class:`DetectionAccumulator`).
    """

    classes: tuple[str, ...] = CLASSES
    iou_threshold: float = 0.5
    _bev: dict[str, DetectionAccumulator] = field(init=False, repr=False)
    _car_3d: DetectionAccumulator = field(init=False, repr=False)
    _car_by_range: dict[str, DetectionAccumulator] = field(init=False, repr=False)

    def __post_init__(self):
        self.classes = tuple(self.classes)
        if "car" not in self.classes:
            raise ValueError(f"the suite reports car first; classes {self.classes} have none")
        self._bev = {name: DetectionAccumulator(self.iou_threshold, "bev") for name in self.classes}
        self._car_3d = DetectionAccumulator(self.iou_threshold, "3d")
        self._car_by_range = {name: DetectionAccumulator(self.iou_threshold, "bev") for name in CAR_RANGES_M}

    def add_frame(self, det_boxes: ArrayLike, det_scores: ArrayLike, det_classes: ArrayLike,
                  gt_boxes: ArrayLike, gt_classes: ArrayLike) -> None:
        det_boxes, gt_boxes = _as_boxes(det_boxes), _as_boxes(gt_boxes)
        det_scores = np.asarray(det_scores, dtype=np.float64).reshape(-1)
        det_classes = _as_class_indices(det_classes, len(det_boxes), len(self.classes), "detection")
        gt_classes = _as_class_indices(gt_classes, len(gt_boxes), len(self.classes), "ground truth")
        if len(det_scores) != len(det_boxes):
            raise ValueError(f"{len(det_boxes)} detection boxes but {len(det_scores)} scores")
        # one footprint intersection of every pair, sliced for each figure
        inter = _bev_intersection(det_boxes, gt_boxes)
        bev = _bev_iou(inter, det_boxes, gt_boxes)
        for index, name in enumerate(self.classes):
            det, gt = det_classes == index, gt_classes == index
            self._bev[name].add_frame_ious(det_scores[det], bev[np.ix_(det, gt)])
        car = self.classes.index("car")
        det_car, gt_car = det_classes == car, gt_classes == car
        score_car = det_scores[det_car]
        self._car_3d.add_frame_ious(score_car, _iou_3d(inter, det_boxes, gt_boxes)[np.ix_(det_car, gt_car)])
        bev_car = bev[np.ix_(det_car, gt_car)]
        det_range = np.hypot(det_boxes[det_car, 0], det_boxes[det_car, 1])
        gt_range = np.hypot(gt_boxes[gt_car, 0], gt_boxes[gt_car, 1])
        for name, (lo, hi) in CAR_RANGES_M.items():
            det_in, gt_in = (det_range >= lo) & (det_range < hi), (gt_range >= lo) & (gt_range < hi)
            self._car_by_range[name].add_frame_ious(score_car[det_in], bev_car[np.ix_(det_in, gt_in)])

    def summary(self) -> dict:
        car = self._bev["car"]
        return {
            "car_ap": car.ap(),
            "car_ap_3d": self._car_3d.ap(),
            "car_recall": car.recall(),
            "car_gt": car.num_gt,
            "ap_by_class": {name: acc.ap() for name, acc in self._bev.items()},
            "car_ap_by_range": {name: acc.ap() for name, acc in self._car_by_range.items()},
        }

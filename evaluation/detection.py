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


def _clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: the part of convex polygon ``subject`` (K, 2) inside the
    counter-clockwise convex polygon ``clip``. New vertices lie on subject edges, so edges
    collinear with a clip edge stay exact instead of being cut by a near-parallel crossing."""
    polygon = subject
    for start, end in zip(clip, np.roll(clip, -1, axis=0)):
        if len(polygon) == 0:
            break
        edge = end - start
        # > 0 left of the edge, which is inside for a counter-clockwise clip polygon
        side = edge[0] * (polygon[:, 1] - start[1]) - edge[1] * (polygon[:, 0] - start[0])
        kept = []
        for v, s, w, t in zip(polygon, side, np.roll(polygon, -1, axis=0), np.roll(side, -1)):
            if s >= 0:
                kept.append(v)
            if s * t < 0:
                kept.append(v + (w - v) * (s / (s - t)))
        polygon = np.array(kept).reshape(-1, 2)
    return polygon


def _polygon_area(polygon: np.ndarray) -> float:
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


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
    corners_a, corners_b = box_corners_bev(a), box_corners_bev(b)
    half_diag_a = np.hypot(a[:, 3], a[:, 4]) / 2.0
    half_diag_b = np.hypot(b[:, 3], b[:, 4]) / 2.0
    centre_dist = np.linalg.norm(a[:, None, :2] - b[None, :, :2], axis=-1)
    # Footprints whose circumscribed circles are apart cannot meet.
    for i, j in zip(*np.nonzero(centre_dist < half_diag_a[:, None] + half_diag_b[None, :])):
        inter[i, j] = _polygon_area(_clip_convex(corners_a[i], corners_b[j]))
    return inter


def _overlap_ratio(inter: np.ndarray, size_a: np.ndarray, size_b: np.ndarray) -> np.ndarray:
    """``inter / union``, 0 where the union is empty (degenerate boxes)."""
    union = size_a[:, None] + size_b[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def bev_iou(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """IoU ``(N, M)`` of the rotated footprints of ``(N, 7)`` and ``(M, 7)`` boxes."""
    a, b = _as_boxes(a), _as_boxes(b)
    return _overlap_ratio(_bev_intersection(a, b), a[:, 3] * a[:, 4], b[:, 3] * b[:, 4])


def iou_3d(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """IoU ``(N, M)`` of upright boxes: footprint intersection times vertical overlap over volumes."""
    a, b = _as_boxes(a), _as_boxes(b)
    top = np.minimum((a[:, 2] + a[:, 5] / 2.0)[:, None], (b[:, 2] + b[:, 5] / 2.0)[None, :])
    bottom = np.maximum((a[:, 2] - a[:, 5] / 2.0)[:, None], (b[:, 2] - b[:, 5] / 2.0)[None, :])
    inter = _bev_intersection(a, b) * np.clip(top - bottom, 0.0, None)
    return _overlap_ratio(inter, a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5])


IOU_FUNCTIONS: dict[str, Callable[[ArrayLike, ArrayLike], np.ndarray]] = {"bev": bev_iou, "3d": iou_3d}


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
        if self.iou not in IOU_FUNCTIONS:
            raise ValueError(f"iou must be one of {sorted(IOU_FUNCTIONS)}, not {self.iou!r}")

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
        ious = IOU_FUNCTIONS[self.iou](det_boxes, gt_boxes)
        gt_taken = np.zeros(len(gt_boxes), dtype=bool)
        is_tp = np.zeros(len(det_boxes), dtype=bool)
        if len(gt_boxes):
            for d in np.argsort(-det_scores, kind="stable"):
                candidates = np.where(gt_taken, -np.inf, ious[d])
                best = int(np.argmax(candidates))
                if candidates[best] >= self.iou_threshold:
                    gt_taken[best] = is_tp[d] = True
        self._scores.append(det_scores)
        self._is_tp.append(is_tp)
        self.num_gt += len(gt_boxes)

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
        for index, name in enumerate(self.classes):
            det, gt = det_classes == index, gt_classes == index
            self._bev[name].add_frame(det_boxes[det], det_scores[det], gt_boxes[gt])
        car = self.classes.index("car")
        det_car, gt_car = det_boxes[det_classes == car], gt_boxes[gt_classes == car]
        score_car = det_scores[det_classes == car]
        self._car_3d.add_frame(det_car, score_car, gt_car)
        det_range, gt_range = np.hypot(det_car[:, 0], det_car[:, 1]), np.hypot(gt_car[:, 0], gt_car[:, 1])
        for name, (lo, hi) in CAR_RANGES_M.items():
            det_in, gt_in = (det_range >= lo) & (det_range < hi), (gt_range >= lo) & (gt_range < hi)
            self._car_by_range[name].add_frame(det_car[det_in], score_car[det_in], gt_car[gt_in])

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

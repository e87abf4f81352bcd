"""Detection metrics for one class: rotated-box IoU and the 11-point interpolated AP.

Boxes are ``(x, y, z, l, w, h, yaw)`` as in :mod:`scenarios.geometry`. AP follows the UniV2X
appendix: ``AP = 1/11 * sum_{r in {0, 0.1, ..., 1}} max_{r' >= r} precision(r')``, taken over the
detections of all frames ranked by score, a term being 0 where no recall reaches ``r``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np
from numpy.typing import ArrayLike

from scenarios.geometry import box_corners_bev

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

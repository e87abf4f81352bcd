"""Multi-object tracking metrics of one class in the nuScenes convention (the one UniV2X reports).

Following the nuScenes tracking benchmark (nuscenes-devkit ``eval/tracking``, config
``tracking_nips_2019``):

- A ground-truth object and a track can be matched when their BEV centre distance is below
  :data:`MATCH_DISTANCE_M` (2 m). Each frame is matched as ``motmetrics`` (CLEAR MOT) does: an
  object keeps the track it had when that track is still in reach, the rest are assigned by
  the Hungarian method maximising first the number of pairs, then minimising their distances;
  an object paired with a track other than the last one it had is an identity switch.
- A track's score is the mean of its boxes' scores over the sequence, and a score threshold
  keeps or drops whole tracks.
- Recall thresholds ``r`` are 40 values from 0.1 to 1. Each maps to the score threshold at which
  the matches of the unthresholded evaluation reach recall ``r`` (interpolated between their
  scores); thresholds no score reaches count as the worst value: MOTAR 0, MOTP 2 m.
- ``amota`` is the mean over those thresholds of
  ``MOTAR = max(0, 1 - (IDS + FP + FN - (1 - r) P) / (r P))`` with the measured recall ``r`` and
  ``P`` ground-truth boxes; ``amotp`` the mean of MOTP, the mean centre distance (metres) of
  matched pairs, identity switches included.
- ``mota``, ``motp`` and ``ids`` are taken at the threshold of the best MOTA, the one of highest
  recall among ties; MOTA is clipped at 0 as nuScenes does. Where no threshold is reached (no
  track ever matched), MOTA is nuScenes' worst value 0 (an empty tracker has the same 0 by the
  plain ``1 - FN / P``, FN being P); MOTP is ``None`` (nothing was matched) and IDS 0 (a switch
  is a kind of match).

Not done here: nuScenes' class range filter (50 m for cars) and the interpolation of gaps in
ground-truth tracks belong to the caller's choice of boxes. These figures are not comparable with
the DAIR-V2X / AB3DMOT tracking evaluation (3D IoU 0.25 matching, 41 recall points).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Hashable

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import linear_sum_assignment

MATCH_DISTANCE_M = 2.0
MIN_RECALL = 0.1
NUM_RECALL_THRESHOLDS = 40
WORST_MOTAR = 0.0
WORST_MOTP_M = 2.0

CONVENTION = ("nuScenes: BEV centre distance < 2 m, CLEAR MOT matching; track score = mean box score; "
              "AMOTA = mean MOTAR and AMOTP = mean MOTP (m) over 40 recall thresholds 0.1..1, unreached ones "
              "at 0 and 2 m; MOTA (clipped at 0), MOTP (m) and IDS at the best-MOTA threshold. Not comparable "
              "with DAIR-V2X / AB3DMOT (3D IoU 0.25, 41 recall points).")


@dataclass(frozen=True)
class ClearMotCounts:
    """CLEAR MOT event counts over a sequence, and the track scores of its matches."""

    num_objects: int
    num_matches: int
    num_switches: int
    num_misses: int
    num_false_positives: int
    matched_distance_m: float
    # Score of the track in each MATCH (not SWITCH) event, as nuScenes collects them for its thresholds.
    match_scores: np.ndarray

    @property
    def mota(self) -> float | None:
        """``max(0, 1 - (FN + IDS + FP) / P)``, nuScenes' clipped MOTA; ``None`` without ground truth."""
        if self.num_objects == 0:
            return None
        return max(0.0, 1.0 - (self.num_misses + self.num_switches + self.num_false_positives) / self.num_objects)

    @property
    def motar(self) -> float | None:
        """nuScenes' recall-normalised MOTA; ``None`` where nothing was matched."""
        recall_matches = self.num_matches  # r * P with the measured recall r = matches / P
        if recall_matches == 0:
            return None
        errors = self.num_misses + self.num_switches + self.num_false_positives
        return max(0.0, 1.0 - (errors - (self.num_objects - recall_matches)) / recall_matches)

    @property
    def motp_m(self) -> float | None:
        """Mean centre distance of matched pairs, switches included; ``None`` where none was matched."""
        paired = self.num_matches + self.num_switches
        return self.matched_distance_m / paired if paired else None


@dataclass(frozen=True)
class _TrackingFrame:
    gt_xy: np.ndarray
    gt_ids: list[Hashable]
    det_xy: np.ndarray
    det_ids: list[Hashable]


def _ids(ids: ArrayLike, count: int, what: str) -> list[Hashable]:
    ids = np.asarray(ids).reshape(-1).tolist()
    if len(ids) != count:
        raise ValueError(f"{count} {what} boxes but {len(ids)} ids")
    if len(set(ids)) != len(ids):
        raise ValueError(f"{what} ids repeat within a frame: {ids}")
    return ids


def _centres(boxes: ArrayLike) -> np.ndarray:
    return np.asarray(boxes, dtype=np.float64).reshape(-1, 7)[:, :2]


@dataclass
class TrackingAccumulator:
    """Frames of ground-truth and tracked boxes of one class; the caller filters the class."""

    _frames: list[_TrackingFrame] = field(default_factory=list, init=False, repr=False)
    _scores_by_track: dict[Hashable, list[float]] = field(default_factory=dict, init=False, repr=False)

    @property
    def num_gt(self) -> int:
        return sum(len(f.gt_ids) for f in self._frames)

    def add_frame(self, gt_boxes: ArrayLike, gt_ids: ArrayLike, det_boxes: ArrayLike, det_scores: ArrayLike,
                  det_ids: ArrayLike) -> None:
        gt_xy, det_xy = _centres(gt_boxes), _centres(det_boxes)
        det_scores = np.asarray(det_scores, dtype=np.float64).reshape(-1)
        if len(det_scores) != len(det_xy):
            raise ValueError(f"{len(det_xy)} detection boxes but {len(det_scores)} scores")
        frame = _TrackingFrame(gt_xy, _ids(gt_ids, len(gt_xy), "ground truth"), det_xy,
                               _ids(det_ids, len(det_xy), "detection"))
        for track, score in zip(frame.det_ids, det_scores.tolist()):
            self._scores_by_track.setdefault(track, []).append(score)
        self._frames.append(frame)

    def track_scores(self) -> dict[Hashable, float]:
        """Each track's score: the mean of its boxes' scores over the sequence, as nuScenes ranks tracks."""
        return {track: float(np.mean(scores)) for track, scores in self._scores_by_track.items()}

    def clear_mot(self, min_track_score: float = -np.inf) -> ClearMotCounts:
        """Match the sequence keeping the tracks whose score reaches ``min_track_score``."""
        track_score = self.track_scores()
        last_track_of: dict[Hashable, Hashable] = {}  # object -> the track it was last paired with
        matches = switches = misses = false_positives = 0
        distance_sum, match_scores = 0.0, []
        for frame in self._frames:
            kept = [j for j, track in enumerate(frame.det_ids) if track_score[track] >= min_track_score]
            det_ids = [frame.det_ids[j] for j in kept]
            distance = np.linalg.norm(frame.gt_xy[:, None, :] - frame.det_xy[kept][None, :, :], axis=-1)
            reachable = distance < MATCH_DISTANCE_M
            gt_free, det_free = np.ones(len(frame.gt_ids), bool), np.ones(len(det_ids), bool)
            det_index = {track: j for j, track in enumerate(det_ids)}
            # An object keeps its track while that track is still within reach.
            for i, obj in enumerate(frame.gt_ids):
                j = det_index.get(last_track_of[obj]) if obj in last_track_of else None
                if j is not None and det_free[j] and reachable[i, j]:
                    gt_free[i] = det_free[j] = False
                    matches += 1
                    distance_sum += distance[i, j]
                    match_scores.append(track_score[det_ids[j]])
            rows, cols = np.flatnonzero(gt_free), np.flatnonzero(det_free)
            sub_reachable = reachable[np.ix_(rows, cols)]
            if sub_reachable.any():
                # An unreachable pair costs more than any set of reachable ones, so the assignment
                # takes as many reachable pairs as possible first (motmetrics' expensive edges).
                unreachable_cost = 2 * min(sub_reachable.shape) * MATCH_DISTANCE_M + 1.0
                cost = np.where(sub_reachable, distance[np.ix_(rows, cols)], unreachable_cost)
                for a, b in zip(*linear_sum_assignment(cost)):
                    if not sub_reachable[a, b]:
                        continue
                    i, j = rows[a], cols[b]
                    obj, track = frame.gt_ids[i], det_ids[j]
                    if obj in last_track_of and last_track_of[obj] != track:
                        switches += 1
                    else:
                        matches += 1
                        match_scores.append(track_score[track])
                    last_track_of[obj] = track
                    gt_free[i] = det_free[j] = False
                    distance_sum += distance[i, j]
            misses += int(gt_free.sum())
            false_positives += int(det_free.sum())
        return ClearMotCounts(self.num_gt, matches, switches, misses, false_positives, float(distance_sum),
                              np.array(match_scores, dtype=np.float64))

    def score_thresholds(self) -> np.ndarray:
        """Score thresholds for the recall thresholds ``linspace(0.1, 1, 40)``, NaN where unreached."""
        recall_points = np.linspace(MIN_RECALL, 1.0, NUM_RECALL_THRESHOLDS).round(12)
        scores = np.sort(self.clear_mot().match_scores)[::-1]
        if self.num_gt == 0 or len(scores) == 0:
            return np.full(NUM_RECALL_THRESHOLDS, np.nan)
        recall = np.arange(1, len(scores) + 1) / self.num_gt
        thresholds = np.interp(recall_points, recall, scores, right=0.0)
        thresholds[recall_points > recall[-1]] = np.nan
        return thresholds

    def summary(self) -> dict:
        if self.num_gt == 0:
            return {"amota": None, "amotp": None, "mota": None, "motp": None, "ids": None, "convention": CONVENTION}
        thresholds = self.score_thresholds()
        reached = thresholds[~np.isnan(thresholds)]
        # Ascending, so that the first best MOTA is the one of highest recall, as nuScenes picks it.
        counts = {threshold: self.clear_mot(threshold) for threshold in np.unique(reached).tolist()}
        motar = [counts[t].motar if t in counts else None for t in thresholds.tolist()]
        motp = [counts[t].motp_m if t in counts else None for t in thresholds.tolist()]
        best = max(counts.values(), key=lambda c: c.mota, default=None)
        return {
            "amota": float(np.mean([WORST_MOTAR if v is None else v for v in motar])),
            "amotp": float(np.mean([WORST_MOTP_M if v is None else v for v in motp])),
            "mota": best.mota if best else WORST_MOTAR,
            "motp": best.motp_m if best else None,
            "ids": best.num_switches if best else 0,
            "convention": CONVENTION,
        }

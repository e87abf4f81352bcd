"""nuScenes tracking metrics on hand-made sequences, cross-checked against motmetrics."""
from __future__ import annotations

import numpy as np
import pytest

from evaluation.tracking import CONVENTION, NUM_RECALL_THRESHOLDS, TrackingAccumulator
from models.fusion import INFRA_TRACK_OFFSET, TrackHandover


def box(x: float, y: float) -> np.ndarray:
    return np.array([x, y, 0.8, 4.0, 2.0, 1.6, 0.0])


def boxes(*centres) -> np.ndarray:
    return np.array([box(x, y) for x, y in centres]).reshape(-1, 7)


# One frame: (ground truth {id: (x, y)}, tracks {id: (x, y, score)}).
Frame = tuple[dict, dict]

# Object 1 drives along x, 2 stands still, 3 appears in frame 2. Events: frame 1 misses 2 and has a
# false track 90; in frame 2 track 11 comes closer to 1 than its track 10, which is kept as long
# as it stays within 2 m (11 a false positive); in frame 3 track 10 is gone and 11 takes 1 over
# (an identity switch), and 3's track is 2.5 m off (a miss and a false positive).
SEQUENCE: list[Frame] = [
    ({1: (0.0, 0.0), 2: (0.0, 10.0)}, {10: (0.0, 0.3, 0.8), 20: (0.5, 10.0, 0.8)}),
    ({1: (1.0, 0.0), 2: (0.0, 10.0)}, {10: (1.0, 0.4, 0.8), 90: (50.0, 50.0, 0.8)}),
    ({1: (2.0, 0.0), 2: (0.0, 10.0), 3: (20.0, 0.0)},
     {10: (2.0, 1.5, 0.8), 11: (2.0, 0.1, 0.8), 20: (0.0, 10.0, 0.8), 30: (20.2, 0.0, 0.8)}),
    ({1: (3.0, 0.0), 2: (0.0, 10.0), 3: (20.0, 0.0)},
     {11: (3.0, 0.2, 0.8), 20: (0.0, 10.0, 0.8), 30: (22.5, 0.0, 0.8)}),
    ({1: (4.0, 0.0), 2: (0.0, 10.0), 3: (20.0, 0.0)},
     {11: (4.0, 0.0, 0.8), 20: (0.0, 10.0, 0.8), 30: (20.0, 0.0, 0.8)}),
]


def accumulate(frames: list[Frame]) -> TrackingAccumulator:
    acc = TrackingAccumulator()
    for gt, tracks in frames:
        acc.add_frame(boxes(*gt.values()), list(gt), boxes(*[t[:2] for t in tracks.values()]),
                      [t[2] for t in tracks.values()], list(tracks))
    return acc


def motmetrics_summary(frames: list[Frame], min_track_score: float = -np.inf, euclidean: bool = False) -> dict:
    """motmetrics on the same frames, the tracks kept by the mean score nuScenes ranks them by.

    ``norm2squared_matrix`` gives squared distances and gates on ``max_d2``: 4 m^2 is the 2 m gate.
    ``euclidean`` takes their square root, so that MOTP comes out in metres as nuScenes computes it.
    """
    mm = pytest.importorskip("motmetrics")  # the test extra; only the cross-checks need it
    scores: dict = {}
    for _, tracks in frames:
        for track, (_, _, score) in tracks.items():
            scores.setdefault(track, []).append(score)
    kept = {track for track, s in scores.items() if np.mean(s) >= min_track_score}
    acc = mm.MOTAccumulator(auto_id=True)
    for gt, tracks in frames:
        tracks = {track: t for track, t in tracks.items() if track in kept}
        d2 = mm.distances.norm2squared_matrix(np.array(list(gt.values())).reshape(-1, 2),
                                              np.array([t[:2] for t in tracks.values()]).reshape(-1, 2), max_d2=4.0)
        acc.update(list(gt), list(tracks), np.sqrt(d2) if euclidean else d2)
    metrics = ["mota", "motp", "num_switches", "num_matches", "num_misses", "num_false_positives", "num_objects"]
    return mm.metrics.create().compute(acc, metrics=metrics, name="seq").iloc[0].to_dict()


def test_the_hand_made_sequence_agrees_with_motmetrics():
    acc = accumulate(SEQUENCE)
    reference = motmetrics_summary(SEQUENCE)
    counts = acc.clear_mot()
    assert (counts.num_objects, counts.num_matches, counts.num_switches, counts.num_misses,
            counts.num_false_positives) == (13, 10, 1, 2, 3)
    assert (counts.num_objects, counts.num_matches, counts.num_switches, counts.num_misses,
            counts.num_false_positives) == (reference["num_objects"], reference["num_matches"],
                                            reference["num_switches"], reference["num_misses"],
                                            reference["num_false_positives"])
    summary = acc.summary()
    # One score for all tracks, so the best-MOTA threshold keeps every track.
    assert summary["mota"] == pytest.approx(reference["mota"]) == pytest.approx(1 - 6 / 13)
    assert summary["ids"] == reference["num_switches"] == 1
    euclidean = motmetrics_summary(SEQUENCE, euclidean=True)
    assert summary["motp"] == pytest.approx(euclidean["motp"])
    assert summary["motp"] == pytest.approx((0.3 + 0.5 + 0.4 + 1.5 + 0.0 + 0.2 + 0.2 + 0.0 + 0.0 + 0.0 + 0.0) / 11)
    assert summary["convention"] == CONVENTION and "AB3DMOT" in CONVENTION


def test_counts_at_each_score_threshold_agree_with_motmetrics():
    """Tracks of mixed scores: thresholding whole tracks by their mean score changes the matching."""
    scores = {10: 0.65, 11: 0.3, 20: 0.62, 30: 0.7, 90: 0.3}
    # the scores of a track vary around its mean from frame to frame
    frames = [(gt, {track: (*t[:2], scores[track] + (0.05 if k % 2 else -0.05)) for track, t in tracks.items()})
              for k, (gt, tracks) in enumerate(SEQUENCE)]
    acc = accumulate(frames)
    for threshold in [-np.inf, 0.3, 0.5, 0.63, 0.66, 0.71]:
        counts, reference = acc.clear_mot(threshold), motmetrics_summary(frames, threshold)
        assert (counts.num_matches, counts.num_switches, counts.num_misses, counts.num_false_positives) == (
            reference["num_matches"], reference["num_switches"], reference["num_misses"],
            reference["num_false_positives"]), threshold


def test_a_perfect_tracker():
    frames = [({1: (x, 0.0), 2: (0.0, 10.0 + x), 3: (-20.0, x)},
               {7: (x, 0.0, 0.9), 8: (0.0, 10.0 + x, 0.7), 9: (-20.0, x, 0.5)}) for x in range(5)]
    summary = accumulate(frames).summary()
    assert summary["amota"] == pytest.approx(1.0) and summary["amotp"] == pytest.approx(0.0)
    assert (summary["mota"], summary["motp"], summary["ids"]) == (pytest.approx(1.0), pytest.approx(0.0), 0)


def test_an_empty_tracker_scores_zero_and_the_worst_motp():
    summary = accumulate([({1: (0.0, 0.0), 2: (5.0, 5.0)}, {}) for _ in range(3)]).summary()
    # AMOTP pads unreached thresholds with nuScenes' worst 2 m; no match leaves MOTP undefined
    assert (summary["amota"], summary["amotp"]) == (0.0, 2.0)
    assert (summary["mota"], summary["motp"], summary["ids"]) == (0.0, None, 0)


def test_tracks_shifted_past_the_gate_match_nothing_and_within_it_measure_the_shift():
    gt = {1: (0.0, 0.0), 2: (10.0, 0.0)}
    far = accumulate([(gt, {1: (0.0, 2.5, 0.9), 2: (10.0, 2.5, 0.9)})] * 2).summary()
    assert (far["amota"], far["mota"]) == (0.0, 0.0)
    near = accumulate([(gt, {1: (0.0, 1.0, 0.9), 2: (10.0, 1.0, 0.9)})] * 2).summary()
    assert (near["amota"], near["mota"]) == (pytest.approx(1.0), pytest.approx(1.0))
    assert near["motp"] == pytest.approx(1.0) and near["amotp"] == pytest.approx(1.0)


def test_one_identity_switch():
    frames = [({1: (float(k), 0.0)}, {10 if k < 2 else 11: (float(k), 0.1, 0.9)}) for k in range(4)]
    acc = accumulate(frames)
    assert acc.summary()["ids"] == 1
    assert acc.summary()["mota"] == pytest.approx(1 - 1 / 4)
    counts = acc.clear_mot()
    assert (counts.num_matches, counts.num_switches) == (3, 1)
    # back to the first track: a second switch
    frames.append(({1: (4.0, 0.0)}, {10: (4.0, 0.1, 0.9)}))
    assert accumulate(frames).summary()["ids"] == 2


def test_duplicate_tracks_of_low_score_are_dropped_at_the_best_threshold():
    frames = [({1: (0.0, 0.0), 2: (10.0, 0.0)},
               {1: (0.0, 0.0, 0.9), 2: (10.0, 0.0, 0.9), 51: (0.2, 0.0, 0.4), 52: (10.2, 0.0, 0.4)})] * 3
    acc = accumulate(frames)
    assert acc.clear_mot().num_false_positives == 6  # every duplicate is a false positive
    summary = acc.summary()
    assert (summary["amota"], summary["mota"], summary["ids"]) == (pytest.approx(1.0), pytest.approx(1.0), 0)


def test_half_the_objects_found_reach_the_recall_thresholds_up_to_one_half():
    gt = {i: (10.0 * i, 0.0) for i in range(10)}
    summary = accumulate([(gt, {i: (10.0 * i, 0.0, 0.9) for i in range(5)})]).summary()
    # thresholds 0.1 + 0.9 i / 39 <= 0.5 for i = 0 .. 17; there MOTAR = 1 - (5 - 5) / 5 = 1
    reached = 18
    assert summary["amota"] == pytest.approx(reached / NUM_RECALL_THRESHOLDS)
    assert summary["amotp"] == pytest.approx((NUM_RECALL_THRESHOLDS - reached) * 2.0 / NUM_RECALL_THRESHOLDS)
    assert summary["mota"] == pytest.approx(0.5)


def test_a_track_is_ranked_by_its_mean_score():
    frames = [({1: (0.0, 0.0)}, {4: (0.0, 0.0, 0.9)}), ({1: (0.0, 0.0)}, {4: (0.0, 0.0, 0.1)})]
    acc = accumulate(frames)
    assert acc.track_scores() == {4: pytest.approx(0.5)}
    assert np.allclose(acc.score_thresholds(), 0.5)


def test_without_ground_truth_every_figure_is_undefined():
    summary = accumulate([({}, {1: (0.0, 0.0, 0.9)})]).summary()
    assert [summary[k] for k in ("amota", "amotp", "mota", "motp", "ids")] == [None] * 5
    assert TrackingAccumulator().summary()["amota"] is None


def test_inputs_that_do_not_fit_are_refused():
    with pytest.raises(ValueError):
        TrackingAccumulator().add_frame(boxes((0, 0)), [1, 2], boxes(), [], [])
    with pytest.raises(ValueError):
        TrackingAccumulator().add_frame(boxes(), [], boxes((0, 0), (1, 1)), [0.5, 0.5], [3, 3])
    with pytest.raises(ValueError):
        TrackingAccumulator().add_frame(boxes(), [], boxes((0, 0)), [0.5, 0.5], [3])


def test_a_track_keeps_its_id_when_the_other_side_takes_it_over():
    handover = TrackHandover()
    # frame 1: infra track 7 alone; vehicle track 3 alone
    assert handover.ids(np.array([-1, 3]), np.array([7, -1])).tolist() == [7 + INFRA_TRACK_OFFSET, 3]
    # frame 2: the vehicle now sees infra track 7 as its track 5, and track 3 is matched to infra track 9
    assert handover.ids(np.array([5, 3]), np.array([7, 9])).tolist() == [7 + INFRA_TRACK_OFFSET, 3]
    # frame 3: the infrastructure loses both; the vehicle's tracks keep the ids shown
    assert handover.ids(np.array([5, 3]), np.array([-1, -1])).tolist() == [7 + INFRA_TRACK_OFFSET, 3]
    # two rows never share an id in one frame, even when one's earlier id and the other's own coincide
    assert len(set(handover.ids(np.array([5, 8]), np.array([-1, 7])).tolist())) == 2
    assert len(set(handover.ids(np.array([5, -1]), np.array([-1, 7])).tolist())) == 2

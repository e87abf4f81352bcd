"""The vehicle holds the map elements a roadside unit sent, each as last sent, for LANE_HOLD_S."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from protocol.messages import HybridFrame, LaneChannel
from vehicle_node.lane_cache import LANE_HOLD_S, LaneCache


def frame_with(ids, t_s: float, sender: str = "rsu-0", shift_m: float = 0.0, value: float | None = None) -> HybridFrame:
    ids = np.asarray(ids, np.int32)
    queries = np.repeat((ids if value is None else np.full(len(ids), value))[:, None], 256, axis=1)
    lanes = LaneChannel(queries.astype(np.float32), np.stack([ids, ids], axis=1).astype(np.float32),
                        (ids % 2).astype(np.uint8), ids) if len(ids) else None
    pose = np.eye(4)
    pose[0, 3] = shift_m
    return HybridFrame(sender, int(t_s * 10), int(t_s * 1e6), pose, lanes=lanes)


def test_every_element_held_is_used_as_last_sent():
    cache = LaneCache()
    cache.take_in(frame_with([0, 1, 2], 1.0))
    cache.take_in(frame_with([2, 3], 1.5, value=7.0))
    used = cache.with_held_lanes(frame_with([], 2.0)).lanes
    assert used.element_ids.tolist() == [0, 1, 2, 3]
    assert used.queries[:, 0].tolist() == [0.0, 1.0, 7.0, 7.0] and used.queries.dtype == np.float32
    assert used.ref_points[1].tolist() == [1.0, 1.0] and used.classes.tolist() == [0, 1, 0, 1]
    # an older copy arriving late does not replace a newer one
    cache.take_in(frame_with([2], 1.2, value=-1.0))
    assert cache.with_held_lanes(frame_with([], 2.0)).lanes.queries[2, 0] == 7.0


def test_an_element_not_sent_again_within_the_hold_is_let_go():
    cache = LaneCache()
    cache.take_in(frame_with([0, 1], 1.0))
    cache.take_in(frame_with([1], 1.0 + LANE_HOLD_S))
    assert cache.with_held_lanes(frame_with([], 1.0 + LANE_HOLD_S)).lanes.element_ids.tolist() == [0, 1]
    assert cache.with_held_lanes(frame_with([], 1.5 + LANE_HOLD_S)).lanes.element_ids.tolist() == [1]
    assert cache.with_held_lanes(frame_with([], 2.0 + 2 * LANE_HOLD_S)).lanes is None


def test_senders_are_held_apart_and_a_moved_pose_forgets_what_was_sent_before():
    cache = LaneCache()
    cache.take_in(frame_with([0, 1], 1.0, sender="rsu-0"))
    cache.take_in(frame_with([5], 1.0, sender="rsu-1"))
    assert cache.with_held_lanes(frame_with([], 2.0, sender="rsu-1")).lanes.element_ids.tolist() == [5]
    moved = frame_with([], 2.0, sender="rsu-0", shift_m=3.0)
    assert cache.with_held_lanes(moved).lanes is None  # held lanes are in the old frame: not used
    cache.take_in(frame_with([1], 2.5, sender="rsu-0", shift_m=3.0))
    assert cache.with_held_lanes(replace(moved, t_i=3_000_000)).lanes.element_ids.tolist() == [1]
    cache.forget()
    assert cache.with_held_lanes(frame_with([], 3.0, sender="rsu-1")).lanes is None

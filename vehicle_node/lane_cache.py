"""The map elements each roadside unit sent, held by the vehicle.

A roadside unit does not move, nor do the lanes it maps: under a budget it sends each element
again only now and then (``protocol.budget.LaneSchedule``), and the vehicle uses every element
it holds of that unit, each as last sent, in the unit's frame. An element not sent again within
``LANE_HOLD_S`` of the frame in use is let go, and so is all a unit sent before its pose moved
(in its old frame, the lanes would be misplaced).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from protocol.budget import LANE_REFRESH_S
from protocol.messages import HybridFrame, LaneChannel

from .plausibility import pose_moved

LANE_HOLD_S = 3 * LANE_REFRESH_S  # two refreshes in a row may be lost


@dataclass
class _Element:
    t_i: int
    query: np.ndarray      # (256,) float32
    ref_point: np.ndarray  # (2,) float32, the sender's frame
    lane_class: int


@dataclass
class _Sender:
    pose: np.ndarray
    elements: dict[int, _Element] = field(default_factory=dict)


@dataclass
class LaneCache:
    hold_s: float = LANE_HOLD_S
    senders: dict[str, _Sender] = field(default_factory=dict)

    def take_in(self, frame: HybridFrame) -> None:
        """Hold the frame's lanes, newer than what is held of each element."""
        if frame.lanes is None:
            return
        state = self.senders.get(frame.sender)
        if state is None or pose_moved(frame.T_inf_world, state.pose):
            state = self.senders[frame.sender] = _Sender(frame.T_inf_world)
        lanes, queries = frame.lanes, frame.lanes.values("queries")
        for row, element in enumerate(lanes.element_ids.tolist()):
            held = state.elements.get(element)
            if held is None or held.t_i <= frame.t_i:
                state.elements[element] = _Element(frame.t_i, queries[row], lanes.ref_points[row],
                                                   int(lanes.classes[row]))

    def with_held_lanes(self, frame: HybridFrame) -> HybridFrame:
        """The frame with, as its lanes, every element held of its sender (float32 queries)."""
        state = self.senders.get(frame.sender)
        if state is None or pose_moved(frame.T_inf_world, state.pose):
            return frame
        oldest = frame.t_i - self.hold_s * 1e6
        state.elements = {e: held for e, held in state.elements.items() if held.t_i >= oldest}
        if not state.elements:
            return replace(frame, lanes=None)
        ids, held = zip(*sorted(state.elements.items()))
        return replace(frame, lanes=LaneChannel(np.stack([h.query for h in held]),
                                                np.stack([h.ref_point for h in held]),
                                                np.array([h.lane_class for h in held], np.uint8),
                                                np.array(ids, np.int32)))

    def forget(self) -> None:
        self.senders.clear()

"""Plausibility of what an infrastructure sends, checked by the vehicle before fusion.

The hybrid frame is interpretable (reference points in metres, a pose, a probability map), so a
frame that decodes and verifies can still be checked against physics and the ego's own senses:

    pose jump            a roadside unit does not move: a pose further than POSE_JUMP_M /
                         POSE_JUMP_DEG from the one it has been sending refuses the frame. A new pose
                         that POSE_SETTLE_FRAMES frames in a row agree on becomes the reference
                         (the unit was re-surveyed), so one bad calibration never ends cooperation.
    outside coverage     an agent (a query, or a late-fusion box) whose reference point lies further
                         than COVERAGE_RANGE_M from the sender's sensor, or more than COVERAGE_HEIGHT_M
                         below or above it, is dropped: no roadside LiDAR sees that far.
    impossible speed     an agent whose track moved faster than MAX_AGENT_SPEED_MPS since the
                         sender's previous frame is dropped.

Every drop is counted; the vehicle reports the counts. (Occupancy the ego sees free is
down-weighted in fusion, ``models.free_space``.)
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field, replace

import numpy as np

from protocol.messages import HybridFrame
from scenarios.geometry import transform_points

POSE_JUMP_M = 1.0
POSE_JUMP_DEG = 2.0
POSE_SETTLE_FRAMES = 3
COVERAGE_RANGE_M = 150.0      # DAIR-V2X's roadside LiDARs see to about 120 m
COVERAGE_HEIGHT_M = 20.0
MAX_AGENT_SPEED_MPS = 70.0     # 250 km/h
PLAUSIBILITY_COUNTS = ("pose_jump", "pose_settled", "agents_outside_coverage", "agents_impossible_speed")


def pose_moved(a: np.ndarray, b: np.ndarray) -> bool:
    shift = np.linalg.norm(a[:3, 3] - b[:3, 3])
    cos = np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1.0, 1.0)
    return bool(shift > POSE_JUMP_M or np.degrees(np.arccos(cos)) > POSE_JUMP_DEG)


@dataclass
class _Sender:
    pose: np.ndarray                                    # the reference pose
    candidates: list = field(default_factory=list)      # jumped poses in a row, the newest last
    t_us: int | None = None
    track_xy: dict = field(default_factory=dict)        # track id -> world (x, y) in the last frame


@dataclass
class FrameChecks:
    """The per-sender checks of a hybrid frame; ``counts`` says what they refused and dropped."""

    counts: Counter = field(default_factory=Counter)
    senders: dict = field(default_factory=dict)

    def check(self, frame: HybridFrame) -> HybridFrame | None:
        """None when the sender's pose jumped; else the frame without its implausible agents."""
        state = self.senders.get(frame.sender)
        if state is None:
            state = self.senders[frame.sender] = _Sender(frame.T_inf_world)
        elif pose_moved(frame.T_inf_world, state.pose):
            state.candidates = [p for p in state.candidates if not pose_moved(frame.T_inf_world, p)]
            state.candidates.append(frame.T_inf_world)
            if len(state.candidates) < POSE_SETTLE_FRAMES:
                self.counts["pose_jump"] += 1
                return None
            self.counts["pose_settled"] += 1
            state.pose, state.candidates, state.track_xy = frame.T_inf_world, [], {}
        else:
            state.candidates = []
        name = "agents" if frame.agents is not None else "boxes" if frame.boxes is not None else None
        if name is None:
            return frame
        channel = getattr(frame, name)
        refs = (channel.ref_points if name == "agents" else channel.boxes[:, :3]).astype(np.float64)
        inside = (np.hypot(refs[:, 0], refs[:, 1]) <= COVERAGE_RANGE_M) & (np.abs(refs[:, 2]) <= COVERAGE_HEIGHT_M)
        world = transform_points(frame.T_inf_world, refs)[:, :2]
        ids = channel.track_ids.tolist()
        physical = np.ones(len(ids), bool)
        if state.t_us is not None and frame.t_i > state.t_us:
            reach = MAX_AGENT_SPEED_MPS * (frame.t_i - state.t_us) / 1e6
            for i, track in enumerate(ids):
                before = state.track_xy.get(track)
                physical[i] = before is None or np.linalg.norm(world[i] - before) <= reach
        if state.t_us is None or frame.t_i > state.t_us:  # a late (reordered) frame is no reference
            state.t_us, state.track_xy = frame.t_i, dict(zip(ids, world))
        self.counts["agents_outside_coverage"] += int((~inside).sum())
        self.counts["agents_impossible_speed"] += int((inside & ~physical).sum())
        keep = inside & physical
        return frame if keep.all() else replace(frame, **{name: channel.take(keep)})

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
    seen free            infrastructure occupancy in cells within FREE_SPACE_RANGE_M of the ego
                         that the ego's own sensor sees empty (no obstacle it got returns from
                         there, nor in the shadow of one) is down-weighted by SEEN_FREE_WEIGHT,
                         not removed: at close range a sensor's free space is rarely wrong.

Every drop and down-weighting is counted; the vehicle reports the counts.
"""
from __future__ import annotations

import functools
from collections import Counter
from dataclasses import dataclass, field, replace

import numpy as np

from protocol.messages import HybridFrame
from scenarios.geometry import BevGrid, box_corners_bev, transform_points, wrap_angle

POSE_JUMP_M = 1.0
POSE_JUMP_DEG = 2.0
POSE_SETTLE_FRAMES = 3
COVERAGE_RANGE_M = 150.0      # DAIR-V2X's roadside LiDARs see to about 120 m
COVERAGE_HEIGHT_M = 20.0
MAX_AGENT_SPEED_MPS = 70.0     # 250 km/h
FREE_SPACE_RANGE_M = 15.0
SEEN_FREE_WEIGHT = 0.25
OCCUPIED = 0.5                 # the cells counted as contradicted: infrastructure says occupied
SEEN_MARGIN_M = 1.0            # around an obstacle: the infrastructure's position noise and latency blur edges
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


def seen_free(obstacles: np.ndarray, grid: BevGrid) -> np.ndarray:
    """Cells within FREE_SPACE_RANGE_M of the ego's sensor that it sees empty: outside the
    obstacles' footprints (grown by SEEN_MARGIN_M) and the shadows they cast from the sensor."""
    rows, cols, rng, angle = _cells_in_range(grid)
    free = np.zeros(grid.shape, bool)
    free[rows, cols] = True
    casting = np.array(obstacles, np.float64).reshape(-1, 7)
    casting[:, 3:5] += 2 * SEEN_MARGIN_M
    if len(casting):
        corners = box_corners_bev(casting)                                   # (D, 4, 2)
        centre_angle = np.arctan2(casting[:, 1], casting[:, 0])
        corner_angle = np.arctan2(corners[..., 1], corners[..., 0])
        half_span = np.abs(wrap_angle(corner_angle - centre_angle[:, None])).max(axis=1)
        near = np.hypot(corners[..., 0], corners[..., 1]).min(axis=1)
        close = near <= FREE_SPACE_RANGE_M  # one further away shades nothing in range
        centre_angle, half_span, near = centre_angle[close], half_span[close], near[close]
        within = np.abs(wrap_angle(angle[:, None] - centre_angle[None])) <= half_span[None]
        hidden = (within & (rng[:, None] >= near[None])).any(axis=1)
        free[rows[hidden], cols[hidden]] = False
    return free


@functools.lru_cache(maxsize=4)
def _cells_in_range(grid: BevGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The cells within FREE_SPACE_RANGE_M of the sensor: rows, columns, range and bearing (the
    same in every frame, so made once per grid)."""
    centres = grid.cell_centres()
    rng = np.hypot(centres[..., 0], centres[..., 1])
    rows, cols = np.nonzero(rng <= FREE_SPACE_RANGE_M)
    cells = rows, cols, rng[rows, cols], np.arctan2(centres[rows, cols, 1], centres[rows, cols, 0])
    for array in cells:
        array.setflags(write=False)
    return cells


def down_weight_seen_free(infra: np.ndarray, obstacles: np.ndarray, grid: BevGrid) -> tuple[np.ndarray, int]:
    """Infrastructure occupancy (vehicle grid) down-weighted where the ego sees free space, and how
    many cells the infrastructure called occupied there."""
    free = seen_free(obstacles, grid)
    contradicted = int((free & (infra >= OCCUPIED)).sum())
    if not contradicted:
        return infra, 0
    out = infra.copy()
    out[free] *= SEEN_FREE_WEIGHT
    return out, contradicted

"""The emulated radio link, applied at the receiver: latency, jitter and loss, and the
corruption of the robustness sweeps, seeded per message so that a lockstep run decides the
same whatever the machine's speed."""
from __future__ import annotations

import zlib
from dataclasses import dataclass, replace

import numpy as np

from protocol.messages import ROWS, HybridFrame
from scenarios.geometry import yaw_transform


@dataclass(frozen=True, kw_only=True)
class LinkModel:
    """Loss, in bursts of ``burst`` messages: each sequence number starts a burst with probability
    ``drop / burst`` (so about ``drop`` of the messages go), and a message is lost when one of the
    ``burst`` numbers up to its own started one. A message that survives is delayed by
    ``latency_ms`` plus a uniform jitter in [-``jitter_ms``, ``jitter_ms``] (never below 0; the
    jitter reorders arrivals), and is delivered twice with probability ``duplicate``. Every draw
    is seeded by the message, so the outcome does not depend on the order things happen in."""

    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    drop: float = 0.0
    burst: int = 1
    duplicate: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if (self.latency_ms < 0 or self.jitter_ms < 0 or not 0.0 <= self.drop <= 1.0 or self.burst < 1
                or not 0.0 <= self.duplicate <= 1.0):
            raise ValueError(f"link model needs latency, jitter >= 0, burst >= 1, drop and duplicate in [0, 1], "
                             f"got {self}")

    def _draws(self, sender: str, seq: int) -> np.ndarray:
        """This message's own uniform draws: burst start, jitter, duplication."""
        return np.random.default_rng([self.seed, zlib.crc32(sender.encode()), seq]).random(3)

    def delay_us(self, sender: str, seq: int) -> int | None:
        """The delay of message ``seq`` from ``sender`` in microseconds, or None if it is lost."""
        starts = self.drop if self.burst == 1 else self.drop / self.burst
        if any(self._draws(sender, s)[0] < starts for s in range(max(seq - self.burst + 1, 0), seq + 1)):
            return None
        jitter = 2.0 * self._draws(sender, seq)[1] - 1.0
        return int(round(max(self.latency_ms + jitter * self.jitter_ms, 0.0) * 1000.0))

    def duplicated(self, sender: str, seq: int) -> bool:
        return bool(self._draws(sender, seq)[2] < self.duplicate)


@dataclass(frozen=True, kw_only=True)
class Corruption:
    """What the robustness sweeps do to a frame that arrived, seeded per message.

    ``query_drop``: each row of a channel sent by rows (agent and lane queries, decoded boxes) is
    dropped with this probability, and each channel sent whole (the occupancy map, early fusion's
    map or cloud, feature fusion's BEV map) with it too, so that at 1.0 nothing of the
    infrastructure's is left and every mode's result equals ``--fusion none``.
    ``pose_noise_m`` / ``pose_noise_deg``: Gaussian error on the x, y and yaw of the sender's pose.
    """

    query_drop: float = 0.0
    pose_noise_m: float = 0.0
    pose_noise_deg: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if not 0.0 <= self.query_drop <= 1.0 or self.pose_noise_m < 0 or self.pose_noise_deg < 0:
            raise ValueError(f"corruption needs 0 <= query_drop <= 1 and pose noise >= 0, got {self}")

    def __bool__(self) -> bool:
        return bool(self.query_drop or self.pose_noise_m or self.pose_noise_deg)

    def apply(self, frame: HybridFrame) -> HybridFrame:
        rng = np.random.default_rng([self.seed, zlib.crc32(frame.sender.encode()), frame.seq, 1])
        changes = {}
        for name, channel in frame.channels().items():
            if channel.SENT == ROWS:
                changes[name] = channel.take(rng.random(channel.rows) >= self.query_drop)
            elif rng.random() < self.query_drop:
                changes[name] = None
        if self.pose_noise_m or self.pose_noise_deg:
            dx, dy = rng.normal(0.0, self.pose_noise_m, 2)
            noise = yaw_transform(dx, dy, 0.0, np.deg2rad(rng.normal(0.0, self.pose_noise_deg)))
            pose = frame.T_inf_world.copy()
            pose[:3, :3] = noise[:3, :3] @ pose[:3, :3]
            pose[:3, 3] += noise[:3, 3]
            changes["T_inf_world"] = pose
        return replace(frame, **changes)

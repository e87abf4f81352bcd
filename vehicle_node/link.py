"""The emulated radio link, applied at the receiver: latency, jitter and loss, seeded per
message so that a lockstep run decides the same arrivals whatever the machine's speed."""
from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LinkModel:
    """Each message is lost with probability ``drop``; otherwise it is delayed by
    ``latency_ms`` plus a uniform jitter in [-``jitter_ms``, ``jitter_ms``] (never below 0)."""

    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    drop: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if self.latency_ms < 0 or self.jitter_ms < 0 or not 0.0 <= self.drop <= 1.0:
            raise ValueError(f"link model needs latency, jitter >= 0 and 0 <= drop <= 1, got {self}")

    def delay_us(self, sender: str, seq: int) -> int | None:
        """The delay of message ``seq`` from ``sender`` in microseconds, or None if it is lost."""
        rng = np.random.default_rng([self.seed, zlib.crc32(sender.encode()), seq])
        lost, jitter = rng.random(), rng.uniform(-1.0, 1.0)
        if lost < self.drop:
            return None
        return int(round(max(self.latency_ms + jitter * self.jitter_ms, 0.0) * 1000.0))

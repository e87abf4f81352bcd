"""What both node processes do besides the wire, in one place: their messages to the operator
and their pacing on the scene's shared timeline.

Here rather than in a package of its own: both nodes already stand on ``protocol``, and none of
this needs more than the standard library and the spec's clocks.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

from .spec import CLOCKS


@dataclass(frozen=True)
class Console:
    """A node's messages to its operator: a line each on stderr, named by the node."""

    node: str

    def say(self, message: str) -> None:
        print(f"{self.node}: {message}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Timeline:
    """The scene's timeline on the wall clock, as the replay spec shares it: scene time ``t0_us``
    falls on wall time ``epoch_wall_us`` (µs since the epoch) and runs ``rate`` times real time.
    In lockstep the nodes pace each other instead, and a frame counts as sent at its capture."""

    clock: str
    t0_us: int
    epoch_wall_us: int
    rate: float = 1.0

    def __post_init__(self):
        if self.clock not in CLOCKS:
            raise ValueError(f"clock {self.clock!r} is not one of {CLOCKS}")
        if not self.rate > 0:
            raise ValueError(f"rate must be > 0, not {self.rate}")

    @property
    def lockstep(self) -> bool:
        return self.clock == "lockstep"

    def scene_us(self, wall_us: int) -> int:
        """The scene time at wall time ``wall_us``."""
        return self.t0_us + int((wall_us - self.epoch_wall_us) * self.rate)

    def sleep_until(self, scene_us: int) -> None:
        """Pacing: until the wall time scene time ``scene_us`` is due at (at once if it has passed)."""
        due_wall_us = self.epoch_wall_us + (scene_us - self.t0_us) / self.rate
        time.sleep(max(0.0, (due_wall_us - time.time_ns() / 1000) / 1e6))

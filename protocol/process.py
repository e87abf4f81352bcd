"""What both node processes do besides the wire, in one place: the process around a node's run
(its exit codes and signals), its messages to the operator, its pacing on the scene's shared
timeline, the percentiles and the atomic write of its report.

Here rather than in a package of its own: both nodes already stand on ``protocol``, and none of
this needs more than numpy and the spec's clocks.
"""
from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NoReturn
from pathlib import Path

import numpy as np

from .spec import CLOCKS


def _stop(signum, frame) -> None:
    raise KeyboardInterrupt  # SIGTERM ends a node the way Ctrl-C does: its session closed, its report written


def node_main(name: str, body: Callable[[], int], errors: tuple[type[Exception], ...]) -> NoReturn:
    """A node process around ``body`` (which returns the exit code): SIGTERM and Ctrl-C exit with
    130, an expected error (bad scene, bad file) with one line naming what was wrong and 2.

    The process then ends at once, without the interpreter's teardown: unloading the libraries
    takes a good part of a second on a small machine, more under load, and does nothing a node
    needs (its reports are written, its files and its session closed by then)."""
    signal.signal(signal.SIGTERM, _stop)
    try:
        code = body()
    except KeyboardInterrupt:
        code = 130
    except errors as e:
        print(f"{name}: {e}")
        code = 2
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


@dataclass(frozen=True)
class Console:
    """A node's messages to its operator: a line each on stderr, named by the node."""

    node: str

    def say(self, message: str) -> None:
        print(f"{self.node}: {message}", file=sys.stderr, flush=True)

    def summary(self, rows: dict[str, str]) -> None:
        """A run's last words: its figures a row each, aligned, on one screen."""
        width = max(map(len, rows))
        self.say("summary")
        for name, value in rows.items():
            self.say(f"  {name:<{width}}  {value}")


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


def percentiles(values: Sequence[float], *qs: int) -> dict[str, float | None]:
    """``{"p50": ..., "p95": ...}`` (or the percentiles ``qs``) of ``values``; None where there are none."""
    return {f"p{q}": float(np.percentile(values, q)) if len(values) else None for q in qs or (50, 95)}


def write_atomically(path: Path, text: str) -> None:
    """A report: a reader (a test, a sweep, an operator) never sees half of one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)

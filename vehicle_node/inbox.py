"""Everything that arrives from zenoh, handed from its callback threads to the vehicle's loop.

The callbacks only append and notify (a zenoh callback holds the GIL on a zenoh thread, and a
slow one stalls every other key from that peer); decoding happens on the vehicle's own
thread. The buffer is bounded: beyond ``capacity`` the oldest items go, and are counted.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class Arrival:
    key: str
    payload: bytes
    attachment: bytes | None      # the sender's signature, where it signs
    wall_us: int


class Inbox:
    def __init__(self, capacity: int = 1024):
        self._items: deque[Arrival] = deque()
        self._capacity = capacity
        self._cond = threading.Condition()
        self.overflowed = 0

    def on_sample(self, sample) -> None:
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        arrival = Arrival(str(sample.key_expr), sample.payload.to_bytes(), attachment, time.time_ns() // 1000)
        with self._cond:
            if len(self._items) >= self._capacity:
                self._items.popleft()
                self.overflowed += 1
            self._items.append(arrival)
            self._cond.notify_all()

    def notify(self) -> None:
        """Wake a waiting loop (for example when the infrastructure's liveliness changes)."""
        with self._cond:
            self._cond.notify_all()

    def drain(self) -> list[Arrival]:
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items

    def wait(self, timeout_s: float) -> None:
        """Until something arrives (or ``notify``), at most ``timeout_s``."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout_s)

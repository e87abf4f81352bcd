"""What the unit puts on the wire for each publish slot: the most of its frame the byte budget
leaves, then a tick (sent also when the budget sent nothing), each signed, and all of it counted
on the sent ledger. The vehicle's ``Intake`` is its counterpart.

Declares: ``v2x/<scene>/infra/<rsu_id>/hybrid`` and ``.../tick`` (congestion control BLOCK: a
frame is never dropped silently on a busy link).
"""
from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from protocol.auth import Signer
from protocol.budget import CUT, ByteBudget, LaneSchedule, Selection, select
from protocol.codec import encode
from protocol.messages import CHANNELS, HybridFrame, Tick
from protocol.transport import hybrid_key, tick_key

from . import CONSOLE


@dataclass
class SentLedger:
    messages: int = 0
    ticks: int = 0
    bytes_total: int = 0
    bytes_by_channel: dict = field(default_factory=lambda: {c: 0 for c in (*CHANNELS, "header")})
    captures: int = 0
    budget_cut: Counter = field(default_factory=lambda: Counter(dict.fromkeys((*CUT, "frames"), 0)))
    occupancy_precision: dict = field(default_factory=dict)
    query_precision: dict = field(default_factory=dict)
    lanes_refreshed: int = 0   # lanes re-sent that the vehicles held (LaneSchedule), with room to spare
    sent: list = field(default_factory=list)   # (seq, t_i, bytes, wall µs as put) of every published frame
    publish_ms: list = field(default_factory=list)    # a slot's puts: its frame (if any) and its tick, wall time
    publish_cpu_ms: list = field(default_factory=list)  # the same, CPU time of the replay's thread
    perceive_ms: list = field(default_factory=list)   # every capture's perception heads
    frame_ms: list = field(default_factory=list)      # a published capture's: perception, building, budget, encode

    def took(self, selection: Selection, seq: int, t_i: int, wall_us: int) -> None:
        """A slot's selection, published (with its wall time as put) or not."""
        published = selection.encoded is not None
        if published:
            self.messages += 1
            self.bytes_total += selection.encoded.total
            for name, size in selection.encoded.channel_bytes.items():
                self.bytes_by_channel[name] += size
            self.sent.append((seq, t_i, selection.encoded.total, wall_us))
            for counts, precision in ((self.occupancy_precision, selection.occupancy_precision),
                                      (self.query_precision, selection.query_precision)):
                counts[precision or "cut"] = counts.get(precision or "cut", 0) + 1
        self.budget_cut.update({**selection.cut, "frames": int(not published)})
        self.lanes_refreshed += selection.lanes_refreshed


class Publisher:
    """The unit's two publishers, its budget and lane schedule, and the ledger of what went out.
    ``on_match`` is called whenever a subscriber comes or goes."""

    def __init__(self, session: zenoh.Session, scene: str, rsu_id: str, signer: Signer | None,
                 budget: ByteBudget | None, priority: tuple[str, ...], on_match: Callable[[], None],
                 verbose: bool = False):
        self.rsu_id, self.signer, self.budget, self.priority, self.verbose = rsu_id, signer, budget, priority, verbose
        publish = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA)
        self._hybrid = session.declare_publisher(hybrid_key(scene, rsu_id), **publish)
        self._tick = session.declare_publisher(tick_key(scene, rsu_id), **publish)
        self._listeners = [pub.declare_matching_listener(lambda status: on_match())
                           for pub in (self._hybrid, self._tick)]
        self.lanes = LaneSchedule()
        self.ledger = SentLedger()
        if signer is None:
            CONSOLE.say("WARNING: no --key: frames go out UNSIGNED and vehicles cannot tell them from forgeries")

    @property
    def matching(self) -> bool:
        """Both publishers have a subscriber."""
        return self._hybrid.matching_status.matching and self._tick.matching_status.matching

    def _put(self, publisher, payload: bytes) -> None:
        publisher.put(payload, attachment=self.signer.attachment(payload) if self.signer else None)

    def publish(self, seq: int, frame: HybridFrame, started: float) -> None:
        """Slot ``seq``'s frame under the budget, and its tick; ``started`` is when its capture's
        perception began (``time.perf_counter``), for the frame's compute time."""
        ledger = self.ledger
        arranged, lanes_held = self.lanes.arrange(frame)
        selection = select(arranged, lanes_held=lanes_held, priority=self.priority,
                           **(self.budget.at_slot(seq) if self.budget else {"budget_bytes": None}))
        self.lanes.sent(selection.frame)
        ledger.frame_ms.append((time.perf_counter() - started) * 1e3)
        putting, putting_cpu = time.perf_counter(), time.thread_time()
        published, wall_us = selection.encoded is not None, time.time_ns() // 1000
        if published:
            if self.budget:
                self.budget.spend(selection.encoded.total)
            self._put(self._hybrid, selection.encoded.payload)
        ledger.took(selection, seq, frame.t_i, wall_us)
        self._put_tick(seq, frame.t_i, published)
        ledger.publish_ms.append((time.perf_counter() - putting) * 1e3)
        ledger.publish_cpu_ms.append((time.thread_time() - putting_cpu) * 1e3)
        if self.verbose:
            size = selection.encoded.total if published else 0
            CONSOLE.say(f"seq {seq} t_i {frame.t_i} sent {size} B "
                        f"({frame.fusion}: {', '.join(f'{k} {v}' for k, v in selection.sent.items())}, "
                        f"queries {selection.query_precision or 'cut'}, "
                        f"occupancy {selection.occupancy_precision or 'cut'})")

    def nothing(self, seq: int, t_i: int) -> None:
        """Slot ``seq``'s tick alone, its capture unreadable: the vehicles' lockstep clocks go on."""
        self._put_tick(seq, t_i, False)

    def _put_tick(self, seq: int, t_i: int, published: bool) -> None:
        self._put(self._tick, encode(Tick(self.rsu_id, seq, t_i, published, False)).payload)
        self.ledger.ticks += 1

    def finish(self, seq: int, t_i: int) -> None:
        """The final tick: the replay has ended."""
        self._put(self._tick, encode(Tick(self.rsu_id, seq, t_i, False, True)).payload)

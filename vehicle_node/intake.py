"""The vehicle's intake: it takes in what arrived, checks and decodes it, applies the link model,
and holds the frames that may be used until a vehicle frame uses or outgrows them.

Where an arrival lands on the scene's timeline is the clock's: in lockstep at its capture time,
in realtime at the scene time it arrived at; the link model's delay comes on top of either.
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

from protocol.auth import AuthError
from models.fusion_modes import MODES, Fuser, Refusal, mode
from protocol.codec import Decoded, decode_channels
from protocol.messages import CHANNELS, HybridFrame, Tick, WireError
from protocol.process import Timeline
from protocol.spec import LOCKSTEP_LEAD_US
from protocol.transport import rsu_of

from . import CONSOLE
from .config import VehicleConfig
from .inbox import Arrival, Inbox
from .lane_cache import LaneCache
from .plausibility import FrameChecks
from .recording import Recorder

MAX_FUTURE_US = 500_000  # beyond clock offsets and jitter: a capture time this far ahead of the vehicle is refused
HELD_MAX = 64           # hybrid frames held (pending or usable); beyond it the oldest go, counted


@dataclass
class Held:
    frame: HybridFrame
    channel_bytes: dict
    arrival_us: int                # scene time it is usable from, under the link model
    lanes_taken: bool = False      # its lanes are in the lane cache


@dataclass
class SenderLedger:
    """What one roadside unit's frames came to on the wire."""

    received: int = 0
    bytes_received: int = 0
    rejected: Counter = field(default_factory=Counter)
    watermark_us: int = -1      # the newest capture its ticks announce
    arrivals: list = field(default_factory=list)   # (seq, wall µs it arrived, wall µs it was decoded) of each frame


@dataclass
class WireLedger:
    arrived: int = 0
    received: int = 0
    rejected: Counter = field(default_factory=Counter)
    bytes_received: int = 0
    bytes_by_channel: dict = field(default_factory=lambda: {c: 0 for c in (*CHANNELS, "header")})
    link_dropped: int = 0
    link_dropped_bytes: int = 0
    seen: dict = field(default_factory=dict)        # sender -> set of hybrid seqs that arrived
    published: dict = field(default_factory=dict)   # sender -> set of seqs its ticks say were published
    ticks: int = 0                                  # ticks taken in, from any sender
    by_sender: dict = field(default_factory=dict)   # sender -> SenderLedger
    final: set = field(default_factory=set)
    held_overflowed: int = 0
    message_bytes: list = field(default_factory=list)   # size of every received frame
    channels_rejected: dict = field(default_factory=dict)  # channel -> reason -> count; the frame's other channels used

    def sender(self, sender: str) -> SenderLedger:
        return self.by_sender.setdefault(sender, SenderLedger())

    def reject(self, reason: str, key: str, why: str = "") -> None:
        """Count a refused message, also under the unit its key names; the first of each reason is
        said (``why``, if given), so an operator sees it at once."""
        if not self.rejected[reason]:
            CONSOLE.say(f"{why} (further ones are only counted)" if why else
                        f"refusing a message on {key}: {reason} (further ones are only counted)")
        self.rejected[reason] += 1
        self.sender(rsu_of(key)).rejected[reason] += 1

    def clock_reached(self, t_us: int, units: int) -> bool:
        """Lockstep: at least ``units`` units have announced their captures, and every one that has
        announced any has announced them up to ``t_us`` (or its last)."""
        clocks = {s: ledger.watermark_us for s, ledger in self.by_sender.items() if ledger.watermark_us >= 0}
        return len(clocks) >= units and all(t >= t_us or s in self.final for s, t in clocks.items())

    def lost(self) -> int:
        """Frames the infrastructure says it published that never arrived: sequence gaps."""
        return sum(len(self.published[s] - self.seen.get(s, set())) for s in self.published)


class Intake:
    """Every message the vehicle takes in, checked, counted on the wire ledger, and held if usable.

    A frame that decodes goes through ``FRAME_CHECKS`` in order; the first that refuses it names
    the reason it is counted under. ``fuser`` (the vehicle's fusion mode's) says which frames of
    its mode this vehicle cannot use (a cloud its backend cannot read, a feature map of another shape).
    """

    FRAME_CHECKS = ("unseen", "fresh", "of_a_mode", "of_this_mode", "usable")

    def __init__(self, config: VehicleConfig, timeline: Timeline, inbox: Inbox | None = None,
                 recorder: Recorder | None = None, fuser: Fuser | None = None):
        self.config = config
        self.mode = mode(config.fusion)
        self.fuser = fuser
        self.timeline = timeline
        self.inbox = inbox or Inbox()
        self.recorder = recorder           # stores what the inbox gave, as it gave it
        self.wire = WireLedger()
        self.held: list[Held] = []
        self.checks = FrameChecks()
        self.lanes = LaneCache()

    def absorb(self, now_us: int, items: list[Arrival] | None = None) -> None:
        """Take in what arrived: the inbox's, or ``items`` replayed from a recording."""
        if items is None:
            items = self.inbox.drain()
            if self.recorder is not None:
                self.recorder.took_in(items)
        for item in items:
            self.take_in(item, now_us)

    def take_in(self, item: Arrival, now_us: int) -> None:
        """Check and decode one message, apply the link model, hold it if it may be used.

        ``now_us`` is the scene time the vehicle is at: in lockstep the infrastructure may be up to
        ``LOCKSTEP_LEAD_US`` ahead of it, in realtime only clock offsets apart."""
        taken = self._decoded(item)
        if taken is None:
            return
        decoded, decoded_us = taken
        message, sizes = decoded.message, decoded.channel_bytes
        # ahead of the vehicle's clock: in lockstep its frame's time, in realtime the scene time it has
        # arrived at (a vehicle behind its timeline still takes what was captured since its frame)
        clock_us = now_us if self.timeline.lockstep else max(now_us, self.timeline.scene_us(item.wall_us))
        horizon = clock_us + MAX_FUTURE_US + (LOCKSTEP_LEAD_US if self.timeline.lockstep else 0)
        if message.t_i > horizon:
            self.wire.reject("from_future", item.key)
            return
        if message.sender != rsu_of(item.key):
            self.wire.reject("sender_mismatch", item.key)
            return
        if isinstance(message, Tick):
            self._tick(message)
            return
        self.wire.arrived += 1
        for check in self.FRAME_CHECKS:
            refusal = getattr(self, f"_{check}")(message, now_us)
            if refusal is not None:
                self.wire.reject(refusal.reason, item.key, refusal.message)
                return
        delay = self.config.link.delay_us(message.sender, message.seq)
        if delay is None:
            self.wire.link_dropped += 1
            self.wire.link_dropped_bytes += len(item.payload)
            return
        message = self.checks.check(message)
        if message is None:
            self.wire.reject("pose_jump", item.key)
            return
        if self.config.link.duplicated(message.sender, message.seq):  # the link delivers a copy: refused
            self.wire.arrived += 1
            self.wire.reject("duplicate_seq", item.key)
        self._count(message, item, sizes, decoded_us)
        base = message.t_i if self.timeline.lockstep else self.timeline.scene_us(item.wall_us)
        if self.config.corruption:
            message = self.config.corruption.apply(message)
        self.held.append(Held(message, sizes, base + delay))
        if len(self.held) > HELD_MAX:
            self.held.pop(0)
            self.wire.held_overflowed += 1

    def _decoded(self, item: Arrival) -> tuple[Decoded, int] | None:
        """The message verified (before parsing anything a stranger sent) and decoded, its refused
        channels counted, with the wall time (µs) it was decoded at; None (counted) where it is neither."""
        try:
            if self.config.verifier is not None:
                self.config.verifier.verify(item.payload, item.attachment, rsu_of(item.key))
            decoded = decode_channels(item.payload)
            decoded_us = time.time_ns() // 1000
        except WireError as e:
            self.wire.reject(e.reason.value, item.key)
            return None
        except AuthError as e:
            self.wire.reject(e.reason, item.key)
            return None
        for name, error in decoded.refused_channels.items():
            by_reason = self.wire.channels_rejected.setdefault(name, Counter())
            if not by_reason:
                CONSOLE.say(f"refusing the {name} channel of a frame on {item.key}: {error} "
                            "(the other channels are used)")
            by_reason[error.reason.value] += 1
        return decoded, decoded_us

    def _tick(self, tick: Tick) -> None:
        self.wire.ticks += 1
        ledger = self.wire.sender(tick.sender)
        ledger.watermark_us = max(ledger.watermark_us, tick.t_i)
        if tick.published:
            self.wire.published.setdefault(tick.sender, set()).add(tick.seq)
        if tick.final:
            self.wire.final.add(tick.sender)

    def _unseen(self, frame: HybridFrame, now_us: int) -> Refusal | None:
        seen = self.wire.seen.setdefault(frame.sender, set())
        if frame.seq in seen:
            return Refusal("duplicate_seq", "")
        seen.add(frame.seq)
        return None

    def _fresh(self, frame: HybridFrame, now_us: int) -> Refusal | None:
        return Refusal("stale", "") if frame.t_i < now_us - self.config.max_age_ms * 1000 else None

    def _of_a_mode(self, frame: HybridFrame, now_us: int) -> Refusal | None:
        """A frame of a mode that sends, carrying only that mode's channels."""
        sent_by = MODES.get(frame.fusion)
        if sent_by is None or not sent_by.sends:
            sending = ", ".join(name for name, m in MODES.items() if m.sends)
            return Refusal("fusion_kind", f"{frame.sender} sends frames of fusion {frame.fusion!r}, which is no "
                                          f"mode that sends ({sending}): not using them")
        why = sent_by.malformed(frame)
        return Refusal("fusion_kind", f"{frame.sender}: {why}: not using such frames") if why else None

    def _of_this_mode(self, frame: HybridFrame, now_us: int) -> Refusal | None:
        if not self.mode.sends or frame.fusion == self.mode.name:  # (a vehicle fusing nothing takes any in)
            return None
        return Refusal("fusion_mismatch", f"{frame.sender} sends {frame.fusion} frames but this vehicle fuses "
                                          f"{self.mode.name}: not using them")

    def _usable(self, frame: HybridFrame, now_us: int) -> Refusal | None:
        if self.fuser is None or frame.fusion != self.mode.name:
            return None
        return self.fuser.refusal(frame)

    def _count(self, frame: HybridFrame, item: Arrival, sizes: dict, decoded_us: int) -> None:
        """A frame taken in, on the wire ledger."""
        self.wire.received += 1
        self.wire.bytes_received += len(item.payload)
        sender = self.wire.sender(frame.sender)
        sender.received += 1
        sender.arrivals.append((frame.seq, item.wall_us, decoded_us))
        sender.bytes_received += len(item.payload)
        self.wire.message_bytes.append(len(item.payload))
        for name, size in sizes.items():
            self.wire.bytes_by_channel[name] += size

    def newest_usable(self, t_v: int) -> list[Held]:
        """Each unit's newest frame that has arrived by ``t_v`` and is not too old, in the units'
        order (their ids); older ones are let go. Each unit is synchronised to ``t_v`` on its own."""
        oldest = t_v - self.config.max_age_ms * 1000
        usable = sorted((h for h in self.held if h.arrival_us <= t_v and oldest <= h.frame.t_i <= t_v),
                        key=lambda h: h.frame.t_i)
        newest: dict[str, Held] = {}
        for h in usable:  # also the lanes of frames a newer one supersedes
            if not h.lanes_taken:
                self.lanes.take_in(h.frame)
                h.lanes_taken = True
            newest[h.frame.sender] = h
        if newest:
            kept = set(map(id, newest.values()))
            self.held = [h for h in self.held if id(h) in kept or h.arrival_us > t_v]
        return [newest[s] for s in sorted(newest)]

    def forget(self) -> None:
        """Let go of everything held: what a vanished infrastructure sent is not used."""
        self.held.clear()
        self.lanes.forget()

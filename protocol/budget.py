"""Fitting a frame into a byte budget, by priority.

univ2x: the whole frame at the finest step of PRECISION_LADDER that fits (queries float32,
float16, int8 with a scale per row; the occupancy map float32, float16, uint8): a query at int8
decodes almost as well as at float32, a cut one not at all. When not even the coarsest step fits
whole, at that step: first without the agents' query flow (the vehicle then moves reference
points along the velocity the queries decode to, without updating the queries); then agents,
highest score first; then lanes, in the order given; the occupancy map only with every query sent.
Channels say how they are cut (``protocol.messages.Channel``): those with precision steps (the
univ2x channels above) go as just said, after every other one; of the others, in the order of
``priority`` (the frame's fusion mode's channels), a row channel's rows go highest score first
(late fusion's boxes) and a whole channel whole or not at all (early fusion's map or cloud, feature
fusion's BEV map: a detector reads either as a whole). A channel gets bytes only once every
channel above it is sent whole. Sizes are those of the exact encoding,
found by binary search: O(log n) encodings per channel.

Map elements are static for a roadside unit, and a vehicle holds what it was sent
(``vehicle_node.lane_cache``). Under a budget, ``LaneSchedule`` orders a frame's lanes by when
each was last sent; those sent within ``LANE_REFRESH_S`` are held by the receivers and are the
last rows, which ``select`` sends only with room to spare after the map (the longest unsent
first), so that every element still goes out again well within a receiver's hold. "The whole
frame" above is the frame without them.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from protocol.codec import Encoded, encode
from protocol.messages import (CHANNEL_TYPES, CHANNELS, PRECISIONS, QUERY_PRECISIONS, ROWS, HybridFrame,
                               OccupancyChannel, RowChannel)

LANE_REFRESH_S = 5.0   # under a budget, an element sent this recently is one the receivers hold
BURST_SLOTS = 2.0      # a token bucket this many publish slots' worth of bytes deep
# (query, occupancy) precisions, finest first: the map shrinks first, being the cheaper to coarsen
PRECISION_LADDER = (("float32", "float32"), ("float32", "float16"), ("float32", "uint8"), ("float16", "uint8"),
                    ("int8", "uint8"))


ROWS_SENT = tuple(name for name, cls in CHANNEL_TYPES.items() if cls.SENT == ROWS)   # the channels sent by rows
GRADED = tuple(name for name, cls in CHANNEL_TYPES.items() if cls.PRECISIONS)  # sent along PRECISION_LADDER
# what select cuts: rows of the row channels; 1 where a part goes whole (a whole channel, the
# agents' query flow)
CUT = (*CHANNELS, "flow")


@dataclass(frozen=True, kw_only=True)
class Selection:
    """What :func:`select` sent of a frame, and what it cut, by channel (``ROWS_SENT``, ``CUT``)."""

    frame: HybridFrame | None  # None when not even the header fits
    encoded: Encoded | None
    sent: dict[str, int]
    cut: dict[str, int]
    occupancy_precision: str | None = None  # one of PRECISIONS; None when the map was cut or absent
    query_precision: str | None = None  # one of QUERY_PRECISIONS, that of the queries sent
    lanes_refreshed: int = 0  # lanes sent of those the receivers held (counted in sent["lanes"] too)


def _by_channel(names: tuple[str, ...], **counts: int | bool) -> dict[str, int]:
    return {name: int(counts.get(name, 0)) for name in names}


def select(frame: HybridFrame, budget_bytes: int | None, lanes_held: int = 0, refresh_bytes: int | None = None,
           burst_bytes: int | None = None, priority: tuple[str, ...] = CHANNELS) -> Selection:
    """The most of ``frame`` whose encoding fits ``budget_bytes``, as the module says; None sends it as is.

    Under a budget, the agents sent are sorted by descending score, a channel left with no rows
    is sent as absent rather than empty, and the last ``lanes_held`` lanes of the frame are those
    the receivers hold (``LaneSchedule.arrange``): not cut when they do not fit, and sent only
    while the frame stays within ``refresh_bytes``. ``burst_bytes`` (at least the budget; what a
    token bucket holds, ``ByteBudget``) may be spent on what the coarsest step sends, never on a
    finer precision: saved bytes go to sending more, not finer.
    """
    agents, lanes, occupancy = frame.agents, frame.lanes, frame.occupancy
    agents_total, lanes_total = _rows(agents), _rows(lanes)
    if budget_bytes is None:
        precision = None if occupancy is None else occupancy.precision
        queries = agents or lanes
        return Selection(frame=frame, encoded=encode(frame), cut=_by_channel(CUT),
                         sent=_by_channel(ROWS_SENT, **{name: channel.rows for name, channel in frame.channels().items()
                                                        if channel.SENT == ROWS}),
                         occupancy_precision=precision,
                         query_precision=queries.query_precision if queries is not None else None)

    burst_bytes = budget_bytes if burst_bytes is None else max(burst_bytes, budget_bytes)
    refresh_bytes = burst_bytes if refresh_bytes is None else min(refresh_bytes, burst_bytes)
    kept = replace(frame, **dict.fromkeys(CHANNELS))
    encoded = encode(kept)
    lanes_due = lanes_total - lanes_held
    carried = frame.channels()
    if encoded.total > burst_bytes:
        rows_due = {"agents": agents_total, "lanes": lanes_due}
        return Selection(frame=None, encoded=None, sent=_by_channel(ROWS_SENT),
                         cut=_by_channel(CUT, **{name: rows_due.get(name, _rows(channel)) if channel.SENT == ROWS
                                                 else 1 for name, channel in carried.items()}))
    # the channels without precision steps, in the order of priority, before the graded ones
    ungraded_sent, ungraded_cut = {}, {}
    for name in (name for name in priority if name in carried and name not in GRADED):
        channel = carried[name]
        if channel.SENT == ROWS:
            by_score = channel.take(np.argsort(-channel.scores, kind="stable")) if hasattr(channel, "scores") \
                else channel
            ungraded_sent[name], kept, encoded = _fill(kept, encoded, name, by_score, burst_bytes)
            ungraded_cut[name] = channel.rows - ungraded_sent[name]
            continue
        whole = replace(kept, **{name: channel})
        whole_encoded = encode(whole)
        ungraded_cut[name] = whole_encoded.total > burst_bytes
        if not ungraded_cut[name]:
            kept, encoded = whole, whole_encoded

    by_score = None if agents is None else agents.take(np.argsort(-agents.scores, kind="stable"))
    sent = _graded(kept, encoded, by_score, lanes, lanes_due, occupancy, budget_bytes, burst_bytes, refresh_bytes)
    kept, encoded, agents_sent, lanes_sent, query_precision, precision = sent
    return Selection(frame=kept, encoded=encoded,
                     sent=_by_channel(ROWS_SENT, **ungraded_sent, agents=agents_sent, lanes=lanes_sent),
                     cut=_by_channel(CUT, **ungraded_cut, agents=agents_total - agents_sent,
                                     flow=agents_sent > 0 and agents.has_flow and not kept.agents.has_flow,
                                     lanes=max(lanes_due - lanes_sent, 0),
                                     occupancy=occupancy is not None and precision is None),
                     occupancy_precision=precision,
                     query_precision=query_precision if agents_sent or lanes_sent else None,
                     lanes_refreshed=max(lanes_sent - lanes_due, 0))


def _graded(kept: HybridFrame, encoded: Encoded, agents: RowChannel | None, lanes: RowChannel | None, lanes_due: int,
            occupancy: OccupancyChannel | None, budget_bytes: int, burst_bytes: int, refresh_bytes: int) -> tuple:
    """The whole univ2x frame (its first ``lanes_due`` lanes) at the finest precisions that fit
    (within the budget; the coarsest, within the burst), then the other lanes as they fit;
    failing that, at the coarsest, by priority. Returns (frame, encoding, agents sent, lanes sent,
    query and occupancy precision)."""
    agents, lanes = (channel if _rows(channel) else None for channel in (agents, lanes))  # empty goes absent
    own = (agents or lanes).query_precision if (agents or lanes) is not None else QUERY_PRECISIONS[0]
    own_map = occupancy.precision if occupancy is not None else PRECISIONS[0]
    ladder = [(q, o) for q, o in PRECISION_LADDER  # never finer than the frame came
              if QUERY_PRECISIONS.index(q) >= QUERY_PRECISIONS.index(own)
              and PRECISIONS.index(o) >= PRECISIONS.index(own_map)]

    def with_held_lanes(frame: HybridFrame, frame_encoded: Encoded, precision: str, due_sent: int) -> tuple:
        if lanes is None or due_sent < lanes_due or frame_encoded.total > refresh_bytes:
            return due_sent, frame, frame_encoded
        return _fill(frame, frame_encoded, "lanes", lanes.quantised(precision), refresh_bytes, lanes_due)

    flowless = agents.without_flow() if agents is not None else None
    # at the coarsest step, the query flow is the first to go
    steps = [(q, o, agents, budget_bytes) for q, o in ladder[:-1]] + [(*ladder[-1], agents, burst_bytes)] + \
        [(*ladder[-1], flowless, burst_bytes)] * (agents is not None and agents.has_flow)
    for query_precision, occupancy_precision, sent_agents, limit in steps:
        due = lanes.take(slice(lanes_due)) if lanes is not None and lanes_due else None
        whole = replace(kept, agents=sent_agents, lanes=due, occupancy=occupancy).quantised(query_precision,
                                                                                            occupancy_precision)
        whole_encoded = encode(whole)
        if whole_encoded.total <= limit:
            lanes_sent, whole, whole_encoded = with_held_lanes(whole, whole_encoded, query_precision, lanes_due)
            return (whole, whole_encoded, _rows(agents), lanes_sent, query_precision,
                    occupancy_precision if occupancy is not None else None)
    query_precision, occupancy_precision = ladder[-1]
    agents, agents_sent, lanes_sent = flowless, 0, 0
    if agents is not None:
        agents_sent, kept, encoded = _fill(kept, encoded, "agents", agents.quantised(query_precision), burst_bytes)
    if agents_sent == _rows(agents) and lanes is not None:
        lanes_sent, kept, encoded = _fill(kept, encoded, "lanes",
                                          lanes.take(slice(lanes_due)).quantised(query_precision), burst_bytes)
        # (with every query due sent, the whole frame at the coarsest level did not fit: the map is cut)
        lanes_sent, kept, encoded = with_held_lanes(kept, encoded, query_precision, lanes_sent)
    return kept, encoded, agents_sent, lanes_sent, query_precision, None


def _fill(frame: HybridFrame, encoded: Encoded, name: str, channel: RowChannel,
          budget_bytes: int, fitted: int = 0) -> tuple[int, HybridFrame, Encoded]:
    """The most leading rows of ``channel`` that, set as ``name`` of ``frame``, still fit; with the frame and encoding.

    ``frame`` (encoded as ``encoded``) must fit, holding the first ``fitted`` rows as ``name``.
    The encoded size grows with the row count, which is what makes a binary search over it exact.
    """
    best = (fitted, frame, encoded)
    low, high = fitted, _rows(channel)  # low rows fit; more than high do not
    probe = high  # all rows first: under a budget that holds them, one encoding is enough
    while low < high:
        candidate = replace(frame, **{name: channel.take(slice(probe))})
        candidate_encoded = encode(candidate)
        if candidate_encoded.total <= budget_bytes:
            low, best = probe, (probe, candidate, candidate_encoded)
        else:
            high = probe - 1
        probe = (low + high + 1) // 2
    return best


def _rows(channel: RowChannel | None) -> int:
    return 0 if channel is None else channel.rows


@dataclass
class LaneSchedule:
    """When each map element (``LaneChannel.element_ids``) was last sent, by capture time."""

    refresh_s: float = LANE_REFRESH_S
    last_sent_us: dict[int, int] = field(default_factory=dict)

    def arrange(self, frame: HybridFrame) -> tuple[HybridFrame, int]:
        """The frame with its lanes the longest unsent first, and how many of them, the last, the
        receivers hold (sent within ``refresh_s`` of the frame's capture)."""
        if frame.lanes is None:
            return frame, 0
        last = np.array([self.last_sent_us.get(int(i), np.iinfo(np.int64).min) for i in frame.lanes.element_ids])
        order = np.argsort(last, kind="stable")
        held = int((last >= frame.t_i - self.refresh_s * 1e6).sum())
        return replace(frame, lanes=frame.lanes.take(order)), held

    def sent(self, frame: HybridFrame | None) -> None:
        if frame is not None and frame.lanes is not None:
            self.last_sent_us.update(dict.fromkeys(frame.lanes.element_ids.tolist(), frame.t_i))


@dataclass
class ByteBudget:
    """``--budget-bps`` as a token bucket: every publish slot adds ``per_slot`` bytes (B / hz),
    up to ``burst_slots`` slots' worth; a frame may spend what there is. It starts with one slot's
    worth, so that the bytes sent by any slot are never more than the slots so far were given: a
    busy frame (more agents) borrows from quiet ones, never from the future. Refreshes of what the
    receivers hold (``refresh``) spend only what the next slot would otherwise overflow."""

    per_slot: int
    burst_slots: float = BURST_SLOTS
    tokens: float = field(init=False)
    slot: int | None = field(init=False, default=None)

    def __post_init__(self):
        self.tokens = float(self.per_slot)

    def at_slot(self, slot: int) -> dict[str, int]:
        """``select``'s budget, burst and refresh bytes for a frame in ``slot``, after the slots since the last."""
        if self.slot is not None:
            self.tokens = min(self.tokens + (slot - self.slot) * self.per_slot, self.burst_slots * self.per_slot)
        self.slot = slot
        return {"budget_bytes": int(min(self.tokens, self.per_slot)), "burst_bytes": int(self.tokens),
                "refresh_bytes": int(self.tokens + self.per_slot - self.burst_slots * self.per_slot)}

    def spend(self, nbytes: int) -> None:
        self.tokens -= nbytes

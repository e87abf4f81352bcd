"""Fitting a frame into a byte budget, by priority.

univ2x: the whole frame at the finest step of PRECISION_LADDER that fits (queries float32,
float16, int8 with a scale per row; the occupancy map float32, float16, uint8): a query at int8
decodes almost as well as at float32, a cut one not at all. When not even the coarsest step fits
whole, at that step: agents first, highest score first; then lanes, in the order given; the
occupancy map only with every query sent. late: boxes, highest score first. early: the feature
map whole or not at all (it crosses the wire as it is). A channel gets bytes only once every
channel above it is sent whole. Sizes are those of the exact encoding, found by binary search:
O(log n) encodings per channel.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from protocol.codec import Encoded, encode
from protocol.messages import PRECISIONS, QUERY_PRECISIONS, HybridFrame, OccupancyChannel, RowChannel

# (query, occupancy) precisions, finest first: the map shrinks first, being the cheaper to coarsen
PRECISION_LADDER = (("float32", "float32"), ("float32", "float16"), ("float32", "uint8"), ("float16", "uint8"),
                    ("int8", "uint8"))


@dataclass(frozen=True)
class Selection:
    """What :func:`select` sent of a frame, and what it cut."""

    frame: HybridFrame | None  # None when not even the header fits
    encoded: Encoded | None
    agents_sent: int
    agents_cut: int
    lanes_sent: int
    lanes_cut: int
    occupancy_precision: str | None  # one of PRECISIONS; None when the map was cut or absent
    occupancy_cut: bool
    boxes_sent: int = 0
    boxes_cut: int = 0
    features_cut: bool = False
    query_precision: str | None = None  # one of QUERY_PRECISIONS, that of the queries sent


def select(frame: HybridFrame, budget_bytes: int | None) -> Selection:
    """The most of ``frame`` whose encoding fits ``budget_bytes``, as the module says; None sends it as is.

    Under a budget, the agents sent are sorted by descending score, and a channel left with no rows
    is sent as absent rather than empty.
    """
    agents, lanes, occupancy = frame.agents, frame.lanes, frame.occupancy
    agents_total, lanes_total, boxes_total = _rows(agents), _rows(lanes), _rows(frame.boxes)
    if budget_bytes is None:
        precision = None if occupancy is None else occupancy.precision
        queries = agents or lanes
        return Selection(frame, encode(frame), agents_total, 0, lanes_total, 0, precision, False, boxes_total,
                         query_precision=queries.query_precision if queries is not None else None)

    kept = replace(frame, agents=None, lanes=None, occupancy=None, boxes=None, features=None)
    encoded = encode(kept)
    if encoded.total > budget_bytes:
        return Selection(None, None, 0, agents_total, 0, lanes_total, None, occupancy is not None,
                         0, boxes_total, frame.features is not None)
    boxes_sent = 0
    if frame.boxes is not None:
        by_score = frame.boxes.take(np.argsort(-frame.boxes.scores, kind="stable"))
        boxes_sent, kept, encoded = _fill(kept, encoded, "boxes", by_score, budget_bytes)
    features_cut = frame.features is not None
    if features_cut:
        whole = replace(kept, features=frame.features)
        whole_encoded = encode(whole)
        if whole_encoded.total <= budget_bytes:
            kept, encoded, features_cut = whole, whole_encoded, False

    by_score = None if agents is None else agents.take(np.argsort(-agents.scores, kind="stable"))
    sent = _univ2x(kept, encoded, by_score, lanes, occupancy, budget_bytes)
    kept, encoded, agents_sent, lanes_sent, query_precision, precision = sent
    return Selection(kept, encoded, agents_sent, agents_total - agents_sent, lanes_sent, lanes_total - lanes_sent,
                     precision, occupancy is not None and precision is None, boxes_sent, boxes_total - boxes_sent,
                     features_cut, query_precision if agents_sent or lanes_sent else None)


def _univ2x(kept: HybridFrame, encoded: Encoded, agents: RowChannel | None, lanes: RowChannel | None,
            occupancy: OccupancyChannel | None, budget_bytes: int) -> tuple:
    """The whole univ2x frame at the finest precisions that fit; failing that, at the coarsest,
    by priority. Returns (frame, encoding, agents sent, lanes sent, query and occupancy precision)."""
    agents, lanes = (channel if _rows(channel) else None for channel in (agents, lanes))  # empty goes absent
    p0, p1 = (occupancy.probability(), occupancy.flow()) if occupancy is not None else (None, None)
    own = (agents or lanes).query_precision if (agents or lanes) is not None else QUERY_PRECISIONS[0]
    own_map = occupancy.precision if occupancy is not None else PRECISIONS[0]
    ladder = [(q, o) for q, o in PRECISION_LADDER  # never finer than the frame came
              if QUERY_PRECISIONS.index(q) >= QUERY_PRECISIONS.index(own) and PRECISIONS.index(o) >= PRECISIONS.index(own_map)]
    for query_precision, occupancy_precision in ladder:
        whole = replace(kept, agents=agents.quantised(query_precision) if agents is not None else None,
                        lanes=lanes.quantised(query_precision) if lanes is not None else None,
                        occupancy=OccupancyChannel.quantised(p0, p1, occupancy_precision) if p0 is not None else None)
        whole_encoded = encode(whole)
        if whole_encoded.total <= budget_bytes:
            return (whole, whole_encoded, _rows(agents), _rows(lanes), query_precision,
                    occupancy_precision if p0 is not None else None)
    query_precision, occupancy_precision = ladder[-1]
    agents_sent = lanes_sent = 0
    if agents is not None:
        agents_sent, kept, encoded = _fill(kept, encoded, "agents", agents.quantised(query_precision), budget_bytes)
    if agents_sent == _rows(agents) and lanes is not None:
        lanes_sent, kept, encoded = _fill(kept, encoded, "lanes", lanes.quantised(query_precision), budget_bytes)
    # (with every query sent, the whole frame at the coarsest level did not fit: the map is cut)
    return kept, encoded, agents_sent, lanes_sent, query_precision, None


def _fill(frame: HybridFrame, encoded: Encoded, name: str, channel: RowChannel,
          budget_bytes: int) -> tuple[int, HybridFrame, Encoded]:
    """The most leading rows of ``channel`` that, set as ``name`` of ``frame``, still fit; with the frame and encoding.

    ``frame`` (encoded as ``encoded``) must fit. The encoded size grows with the row count, which
    is what makes a binary search over it exact.
    """
    best = (0, frame, encoded)
    low, high = 0, _rows(channel)  # low rows fit; more than high do not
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

"""Fitting a frame into a byte budget, by priority.

univ2x: agents first, highest score first; then lanes, in the order given; then the occupancy map
at the highest precision that fits. late: boxes, highest score first. early: the feature map whole
or not at all (it crosses the wire as it is). A channel gets bytes only once every channel above it
is sent whole. Sizes are those of the exact encoding, found by binary search: O(log n) encodings
per channel.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from protocol.codec import Encoded, encode
from protocol.messages import PRECISIONS, HybridFrame, OccupancyChannel, RowChannel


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


def select(frame: HybridFrame, budget_bytes: int | None) -> Selection:
    """The most of ``frame`` (at full precision) whose encoding fits ``budget_bytes``; None sends it as is.

    Under a budget, the agents sent are sorted by descending score, and a channel left with no rows
    is sent as absent rather than empty.
    """
    agents, lanes, occupancy = frame.agents, frame.lanes, frame.occupancy
    agents_total, lanes_total, boxes_total = _rows(agents), _rows(lanes), _rows(frame.boxes)
    if budget_bytes is None:
        precision = None if occupancy is None else occupancy.precision
        return Selection(frame, encode(frame), agents_total, 0, lanes_total, 0, precision, False, boxes_total)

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

    agents_sent = lanes_sent = 0
    precision = None
    if agents is not None:
        by_score = agents.take(np.argsort(-agents.scores, kind="stable"))
        agents_sent, kept, encoded = _fill(kept, encoded, "agents", by_score, budget_bytes)
    if agents_sent == agents_total and lanes is not None:
        lanes_sent, kept, encoded = _fill(kept, encoded, "lanes", lanes, budget_bytes)
    if lanes_sent == lanes_total and agents_sent == agents_total and occupancy is not None:
        p0, p1 = occupancy.probability(), occupancy.flow()
        for candidate_precision in PRECISIONS:
            candidate = replace(kept, occupancy=OccupancyChannel.quantised(p0, p1, candidate_precision))
            candidate_encoded = encode(candidate)
            if candidate_encoded.total <= budget_bytes:
                kept, encoded, precision = candidate, candidate_encoded, candidate_precision
                break
    return Selection(kept, encoded, agents_sent, agents_total - agents_sent, lanes_sent, lanes_total - lanes_sent,
                     precision, occupancy is not None and precision is None, boxes_sent, boxes_total - boxes_sent,
                     features_cut)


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

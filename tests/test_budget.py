"""The byte budget: agents by score, then lanes, then occupancy at the highest precision that fits."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from protocol.budget import select
from protocol.codec import decode, encode
from protocol.messages import PRECISIONS, AgentChannel, OccupancyChannel
from test_codec import assert_same, make_frame

FRAME = make_frame()  # 100 agents, 50 lanes, float32 occupancy


def leading(channel, rows):
    """The channel cut to ``rows`` (a count, or indices)."""
    index = slice(rows) if isinstance(rows, int) else rows
    return type(channel)(**{name: getattr(channel, name)[index] for name in channel.ARRAYS})


BY_SCORE = leading(FRAME.agents, np.argsort(-FRAME.agents.scores, kind="stable"))


def top_agents(count: int) -> AgentChannel:
    return leading(BY_SCORE, count)


def occupancy_rank(selection) -> int:
    """0 when cut, else higher for a higher precision."""
    precision = selection.occupancy_precision
    return 0 if precision is None else len(PRECISIONS) - PRECISIONS.index(precision)


def assert_consistent(selection, budget: int) -> None:
    """Within budget, counts that add up, an encoding of the frame sent, lower priorities only after higher ones."""
    assert selection.agents_sent + selection.agents_cut == 100
    assert selection.lanes_sent + selection.lanes_cut == 50
    assert selection.occupancy_cut == (selection.occupancy_precision is None)
    if selection.frame is None:
        assert selection.encoded is None and selection.agents_sent == selection.lanes_sent == 0
        return
    assert selection.encoded.total <= budget
    received, channel_bytes = decode(selection.encoded.payload)
    assert_same(selection.frame, received)
    assert channel_bytes == selection.encoded.channel_bytes
    if selection.lanes_sent:
        assert selection.agents_cut == 0
    if not selection.occupancy_cut:
        assert selection.agents_cut == selection.lanes_cut == 0


def test_no_budget_sends_everything_as_is():
    selection = select(FRAME, None)
    assert selection.frame is FRAME and selection.encoded.payload == encode(FRAME).payload
    assert (selection.agents_sent, selection.agents_cut, selection.lanes_sent, selection.lanes_cut) == (100, 0, 50, 0)
    assert selection.occupancy_precision == "float32" and not selection.occupancy_cut


@pytest.mark.parametrize("budget", [0, -1, encode(replace(FRAME, agents=None, lanes=None, occupancy=None)).total - 1])
def test_a_budget_below_the_header_sends_nothing(budget):
    selection = select(FRAME, budget)
    assert selection.frame is None and selection.encoded is None
    assert (selection.agents_cut, selection.lanes_cut, selection.occupancy_cut) == (100, 50, True)
    assert_consistent(selection, budget)


def test_a_budget_of_just_the_header_sends_it_with_every_channel_absent():
    header = encode(replace(FRAME, agents=None, lanes=None, occupancy=None))
    selection = select(FRAME, header.total)
    assert selection.encoded.payload == header.payload
    assert selection.frame.agents is selection.frame.lanes is selection.frame.occupancy is None


def test_a_budget_for_half_the_agents_sends_the_highest_scored_half_in_score_order():
    budget = encode(replace(FRAME, agents=top_agents(50), lanes=None, occupancy=None)).total
    for slack in (0, 1, 500):  # one agent more takes over 1 kB
        selection = select(FRAME, budget + slack)
        assert (selection.agents_sent, selection.agents_cut, selection.lanes_sent) == (50, 50, 0)
        assert_same(top_agents(50), selection.frame.agents)
        assert np.all(np.diff(selection.frame.agents.scores) <= 0)
        assert_consistent(selection, budget + slack)
    assert select(FRAME, budget - 1).agents_sent == 49


def test_what_is_sent_grows_with_the_budget_and_is_the_most_that_fits():
    full = encode(FRAME).total
    previous = None
    for budget in np.linspace(0, full, 41).astype(int).tolist():
        selection = select(FRAME, budget)
        assert_consistent(selection, budget)
        sent = (selection.agents_sent, selection.lanes_sent, occupancy_rank(selection))
        assert previous is None or all(now >= before for now, before in zip(sent, previous))
        previous = sent
        if selection.frame is not None and 0 < selection.agents_cut:  # one agent more would not have fit
            assert encode(replace(selection.frame, agents=top_agents(selection.agents_sent + 1))).total > budget
        if selection.frame is not None and selection.agents_cut == 0 < selection.lanes_cut:
            lanes = leading(FRAME.lanes, selection.lanes_sent + 1)
            assert encode(replace(selection.frame, lanes=lanes)).total > budget
    assert previous == (100, 50, len(PRECISIONS))


def test_occupancy_degrades_from_float32_to_float16_to_uint8_then_is_cut():
    p0, p1 = FRAME.occupancy.probability(), FRAME.occupancy.flow()
    needed = {precision: encode(replace(FRAME, agents=top_agents(100), occupancy=OccupancyChannel.quantised(
        p0, p1, precision))).total for precision in PRECISIONS}
    assert needed["float32"] > needed["float16"] > needed["uint8"]
    for budget, expected in [(needed["float32"], "float32"), (needed["float32"] - 1, "float16"),
                             (needed["float16"] - 1, "uint8"), (needed["uint8"] - 1, None)]:
        selection = select(FRAME, budget)
        assert selection.occupancy_precision == expected
        assert (selection.agents_sent, selection.lanes_sent) == (100, 50)
        if expected:
            assert selection.encoded.total == needed[expected]
        assert_consistent(selection, budget)


def test_a_channel_left_without_rows_is_sent_absent():
    empty = make_frame(agents=0, lanes=0, channels=("agents", "lanes"))
    selection = select(empty, 10**6)
    assert selection.frame.agents is None and selection.frame.lanes is None
    assert selection.encoded.channel_bytes["agents"] == selection.encoded.channel_bytes["lanes"] == 0


def test_late_fusion_boxes_are_kept_by_score_under_the_budget():
    frame = make_frame(agents=40, channels=("boxes",))
    full = select(frame, None)
    half = select(frame, full.encoded.total // 2)
    assert 0 < half.boxes_sent < 40 and half.boxes_sent + half.boxes_cut == 40
    assert half.encoded.total <= full.encoded.total // 2
    kept = half.frame.boxes.scores
    assert np.all(np.diff(kept) <= 0) and kept.min() >= np.sort(frame.boxes.scores)[-half.boxes_sent]


def test_the_early_fusion_map_travels_whole_or_not_at_all():
    frame = make_frame(channels=("features",))
    full = select(frame, None)
    assert select(frame, full.encoded.total).frame.features is not None
    short = select(frame, full.encoded.total - 1)
    assert short.features_cut and short.frame.features is None and short.encoded.channel_bytes["features"] == 0

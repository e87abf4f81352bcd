"""The byte budget: the whole frame at the finest precisions that fit; failing that, at the
coarsest, agents by score, then lanes, then occupancy."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from infra_node.cli import parse
from protocol.budget import BURST_SLOTS, PRECISION_LADDER, ROWS_SENT, ByteBudget, LaneSchedule, select
from protocol.codec import decode, encode
from protocol.messages import PRECISIONS, QUERY_PRECISIONS, AgentChannel, HybridFrame, OccupancyChannel
from test_codec import assert_same, make_frame

FRAME = make_frame()  # 100 agents, 50 lanes, float32 occupancy


def leading(channel, rows):
    """The channel cut to ``rows`` (a count, or indices)."""
    return channel.take(slice(rows) if isinstance(rows, int) else rows)


BY_SCORE = leading(FRAME.agents, np.argsort(-FRAME.agents.scores, kind="stable"))
COARSEST = PRECISION_LADDER[-1]


def top_agents(count: int, precision: str = "float32") -> AgentChannel:
    return leading(BY_SCORE, count).quantised(precision)


def at(precisions: tuple[str, str], agents: int = 100) -> HybridFrame:
    """FRAME with its agents by score, every query and the map at these precisions."""
    p0, p1 = FRAME.occupancy.probability(), FRAME.occupancy.flow()
    return replace(FRAME, agents=top_agents(agents, precisions[0]), lanes=FRAME.lanes.quantised(precisions[0]),
                   occupancy=OccupancyChannel.quantised(p0, p1, precisions[1]))


def occupancy_rank(selection) -> int:
    """0 when cut, else higher for a higher precision."""
    precision = selection.occupancy_precision
    return 0 if precision is None else len(PRECISIONS) - PRECISIONS.index(precision)


def assert_consistent(selection, budget: int) -> None:
    """Within budget, counts that add up, an encoding of the frame sent, lower priorities only after higher ones."""
    assert selection.sent["agents"] + selection.cut["agents"] == 100
    assert selection.sent["lanes"] + selection.cut["lanes"] == 50
    assert selection.cut["occupancy"] == (selection.occupancy_precision is None)
    if selection.frame is None:
        assert selection.encoded is None and selection.sent["agents"] == selection.sent["lanes"] == 0
        return
    assert selection.encoded.total <= budget
    received, channel_bytes = decode(selection.encoded.payload)
    assert_same(selection.frame, received)
    assert channel_bytes == selection.encoded.channel_bytes
    if selection.sent["lanes"]:
        assert selection.cut["agents"] == 0
    if not selection.cut["occupancy"]:
        assert selection.cut["agents"] == selection.cut["lanes"] == 0


def test_no_budget_sends_everything_as_is():
    selection = select(FRAME, None)
    assert selection.frame is FRAME and selection.encoded.payload == encode(FRAME).payload
    assert selection.sent == {**dict.fromkeys(ROWS_SENT, 0), "agents": 100, "lanes": 50}
    assert not any(selection.cut.values())
    assert selection.occupancy_precision == "float32" and not selection.cut["occupancy"]


@pytest.mark.parametrize("budget", [0, -1, encode(replace(FRAME, agents=None, lanes=None, occupancy=None)).total - 1])
def test_a_budget_below_the_header_sends_nothing(budget):
    selection = select(FRAME, budget)
    assert selection.frame is None and selection.encoded is None
    assert (selection.cut["agents"], selection.cut["lanes"], selection.cut["occupancy"]) == (100, 50, True)
    assert_consistent(selection, budget)


def test_a_budget_of_just_the_header_sends_it_with_every_channel_absent():
    header = encode(replace(FRAME, agents=None, lanes=None, occupancy=None))
    selection = select(FRAME, header.total)
    assert selection.encoded.payload == header.payload
    assert selection.frame.agents is selection.frame.lanes is selection.frame.occupancy is None


def test_a_budget_for_half_the_agents_sends_the_highest_scored_half_in_score_order_at_the_coarsest():
    budget = encode(replace(FRAME, agents=top_agents(50, COARSEST[0]), lanes=None, occupancy=None)).total
    for slack in (0, 1, 200):  # one int8 agent more takes over 260 bytes
        selection = select(FRAME, budget + slack)
        assert (selection.sent["agents"], selection.cut["agents"], selection.sent["lanes"]) == (50, 50, 0)
        assert selection.query_precision == COARSEST[0]
        assert_same(top_agents(50, COARSEST[0]), selection.frame.agents)
        assert np.all(np.diff(selection.frame.agents.scores) <= 0)
        assert_consistent(selection, budget + slack)
    assert select(FRAME, budget - 1).sent["agents"] == 49


@pytest.mark.parametrize("step", range(len(PRECISION_LADDER)))
def test_the_whole_frame_goes_at_the_finest_precisions_that_fit(step):
    needed = encode(at(PRECISION_LADDER[step])).total
    assert step == 0 or needed < encode(at(PRECISION_LADDER[step - 1])).total
    selection = select(FRAME, needed)
    assert (selection.query_precision, selection.occupancy_precision) == PRECISION_LADDER[step]
    assert (selection.sent["agents"], selection.sent["lanes"], selection.cut["occupancy"]) == (100, 50, False)
    assert selection.encoded.total == needed
    assert_consistent(selection, needed)
    if step + 1 < len(PRECISION_LADDER):
        assert (select(FRAME, needed - 1).query_precision, select(FRAME, needed - 1).occupancy_precision) == \
            PRECISION_LADDER[step + 1]


def test_a_frame_sent_coarser_is_never_sent_finer():
    coarse = at(("float16", "uint8"))
    for budget in (10**7, None):
        assert (select(coarse, budget).query_precision, select(coarse, budget).occupancy_precision) == \
            ("float16", "uint8")


def test_what_is_sent_grows_with_the_budget_and_is_the_most_that_fits():
    full = encode(FRAME).total
    previous = None
    for budget in np.linspace(0, full, 41).astype(int).tolist():
        selection = select(FRAME, budget)
        assert_consistent(selection, budget)
        sent = (selection.sent["agents"], selection.sent["lanes"], occupancy_rank(selection) > 0,
                -QUERY_PRECISIONS.index(selection.query_precision or QUERY_PRECISIONS[-1]))
        assert previous is None or all(now >= before for now, before in zip(sent, previous))
        previous = sent
        if selection.frame is not None and 0 < selection.cut["agents"]:  # one agent more would not have fit
            more = top_agents(selection.sent["agents"] + 1, COARSEST[0])
            assert encode(replace(selection.frame, agents=more)).total > budget
        if selection.frame is not None and selection.cut["agents"] == 0 < selection.cut["lanes"]:
            lanes = leading(FRAME.lanes, selection.sent["lanes"] + 1).quantised(COARSEST[0])
            assert encode(replace(selection.frame, lanes=lanes)).total > budget
    assert previous == (100, 50, True, 0)


def test_a_channel_left_without_rows_is_sent_absent():
    empty = make_frame(agents=0, lanes=0, channels=("agents", "lanes"))
    selection = select(empty, 10**6)
    assert selection.frame.agents is None and selection.frame.lanes is None
    assert selection.encoded.channel_bytes["agents"] == selection.encoded.channel_bytes["lanes"] == 0


def test_late_fusion_boxes_are_kept_by_score_under_the_budget():
    frame = make_frame(agents=40, channels=("boxes",))
    full = select(frame, None)
    half = select(frame, full.encoded.total // 2)
    assert 0 < half.sent["boxes"] < 40 and half.sent["boxes"] + half.cut["boxes"] == 40
    assert half.encoded.total <= full.encoded.total // 2
    kept = half.frame.boxes.scores
    assert np.all(np.diff(kept) <= 0) and kept.min() >= np.sort(frame.boxes.scores)[-half.sent["boxes"]]


@pytest.mark.parametrize("channel", ["features", "points"])
def test_the_early_fusion_map_or_cloud_travels_whole_or_not_at_all(channel):
    frame = make_frame(channels=(channel,))
    full = select(frame, None)
    whole = select(frame, full.encoded.total)
    assert getattr(whole.frame, channel) is not None and not whole.cut[channel]
    short = select(frame, full.encoded.total - 1)
    assert short.cut[channel] and getattr(short.frame, channel) is None and short.encoded.channel_bytes[channel] == 0
    assert select(frame, 0).cut[channel] == 1   # not even the header: counted cut too


# --- map elements the receivers hold, and the query flow ------------------------------------------
def with_flow(frame: HybridFrame) -> HybridFrame:
    flow = np.random.default_rng(5).standard_normal(frame.agents.queries.shape).astype(np.float32)
    return replace(frame, agents=replace(frame.agents, flow=flow))


def test_held_lanes_go_after_the_map_and_are_never_counted_cut():
    held = 30  # the last 30 of the 50 lanes
    due_only = replace(at(COARSEST), lanes=leading(FRAME.lanes, 20).quantised(COARSEST[0]))
    budget = encode(due_only).total
    selection = select(FRAME, budget, lanes_held=held)
    assert (selection.sent["agents"], selection.sent["lanes"], selection.cut["lanes"]) == (100, 20, 0)
    assert not selection.cut["occupancy"] and selection.lanes_refreshed == 0
    # room for a few more: the first held lanes in the order given
    roomy = select(FRAME, budget + 3 * 300, lanes_held=held)
    assert roomy.lanes_refreshed == roomy.sent["lanes"] - 20 >= 2 and roomy.cut["lanes"] == 0
    assert_same(leading(FRAME.lanes, roomy.sent["lanes"]).quantised(COARSEST[0]), roomy.frame.lanes)
    assert select(FRAME, budget - 1, lanes_held=held).cut["occupancy"]  # what is due comes before the map
    # every lane held: the whole frame of agents and map fits at the finest precision that takes it
    finest = replace(FRAME, lanes=None)
    assert select(FRAME, encode(finest).total, lanes_held=50).query_precision == "float32"


def test_at_the_coarsest_the_query_flow_goes_before_any_agent_or_the_map():
    frame = with_flow(FRAME)
    coarsest = replace(at(COARSEST), agents=leading(frame.agents, np.argsort(-frame.agents.scores, kind="stable"))
                       .quantised(COARSEST[0]))
    with_it = select(frame, encode(coarsest).total)
    assert not with_it.cut["flow"] and with_it.frame.agents.flow is not None
    flowless = replace(coarsest, agents=replace(coarsest.agents, flow=None, flow_scales=None))
    without = select(frame, encode(coarsest).total - 1)
    assert without.cut["flow"] and without.frame.agents.flow is None
    assert (without.sent["agents"], without.sent["lanes"], without.cut["occupancy"]) == (100, 50, False)
    assert without.encoded.total == encode(flowless).total
    assert not select(FRAME, 10**4).cut["flow"]  # a frame that had no flow loses none


def test_the_lane_schedule_puts_the_longest_unsent_first_and_holds_what_went_out_recently():
    schedule = LaneSchedule(refresh_s=5.0)
    frame = replace(FRAME, t_i=10_000_000)
    arranged, held = schedule.arrange(frame)
    assert held == 0 and same_ids(arranged, frame.lanes.element_ids)
    schedule.sent(replace(frame, lanes=leading(frame.lanes, 20)))          # 20 went out at 10 s
    later = replace(frame, t_i=12_000_000)
    arranged, held = schedule.arrange(later)
    assert held == 20
    assert set(arranged.lanes.element_ids[-20:].tolist()) == set(frame.lanes.element_ids[:20].tolist())
    schedule.sent(replace(later, lanes=leading(arranged.lanes, 40)))        # 30 never sent, then 10 of the held
    _, held = schedule.arrange(replace(frame, t_i=15_500_000))             # the first 10 are 5.5 s old again
    assert held == 40
    _, held = schedule.arrange(replace(frame, t_i=17_500_000))
    assert held == 0


def same_ids(frame: HybridFrame, ids: np.ndarray) -> bool:
    return sorted(frame.lanes.element_ids.tolist()) == sorted(ids.tolist())


def test_the_budget_is_a_token_bucket_that_never_lends_from_the_future():
    bucket = ByteBudget(1000, burst_slots=2)
    assert bucket.at_slot(0) == {"budget_bytes": 1000, "burst_bytes": 1000, "refresh_bytes": 0}
    bucket.spend(400)
    # what slot 0 left carries over; refreshes get only what the bucket's depth would cut off
    assert bucket.at_slot(1) == {"budget_bytes": 1000, "burst_bytes": 1600, "refresh_bytes": 600}
    bucket.spend(1600)
    assert bucket.at_slot(2) == {"budget_bytes": 1000, "burst_bytes": 1000, "refresh_bytes": 0}
    bucket.spend(1000)
    assert bucket.at_slot(10) == {"budget_bytes": 1000, "burst_bytes": 2000, "refresh_bytes": 1000}
    # spending all it may, slot after slot: never more in all than the slots so far were given
    rng, spent, bucket = np.random.default_rng(0), 0, ByteBudget(1000, burst_slots=3)
    for slot in range(200):
        spent += (take := int(rng.uniform(0, 1) * bucket.at_slot(slot)["burst_bytes"]))
        bucket.spend(take)
        assert spent <= 1000 * (slot + 1)


def test_a_burst_below_one_slot_is_refused_on_the_command_line():
    with pytest.raises(SystemExit) as refused:
        parse(["--scene", "straight", "--budget-bps", "2e4", "--budget-burst", "0.5"])
    assert refused.value.code == 2
    assert parse(["--scene", "straight", "--budget-bps", "2e4"]).budget_burst == BURST_SLOTS

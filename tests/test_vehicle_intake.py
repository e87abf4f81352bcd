"""The vehicle's intake: frames that decode but should not be believed whole, a corpus of mutated
real frames (every one ends used or counted, and the vehicle goes on), and bounded buffers."""
from __future__ import annotations

import tracemalloc
from dataclasses import replace

import msgpack
import numpy as np
import pytest

from infra_node.producer import HybridProducer
from models.perception import PerceptionSource, build_perception
from protocol.codec import WireError, decode_channels, encode
from protocol.messages import AgentChannel, BoxChannel, HybridFrame, OccupancyChannel
from protocol.process import Timeline
from protocol.transport import hybrid_key
from scenarios.dataset import INFRASTRUCTURE
from scenarios.geometry import VEHICLE_GRID, yaw_transform
from scenarios.resolve import resolve_scene
from vehicle_node.inbox import Arrival, Inbox
from vehicle_node.config import VehicleConfig
from vehicle_node.intake import HELD_MAX, MAX_FUTURE_US, Intake
from models.free_space import FREE_SPACE_RANGE_M, SEEN_FREE_WEIGHT, down_weight_seen_free, seen_free
from vehicle_node.plausibility import COVERAGE_RANGE_M, POSE_SETTLE_FRAMES, FrameChecks

SCENE = "occluded-crossing"
POLE = yaw_transform(2661.7, 1718.4, 27.9, -0.8)


def frame(seq: int, t_s: float, refs, ids, pose=POLE) -> HybridFrame:
    refs = np.asarray(refs, np.float32).reshape(-1, 3)
    n = len(refs)
    agents = AgentChannel(np.zeros((n, 8), np.float32), refs, np.asarray(ids, np.int32),
                          np.full(n, 0.9, np.float32), np.zeros(n, np.uint8))
    return HybridFrame("rsu-0", seq, int(t_s * 1e6), pose, agents)


def test_agents_beyond_the_sensors_reach_or_moving_impossibly_fast_are_dropped_and_counted():
    checks = FrameChecks()
    first = checks.check(frame(0, 0.0, [[20, 0, 0], [COVERAGE_RANGE_M + 1, 0, 0], [30, 5, 0]], [1, 2, 3]))
    assert first.agents.track_ids.tolist() == [1, 3]
    # 0.5 s later: track 1 moved 5 m (10 m/s), track 3 jumped 60 m (120 m/s), track 4 is new
    later = checks.check(frame(1, 0.5, [[25, 0, 0], [30, 65, 0], [40, 0, 0]], [1, 3, 4]))
    assert later.agents.track_ids.tolist() == [1, 4]
    assert checks.counts["agents_outside_coverage"] == 1 and checks.counts["agents_impossible_speed"] == 1


def test_a_reordered_older_frame_is_checked_but_never_becomes_the_reference():
    checks = FrameChecks()
    checks.check(frame(2, 1.0, [[20, 0, 0]], [1]))
    checks.check(frame(1, 0.5, [[60, 0, 0]], [1]))   # older: not compared, not remembered
    assert checks.check(frame(3, 1.5, [[22, 0, 0]], [1])).agents.rows == 1
    assert checks.counts["agents_impossible_speed"] == 0


def test_a_pose_jump_refuses_frames_until_the_new_pose_settles():
    checks = FrameChecks()
    moved = POLE @ yaw_transform(3.0, 0.0, 0.0, 0.0)
    assert checks.check(frame(0, 0.0, [], [])) is not None
    assert checks.check(frame(1, 0.5, [], [], pose=POLE @ yaw_transform(0.3, 0, 0, np.deg2rad(0.5)))) is not None
    verdicts = [checks.check(frame(2 + i, 1.0 + i / 2, [], [], pose=moved)) for i in range(POSE_SETTLE_FRAMES)]
    assert [v is None for v in verdicts] == [True] * (POSE_SETTLE_FRAMES - 1) + [False]
    assert checks.counts["pose_jump"] == POSE_SETTLE_FRAMES - 1 and checks.counts["pose_settled"] == 1
    assert checks.check(frame(9, 5.0, [], [])) is None  # back at the old pose: a jump from the new one
    turned = POLE @ yaw_transform(0.0, 0.0, 0.0, np.deg2rad(5.0))
    fresh = FrameChecks()
    fresh.check(frame(0, 0.0, [], []))
    assert fresh.check(frame(1, 0.5, [], [], pose=turned)) is None


def _cell(xy) -> tuple[int, int]:
    col, row = np.floor(VEHICLE_GRID.to_pixels(np.array([xy], float))[0]).astype(int)
    return row, col


def test_the_ego_sees_free_space_in_front_of_obstacles_not_behind_them_nor_far_away():
    bus = np.array([[6.0, 0.0, 0.0, 2.0, 2.0, 3.0, 0.0]])
    free = seen_free(bus, VEHICLE_GRID)
    assert free[_cell((3.0, 0.0))] and free[_cell((0.0, 8.0))] and free[_cell((-10.0, -5.0))]
    assert not free[_cell((6.0, 0.0))]                       # the obstacle itself
    assert not free[_cell((11.0, 0.3))]                      # in its shadow
    assert not free[_cell((FREE_SPACE_RANGE_M + 2, 0.0))]    # beyond close range
    assert seen_free(np.zeros((0, 7)), VEHICLE_GRID)[_cell((11.0, 0.3))]


def test_infrastructure_occupancy_where_the_ego_sees_free_space_is_down_weighted_and_counted():
    bus = np.array([[6.0, 0.0, 0.0, 2.0, 2.0, 3.0, 0.0]])
    infra = np.zeros(VEHICLE_GRID.shape, np.float32)
    ghost, hidden = _cell((0.0, 8.0)), _cell((11.0, 0.3))
    infra[ghost] = infra[hidden] = 0.9
    weighted, contradicted = down_weight_seen_free(infra, bus, VEHICLE_GRID)
    assert contradicted == 1
    assert weighted[ghost] == pytest.approx(0.9 * SEEN_FREE_WEIGHT) and weighted[hidden] == pytest.approx(0.9)
    assert infra[ghost] == pytest.approx(0.9)  # the input is left as it was


# --- the vehicle's intake ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def real_frames() -> list[HybridFrame]:
    resolved = resolve_scene(SCENE)
    dataset = resolved.open()
    producer = HybridProducer(dataset, resolved.sequence, "rsu-0", 0,
                              build_perception("emulated", PerceptionSource(dataset, INFRASTRUCTURE, 0, SCENE)))
    out = []
    for i, f in enumerate(dataset.sequence_frames(INFRASTRUCTURE, resolved.sequence)[:25]):
        capture = producer.perceive(f)
        if i % 8 == 0:
            out.append(producer.frame(i, f, capture))
    return out


def intake(payloads: list[bytes], now_us: int) -> Intake:
    """The vehicle's intake of these payloads, at scene time ``now_us``, unauthenticated."""
    node = Intake(VehicleConfig(scene=SCENE, max_age_ms=60_000), Timeline("lockstep", t0_us=now_us, epoch_wall_us=0))
    for payload in payloads:
        node.take_in(Arrival(hybrid_key(SCENE, "rsu-0"), payload, None, 0), now_us)
    return node


def test_a_frame_of_no_mode_or_with_another_mode_s_channel_is_refused_and_said_once(real_frames, capsys):
    sent = real_frames[1]
    frames = [replace(sent, fusion="mid"), replace(sent, seq=sent.seq + 1, boxes=BoxChannel(
        np.zeros((1, 7), np.float32), np.zeros((1, 2), np.float32), np.zeros(1, np.int32), np.ones(1, np.float32),
        np.zeros(1, np.uint8)))]
    node = intake([encode(frame).payload for frame in frames], sent.t_i)
    assert not node.held and node.wire.rejected == {"fusion_kind": 2} and node.wire.received == 0
    said = capsys.readouterr().err
    assert "'mid', which is no mode that sends" in said and "boxes: not a channel of a univ2x frame" not in said


def test_a_broken_occupancy_map_never_costs_the_agent_queries(real_frames):
    sent = real_frames[1]
    document = msgpack.unpackb(encode(sent).payload)
    occupancy = msgpack.unpackb(document["occupancy"])
    occupancy["p0"]["data"] = occupancy["p0"]["data"][:-9]   # a truncated zstd frame
    document["occupancy"] = msgpack.packb(occupancy)
    node = intake([msgpack.packb(document)], sent.t_i)
    (held,) = node.held
    assert held.frame.occupancy is None and held.frame.lanes is not None
    np.testing.assert_array_equal(held.frame.agents.queries, sent.agents.queries)
    assert node.wire.channels_rejected == {"occupancy": {"malformed": 1}}
    assert not node.wire.rejected


def _mutations(payload: bytes, rng: np.random.Generator, n: int) -> list[bytes]:
    """Truncations, bit flips, spliced and appended bytes, and structured changes of a real frame."""
    document = msgpack.unpackb(payload)
    agents = msgpack.unpackb(document["agents"])

    def with_agents(**fields) -> bytes:
        return msgpack.packb({**document, "agents": msgpack.packb({**agents, **fields})})

    queries = np.frombuffer(agents["queries"]["data"], "<f4").copy()
    queries[rng.integers(0, len(queries), 3)] = np.nan
    structured = [
        with_agents(queries={**agents["queries"], "data": queries.tobytes()}),               # NaN
        with_agents(queries={**agents["queries"], "shape": [2**31, 256]}),                   # huge declared size
        with_agents(queries={**agents["queries"], "dtype": "<f8"}),                          # wrong dtype
        with_agents(scores={**agents["scores"], "data": np.full(len(agents["scores"]["data"]) // 4, 1.5,
                                                                 "<f4").tobytes()}),        # probability > 1
        with_agents(track_ids="seven"),                                                      # wrong type
        msgpack.packb({**document, "seq": -1}),
        msgpack.packb({**document, "occupancy": [[[[[1]]]]]}),                               # nested
        msgpack.packb({**document, "lanes": 5}),
        payload + b"\x00",
    ]
    out = list(structured)
    while len(out) < n:
        kind = rng.integers(0, 3)
        data = bytearray(payload)
        if kind == 0:
            data = data[:rng.integers(0, len(data))]
        elif kind == 1:
            for bit in rng.integers(0, 8 * len(data), rng.integers(1, 16)):
                data[bit // 8] ^= 1 << (bit % 8)
        else:
            start = rng.integers(0, len(data))
            data[start:start + 64] = rng.bytes(64)
        out.append(bytes(data))
    return out


def test_mutated_real_frames_end_used_or_counted_and_never_allocate_beyond_the_bound(real_frames):
    rng = np.random.default_rng(7)
    corpus = [m for f in real_frames for m in _mutations(encode(f).payload, rng, 150)]
    # a valid frame decodes into its 2 inflated occupancy maps (320 kB) and views of its payload;
    # the worst mutation measured 0.64 MB
    bound = 1 << 20
    tracemalloc.start()
    try:
        for payload in corpus:
            before = tracemalloc.get_traced_memory()[0]
            tracemalloc.reset_peak()
            try:
                decode_channels(payload)
            except WireError:
                pass
            assert tracemalloc.get_traced_memory()[1] - before < bound
    finally:
        tracemalloc.stop()
    node = intake(corpus, real_frames[-1].t_i)
    w = node.wire
    used = w.received
    assert sum(w.rejected.values()) + used == len(corpus)   # nothing silently lost
    assert len(node.held) <= 64
    refused = sum(sum(r.values()) for r in w.channels_rejected.values())
    assert refused > 0 and sum(w.rejected.values()) > len(corpus) // 2
    print(f"{len(corpus)} mutations: {dict(w.rejected)}; channels refused {refused}, frames used {used}")


def test_frames_with_implausible_agents_reach_fusion_without_them(real_frames):
    sent = real_frames[0]
    far = sent.agents.ref_points.copy()
    far[0] = (COVERAGE_RANGE_M + 50, 0.0, 0.0)
    forged = replace(sent, agents=AgentChannel(sent.agents.queries, far, sent.agents.track_ids, sent.agents.scores,
                                               sent.agents.classes))
    node = intake([encode(forged).payload], sent.t_i)
    (held,) = node.held
    assert held.frame.agents.rows == sent.agents.rows - 1
    assert node.checks.counts["agents_outside_coverage"] == 1
    assert isinstance(held.frame.occupancy, OccupancyChannel)


# --- a slow vehicle: bounded buffers, the newest data wins ------------------------------------------
class _Sample:
    def __init__(self, key: str, payload: bytes):
        self.key_expr, self.attachment = key, None
        self.payload = type("Payload", (), {"to_bytes": lambda _: payload})()


def test_a_vehicle_that_cannot_keep_up_keeps_only_the_newest_and_counts_the_rest(real_frames):
    inbox = Inbox(capacity=16)
    for i in range(100):
        inbox.on_sample(_Sample(hybrid_key(SCENE, "rsu-0"), i.to_bytes(2, "big")))
    kept = inbox.drain()
    assert [int.from_bytes(a.payload, "big") for a in kept] == list(range(84, 100)) and inbox.overflowed == 84

    sent = real_frames[0]
    payloads = [encode(replace(sent, seq=seq, t_i=sent.t_i + seq * 1000)).payload for seq in range(HELD_MAX + 36)]
    node = intake(payloads, sent.t_i + len(payloads) * 1000)
    assert len(node.held) == HELD_MAX and node.wire.held_overflowed == 36
    assert [h.frame.seq for h in node.held] == list(range(36, HELD_MAX + 36))


def test_freshness_sender_and_replays_are_checked_even_unauthenticated(real_frames):
    sent = real_frames[0]
    now = sent.t_i
    # arrivals at wall time 0, which this timeline puts at scene time ``now``
    node = Intake(VehicleConfig(scene=SCENE, max_age_ms=1500), Timeline("realtime", t0_us=now, epoch_wall_us=0))
    arrivals = [
        (hybrid_key(SCENE, "rsu-9"), sent),                                          # sender_mismatch
        (hybrid_key(SCENE, "rsu-0"), replace(sent, seq=1, t_i=now + MAX_FUTURE_US + 1)),  # from_future
        (hybrid_key(SCENE, "rsu-0"), replace(sent, seq=2, t_i=now - 1_600_000)),      # stale
        (hybrid_key(SCENE, "rsu-0"), replace(sent, seq=3)),                           # used
        (hybrid_key(SCENE, "rsu-0"), replace(sent, seq=3)),                           # duplicate_seq
    ]
    for key, message in arrivals:
        node.take_in(Arrival(key, encode(message).payload, None, 0), now)
    assert dict(node.wire.rejected) == {"sender_mismatch": 1, "from_future": 1, "stale": 1, "duplicate_seq": 1}
    assert [h.frame.seq for h in node.held] == [3]

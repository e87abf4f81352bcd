"""The codec: round trips, exact byte accounting, and every way a payload can be refused."""
from __future__ import annotations

import json
import tracemalloc
from dataclasses import fields, replace

import msgpack
import numpy as np
import pytest
import zstandard
from hypothesis import given, settings
from hypothesis import strategies as st

from models.fusion_modes import MODES
from protocol.codec import decode, decode_channels, encode
from protocol.spec import Preparing, ReplaySpec, answer_of
from protocol.messages import (
    CHANNELS,
    MAX_PAYLOAD_BYTES,
    MAX_POINTS,
    OCCUPANCY_SHAPE,
    POINT_REACH_M,
    POINT_STEP_M,
    SCHEMA_VERSION,
    AgentChannel,
    BoxChannel,
    Channel,
    FeatureChannel,
    HybridFrame,
    LaneChannel,
    OccupancyChannel,
    PointChannel,
    Reason,
    Tick,
    WireError,
)

FUZZ = settings(max_examples=200, deadline=None, database=None, derandomize=True)


def make_frame(agents: int = 100, lanes: int = 50, query_dim: int = 256,
               query_dtype=np.float32, occupancy: str = "float32", channels=MODES["univ2x"].channels, seed: int = 0,
               feature_channels: int = 8, points: int = 1000) -> HybridFrame:
    """A hybrid frame of random content; ``channels`` names those present."""
    rng = np.random.default_rng(seed)
    T_inf_world = np.eye(4)
    T_inf_world[:3, 3] = (2661.73, 1718.41, 27.9)
    made = {
        "agents": lambda: AgentChannel(
            rng.standard_normal((agents, query_dim)).astype(query_dtype),
            rng.uniform(-50, 50, (agents, 3)).astype(np.float32),
            rng.permutation(agents).astype(np.int32),
            rng.uniform(0, 1, agents).astype(np.float32),
            rng.integers(0, 4, agents).astype(np.uint8)),
        "lanes": lambda: LaneChannel(
            rng.standard_normal((lanes, query_dim)).astype(query_dtype),
            rng.uniform(-50, 50, (lanes, 2)).astype(np.float32),
            rng.integers(0, 2, lanes).astype(np.uint8),
            rng.permutation(lanes).astype(np.int32)),
        "occupancy": lambda: OccupancyChannel.quantised(
            rng.uniform(0, 1, OCCUPANCY_SHAPE).astype(np.float32),
            rng.uniform(-1, 1, OCCUPANCY_SHAPE).astype(np.float32), occupancy),
        "boxes": lambda: BoxChannel(
            rng.uniform(-50, 50, (agents, 7)).astype(np.float32),
            rng.uniform(-15, 15, (agents, 2)).astype(np.float32),
            rng.permutation(agents).astype(np.int32),
            rng.uniform(0, 1, agents).astype(np.float32),
            rng.integers(0, 4, agents).astype(np.uint8)),
        "features": lambda: FeatureChannel(
            rng.standard_normal((*OCCUPANCY_SHAPE, feature_channels)).astype(np.float32)),
        "points": lambda: PointChannel.of_cloud(random_cloud(rng, points)),
    }
    fusion = next(name for name, mode in MODES.items() if mode.sends and set(channels) <= set(mode.channels))
    return HybridFrame("rsu-0", 42, 1626155122940118, T_inf_world,
                       **{name: made[name]() for name in channels}, fusion=fusion)


def random_cloud(rng: np.random.Generator, count: int) -> np.ndarray:
    """``(count, 4)`` float32 points over a roadside unit's grid, intensities 0-255 as the files hold them."""
    return np.column_stack([rng.uniform(0, 100, count), rng.uniform(-50, 50, count), rng.uniform(-7, 3, count),
                            rng.integers(0, 256, count)]).astype(np.float32)


def assert_same(sent, received) -> None:
    """Field by field, arrays with their dtypes, channels recursively."""
    assert type(received) is type(sent)
    for field in fields(sent):
        a, b = getattr(sent, field.name), getattr(received, field.name)
        if isinstance(a, np.ndarray):
            assert b.dtype == a.dtype, field.name
            np.testing.assert_array_equal(b, a, err_msg=field.name)
        elif isinstance(a, Channel):
            assert_same(a, b)
        else:
            assert b == a, field.name


def round_trip(message):
    encoded = encode(message)
    received, channel_bytes = decode(encoded.payload)
    assert channel_bytes == encoded.channel_bytes
    return received


# --- round trips --------------------------------------------------------------------------------

@pytest.mark.parametrize("channels", [MODES["univ2x"].channels, (), ("agents",), ("lanes",), ("occupancy",),
                                      ("agents", "occupancy"), ("boxes",), ("features",), ("points",)],
                         ids=lambda channels: "+".join(channels) or "none")
def test_a_hybrid_frame_round_trips(channels):
    frame = make_frame(channels=channels)
    received = round_trip(frame)
    assert_same(frame, received)
    assert not received.agents or not received.agents.queries.flags.writeable  # read-only views, documented


def test_float16_queries_round_trip():
    frame = make_frame(query_dtype=np.float16)
    received = round_trip(frame)
    assert received.agents.queries.dtype == received.lanes.queries.dtype == np.float16
    assert_same(frame, received)


def test_empty_channels_round_trip():
    assert_same(frame := make_frame(agents=0, lanes=0), round_trip(frame))


# Worst-case error per precision: half a step of p0's grid, and of p1's (p1 lies in [-1, 1]).
@pytest.mark.parametrize("precision, p0_error, p1_error", [
    ("float32", 0.0, 0.0), ("float16", 2**-12, 2**-12), ("uint8", 0.5 / 255, 0.5 / 127)])
def test_each_occupancy_precision_round_trips_within_its_tolerance(precision, p0_error, p1_error):
    rng = np.random.default_rng(1)
    p0 = rng.uniform(0, 1, OCCUPANCY_SHAPE).astype(np.float32)
    p1 = rng.uniform(-1, 1, OCCUPANCY_SHAPE).astype(np.float32)
    sent = OccupancyChannel.quantised(p0, p1, precision)
    assert sent.precision == precision
    received = round_trip(HybridFrame("rsu-0", 0, 0, np.eye(4), occupancy=sent)).occupancy
    assert_same(sent, received)
    rounding = 1e-6
    np.testing.assert_allclose(received.probability(), p0, rtol=0, atol=p0_error + rounding)
    np.testing.assert_allclose(received.flow(), p1, rtol=0, atol=p1_error * np.abs(p1).max() + rounding)
    expected = np.clip(p0 + 0.3 * p1, 0, 1)
    assert received.at(0.3).dtype == np.float32
    np.testing.assert_allclose(received.at(0.3), expected, rtol=0, atol=p0_error + 0.3 * p1_error + rounding)


def test_uint8_occupancy_without_flow_has_unit_scale():
    occupancy = OccupancyChannel.quantised(np.full(OCCUPANCY_SHAPE, 0.5, np.float32),
                                           np.zeros(OCCUPANCY_SHAPE, np.float32), "uint8")
    assert occupancy.p1_scale == 1.0 and occupancy.p1.dtype == np.int8 and not occupancy.flow().any()


def test_a_point_cloud_round_trips_within_half_a_step():
    rng = np.random.default_rng(2)
    cloud = random_cloud(rng, 5000)
    cloud[0, :3] = (POINT_REACH_M, -POINT_REACH_M, 0.0)   # the reach itself is on the grid
    cloud[1, 3], cloud[2, 3], cloud[3, 3] = -3.0, 300.0, 17.4   # intensity clipped to 0-255, rounded
    received = round_trip(HybridFrame("rsu-0", 0, 0, np.eye(4), points=PointChannel.of_cloud(cloud),
                                      fusion="early")).points.cloud()
    assert received.dtype == np.float32 and received.shape == cloud.shape
    float32_rounding = np.abs(cloud[:, :3]).max() * np.finfo(np.float32).eps
    assert np.abs(received[:, :3] - cloud[:, :3]).max() <= POINT_STEP_M / 2 + float32_rounding
    np.testing.assert_array_equal(received[4:, 3], cloud[4:, 3])   # whole intensities travel exactly
    assert received[1:4, 3].tolist() == [0.0, 255.0, 17.0]


@pytest.mark.parametrize("cloud, reason", [
    pytest.param(np.zeros((5, 3), np.float32), Reason.SHAPE, id="xyz-only"),
    pytest.param(np.full((2, 4), np.nan, np.float32), Reason.NON_FINITE, id="nan"),
    pytest.param(np.array([[0.0, POINT_REACH_M + 0.01, 0.0, 1.0]], np.float32), Reason.LIMIT, id="beyond-reach"),
    pytest.param(np.zeros(4, np.float32), Reason.SHAPE, id="one-dimension")])
def test_a_cloud_the_wire_cannot_hold_is_refused_never_wrapped(cloud, reason):
    with pytest.raises(WireError) as refused:
        PointChannel.of_cloud(cloud)
    assert refused.value.reason is reason and "points" in refused.value.detail


def test_an_empty_cloud_round_trips():
    sent = HybridFrame("rsu-0", 0, 0, np.eye(4), points=PointChannel.of_cloud(np.zeros((0, 4), np.float32)),
                       fusion="early")
    assert round_trip(sent).points.cloud().shape == (0, 4)


def test_an_early_frame_carries_the_map_or_the_cloud_not_both():
    # the wire carries such a frame; the early mode (which the intake asks) calls it no early frame
    both = replace(make_frame(channels=("features",)), points=make_frame(channels=("points",), points=3).points)
    assert "not both" in MODES["early"].malformed(both)
    assert MODES["early"].malformed(make_frame(channels=("points",), points=3)) is None


def test_a_tick_round_trips():
    tick = Tick("rsu-0", 17, 1626155122940118, published=False, final=True)
    encoded = encode(tick)
    assert decode(encoded.payload) == (tick, {**{name: 0 for name in CHANNELS}, "header": encoded.total})


# --- byte accounting and format -------------------------------------------------------------------

def test_channel_bytes_are_the_channel_bins_and_add_up_to_the_payload():
    frame = make_frame()
    encoded = encode(frame)
    assert sum(encoded.channel_bytes.values()) == encoded.total == len(encoded.payload)
    document = msgpack.unpackb(encoded.payload)
    for name in CHANNELS:
        assert encoded.channel_bytes[name] == len(document[name] or b"")
    raw = sum(getattr(frame.agents, name).nbytes for name in AgentChannel.ARRAYS
              if getattr(frame.agents, name) is not None)
    # the rest: five small array headers, five nils and their keys
    assert raw < encoded.channel_bytes["agents"] < raw + 300


@pytest.mark.parametrize("precision, bytes_per_value", [("float32", 4), ("float16", 2), ("int8", 1)])
def test_queries_and_their_flow_travel_at_each_precision_with_per_row_scales(precision, bytes_per_value):
    rng = np.random.default_rng(1)
    full = make_frame().agents
    full = AgentChannel(full.queries * rng.uniform(0.1, 10, (100, 1)).astype(np.float32), full.ref_points,
                        full.track_ids, full.scores, full.classes,
                        flow=rng.standard_normal((100, 256)).astype(np.float32))
    sent = full.quantised(precision)
    assert sent.query_precision == precision
    frame = replace(make_frame(), agents=sent)
    encoded = encode(frame)
    received, _ = decode(encoded.payload)
    assert_same(frame, received)
    per_agent = 3 * 4 + 4 + 4 + 1 + (8 if precision == "int8" else 0)  # ref point, id, score, class, 2 scales
    values = 2 * 100 * 256 * bytes_per_value
    assert values + 100 * per_agent < encoded.channel_bytes["agents"] < values + 100 * per_agent + 400
    for name, scales in (("queries", sent.query_scales), ("flow", sent.flow_scales)):
        error = np.abs(received.agents.values(name) - full.values(name))
        if precision == "int8":  # half a step of each row's own scale
            assert (error <= scales[:, None] / 2 * (1 + 1e-5)).all()
        else:
            assert error.max() <= {"float32": 0.0, "float16": 1e-2}[precision] * np.abs(full.values(name)).max()


def test_int8_rows_and_their_scales_come_together():
    agents = make_frame().agents.quantised("int8")
    for change, reason in (({"query_scales": None}, Reason.DTYPE),
                           ({"queries": agents.queries.astype(np.float32)}, Reason.DTYPE),
                           ({"query_scales": -agents.query_scales}, Reason.LIMIT),
                           ({"flow": np.zeros((100, 8), np.float32)}, Reason.SHAPE),
                           ({"flow": np.full((100, 256), np.nan, np.float32)}, Reason.NON_FINITE)):
        with pytest.raises(WireError) as refused:
            replace(agents, **change)
        assert refused.value.reason is reason, change


def test_the_payload_is_plain_msgpack_with_raw_array_bytes():
    frame = make_frame()
    payload = encode(frame).payload
    plain = (dict, list, str, int, float, bool, type(None), bytes)

    def walk(value):
        assert isinstance(value, plain), type(value)
        for item in (value.values() if isinstance(value, dict) else value if isinstance(value, list) else ()):
            walk(item)

    def refuse_ext(code, data):
        raise AssertionError(f"ext type {code}")

    document = msgpack.unpackb(payload, ext_hook=refuse_ext)
    walk(document)
    agents = msgpack.unpackb(document["agents"], ext_hook=refuse_ext)
    walk(agents)
    assert agents["queries"] == {"dtype": "<f4", "shape": [100, 256], "data": frame.agents.queries.tobytes()}
    assert b"numpy" not in payload and b"ndarray" not in payload  # what a pickled array would name


# --- refusals ----------------------------------------------------------------------------------------

SMALL_FRAME = dict(agents=3, lanes=2, query_dim=8)


def wire_document(message) -> dict:
    """An encoded message as nested maps: each channel's bin unpacked in place."""
    document = msgpack.unpackb(encode(message).payload)
    for name in CHANNELS:
        if document.get(name) is not None:
            document[name] = msgpack.unpackb(document[name])
    return document


def wire_payload(document: dict) -> bytes:
    return msgpack.packb({key: msgpack.packb(value) if key in CHANNELS and isinstance(value, dict) else value
                          for key, value in document.items()})


def wire_array(array: np.ndarray, compressed: bool = False) -> dict:
    """An array as the wire carries it; ``compressed`` for the fields that travel as zstd frames."""
    data = zstandard.ZstdCompressor().compress(array.tobytes()) if compressed else array.tobytes()
    return {"dtype": array.dtype.str, "shape": list(array.shape), "data": data}


MAP_CELLS = OCCUPANCY_SHAPE[0] * OCCUPANCY_SHAPE[1]


def compressed_zeros(size: int, **compressor) -> dict:
    """A float32 occupancy map's wire array whose zstd frame holds ``size`` zero bytes."""
    data = zstandard.ZstdCompressor(**compressor).compress(bytes(size))
    return {"dtype": "<f4", "shape": list(OCCUPANCY_SHAPE), "data": data}


def with_data(array: dict, change) -> dict:
    return {**array, "data": change(array["data"])}


def setting(*path, value, tick=False):
    return _change(path, lambda parent, key: parent.__setitem__(key, value), tick)


def deleting(*path, tick=False):
    return _change(path, lambda parent, key: parent.pop(key), tick)


def _change(path, act, tick):
    """A change to the wire document at ``path``: of a tick's document when ``tick``, else of a small frame's."""
    def change(document):
        for key in path[:-1]:
            document = document[key]
        act(document, path[-1])
    change.tick = tick
    return change


def payload_of(data: bytes):
    return lambda document: data


def appending(data: bytes):
    return lambda document: wire_payload(document) + data


def pose_with(row: int, col: int, value: float) -> dict:
    T = np.eye(4)
    T[row, col] = value
    return wire_array(T)


f32 = np.float32
CASES = [
    pytest.param(Reason.MALFORMED, "payload", payload_of(b"\xc1"), id="not-msgpack"),
    pytest.param(Reason.MALFORMED, "payload", payload_of(msgpack.packb([1, 2])), id="not-a-map"),
    pytest.param(Reason.MALFORMED, "payload", appending(b"\x00"), id="trailing-bytes"),
    pytest.param(Reason.MALFORMED, "payload", payload_of(b"\x91" * 5000 + b"\xc0"), id="too-deep"),
    pytest.param(Reason.MALFORMED, "payload", payload_of(msgpack.packb(msgpack.ExtType(1, b"x"))), id="ext-type"),
    pytest.param(Reason.MALFORMED, "payload", payload_of(b"\x81\xa1v"), id="truncated"),
    pytest.param(Reason.MALFORMED, "agents", setting("agents", value=b"\xc1"), id="channel-not-msgpack"),
    pytest.param(Reason.MALFORMED, "lanes", setting("lanes", value=msgpack.packb([1])), id="channel-not-a-map"),
    pytest.param(Reason.TOO_LARGE, "payload", payload_of(bytes(MAX_PAYLOAD_BYTES + 1)), id="too-large"),
    pytest.param(Reason.VERSION, "v", setting("v", value=SCHEMA_VERSION + 1), id="next-version"),
    pytest.param(Reason.VERSION, "v", setting("v", value=1), id="version-1-has-no-lane-ids"),
    pytest.param(Reason.VERSION, "v", setting("v", value="1"), id="version-str"),
    pytest.param(Reason.KIND, "kind", setting("kind", value="lidar"), id="kind-unknown"),
    pytest.param(Reason.KIND, "kind", setting("kind", value=[1]), id="kind-list"),
    pytest.param(Reason.MISSING_FIELD, "v", deleting("v"), id="missing-version"),
    pytest.param(Reason.MISSING_FIELD, "seq", deleting("seq"), id="missing-seq"),
    pytest.param(Reason.MISSING_FIELD, "agents.scores", deleting("agents", "scores"), id="missing-scores"),
    pytest.param(Reason.MISSING_FIELD, "pose.data", deleting("pose", "data"), id="missing-pose-data"),
    pytest.param(Reason.MISSING_FIELD, "final", deleting("final", tick=True), id="missing-final"),
    pytest.param(Reason.UNKNOWN_FIELD, "extra", setting("extra", value=1), id="unknown-top"),
    pytest.param(Reason.UNKNOWN_FIELD, "colour", setting("agents", "colour", value=1), id="unknown-in-channel"),
    pytest.param(Reason.UNKNOWN_FIELD, "order", setting("lanes", "queries", "order", value="C"), id="unknown-in-array"),
    pytest.param(Reason.UNKNOWN_FIELD, "agents", setting("agents", value=None, tick=True), id="channel-on-a-tick"),
    pytest.param(Reason.FIELD_TYPE, "seq", setting("seq", value="7"), id="seq-str"),
    pytest.param(Reason.FIELD_TYPE, "t_i", setting("t_i", value=True), id="t_i-bool"),
    pytest.param(Reason.FIELD_TYPE, "sender", setting("sender", value=5), id="sender-int"),
    pytest.param(Reason.FIELD_TYPE, "agents", setting("agents", value=5), id="channel-int"),
    pytest.param(Reason.FIELD_TYPE, "pose", setting("pose", value=[1.0] * 16), id="pose-list"),
    pytest.param(Reason.FIELD_TYPE, "agents.queries.shape", setting("agents", "queries", "shape", value="3x8"),
                 id="shape-str"),
    pytest.param(Reason.FIELD_TYPE, "agents.queries.data", setting("agents", "queries", "data", value="x"),
                 id="data-str"),
    pytest.param(Reason.FIELD_TYPE, "occupancy.p1_scale", setting("occupancy", "p1_scale", value=1), id="scale-int"),
    pytest.param(Reason.FIELD_TYPE, "published", setting("published", value=1, tick=True), id="published-int"),
    pytest.param(Reason.DTYPE, "agents.queries", setting("agents", "queries", "dtype", value="<f8"), id="queries-f8"),
    pytest.param(Reason.DTYPE, "lanes.classes", setting("lanes", "classes", "dtype", value="|O"), id="object-dtype"),
    pytest.param(Reason.DTYPE, "pose", setting("pose", "dtype", value="<f4"), id="pose-f4"),
    pytest.param(Reason.SHAPE, "agents.queries", setting("agents", "queries", "data", value=bytes(95)),
                 id="data-length"),
    pytest.param(Reason.SHAPE, "agents.ref_points",
                 setting("agents", "ref_points", value=wire_array(np.zeros((4, 3), f32))),
                 id="agent-count-mismatch"),
    pytest.param(Reason.SHAPE, "lanes.ref_points",
                 setting("lanes", "ref_points", value=wire_array(np.zeros((2, 3), f32))), id="lane-ref-point-in-3d"),
    pytest.param(Reason.SHAPE, "pose", setting("pose", value=wire_array(np.eye(4).ravel())), id="pose-ndim"),
    pytest.param(Reason.SHAPE, "occupancy.p0", setting("occupancy", "p0", value=wire_array(np.zeros((100, 400), f32))),
                 id="occupancy-grid"),
    pytest.param(Reason.SHAPE, "agents.scores", setting("agents", "scores", "shape", value=[-3]), id="negative-size"),
    pytest.param(Reason.NON_FINITE, "agents.queries",
                 setting("agents", "queries", value=wire_array(np.full((3, 8), np.nan, f32))), id="nan-queries"),
    pytest.param(Reason.NON_FINITE, "T_inf_world", setting("pose", value=pose_with(0, 3, np.inf)), id="inf-pose"),
    pytest.param(Reason.NON_FINITE, "occupancy.p1_scale", setting("occupancy", "p1_scale", value=float("nan")),
                 id="nan-scale"),
    pytest.param(Reason.NON_FINITE, "occupancy.p1_scale", setting("occupancy", "p1_scale", value=1e300),
                 id="overflowing-scale"),
    pytest.param(Reason.LIMIT, "agents.queries", setting("agents", "queries", "shape", value=[10**12, 256]),
                 id="huge-shape"),
    pytest.param(Reason.LIMIT, "lanes.queries", setting("lanes", "queries", value=wire_array(np.zeros((2, 1025), f32))),
                 id="query-dim"),
    pytest.param(Reason.LIMIT, "agents.classes",
                 setting("agents", "classes", value=wire_array(np.array([0, 4, 1], np.uint8))), id="agent-class"),
    pytest.param(Reason.LIMIT, "lanes.classes",
                 setting("lanes", "classes", value=wire_array(np.array([0, 2], np.uint8))),
                 id="lane-class"),
    pytest.param(Reason.LIMIT, "lanes.element_ids",
                 setting("lanes", "element_ids", value=wire_array(np.array([3, 3], np.int32))), id="lane-id-twice"),
    pytest.param(Reason.LIMIT, "lanes.element_ids",
                 setting("lanes", "element_ids", value=wire_array(np.array([0, -1], np.int32))), id="negative-lane-id"),
    pytest.param(Reason.LIMIT, "sender", setting("sender", value="r" * 65), id="long-sender"),
    pytest.param(Reason.LIMIT, "sender", setting("sender", value=""), id="empty-sender"),
    pytest.param(Reason.LIMIT, "seq", setting("seq", value=-1), id="negative-seq"),
    pytest.param(Reason.LIMIT, "t_i", setting("t_i", value=2**63, tick=True), id="t_i-over-int64"),
    pytest.param(Reason.LIMIT, "T_inf_world", setting("pose", value=pose_with(3, 2, 1.0)), id="pose-last-row"),
    pytest.param(Reason.PROBABILITY, "agents.scores",
                 setting("agents", "scores", value=wire_array(np.array([0.5, 1.5, 0.0], f32))), id="score-over-1"),
    pytest.param(Reason.PROBABILITY, "occupancy.p0",
                 setting("occupancy", "p0", value=wire_array(np.full(OCCUPANCY_SHAPE, -0.1, f32), compressed=True)),
                 id="p0-negative"),
    pytest.param(Reason.MALFORMED, "occupancy.p0",
                 setting("occupancy", "p0", value=wire_array(np.zeros(OCCUPANCY_SHAPE, f32))), id="p0-not-zstd"),
    pytest.param(Reason.MALFORMED, "occupancy.p0",
                 setting("occupancy", "p0", value=with_data(compressed_zeros(4 * MAP_CELLS), lambda data: data[:-3])),
                 id="p0-zstd-cut-short"),
    pytest.param(Reason.MALFORMED, "occupancy.p0",
                 setting("occupancy", "p0",
                         value=with_data(compressed_zeros(4 * MAP_CELLS), lambda data: data + b"\0")),
                 id="p0-zstd-trailing-bytes"),
    # a zstd bomb: 16 MB of zeros in a few hundred bytes, as a 200 x 200 map; refused from its header, unopened
    pytest.param(Reason.SHAPE, "occupancy.p0",
                 setting("occupancy", "p0", value=compressed_zeros(2 ** 24)), id="p0-zstd-bomb"),
    pytest.param(Reason.SHAPE, "occupancy.p0",
                 setting("occupancy", "p0", value=compressed_zeros(4 * MAP_CELLS, write_content_size=False)),
                 id="p0-zstd-without-content-size"),
]


def test_every_reason_has_a_case():
    assert {case.values[0] for case in CASES} == set(Reason)


def crafted(change) -> bytes:
    """A small real frame's (or a tick's) payload, changed by ``change``."""
    message = Tick("rsu-0", 1, 2, True, False) if getattr(change, "tick", False) else make_frame(**SMALL_FRAME)
    document = wire_document(message)
    return change(document) or wire_payload(document)


def refused(payload: bytes, reason: Reason, field: str) -> WireError:
    """The error decoding ``payload`` raises, checked to give ``reason`` and name ``field``."""
    with pytest.raises(WireError) as error:
        decode(payload)
    assert error.value.reason is reason, error.value
    assert field in error.value.detail
    return error.value


@pytest.mark.parametrize("reason, field, change", CASES)
def test_a_crafted_payload_is_refused_with_its_reason_naming_the_field(reason, field, change):
    assert reason.value in str(refused(crafted(change), reason, field))


CHANNEL_CASES = [case for case in CASES if case.values[1].split(".")[0] in CHANNELS
                 and not getattr(case.values[2], "tick", False)]


@pytest.mark.parametrize("reason, field, change", CHANNEL_CASES)
def test_a_broken_channel_costs_only_itself(reason, field, change):
    """The channels are independent: what is wrong inside one leaves the others as they were sent."""
    channel = field.split(".")[0]
    decoded = decode_channels(crafted(change))
    assert set(decoded.refused_channels) == {channel}
    assert decoded.refused_channels[channel].reason is reason
    assert getattr(decoded.message, channel) is None
    sent = make_frame(**SMALL_FRAME)
    for other in MODES["univ2x"].channels:
        if other != channel:
            assert_same(getattr(sent, other), getattr(decoded.message, other))


def test_channel_independence_has_cases_for_every_univ2x_channel():
    assert {case.values[1].split(".")[0] for case in CHANNEL_CASES} == set(MODES["univ2x"].channels)


POINT_FRAME = make_frame(channels=("points",), points=40)


def crafted_points(change) -> bytes:
    """The payload of a small early frame carrying 40 points, changed by ``change``."""
    document = wire_document(POINT_FRAME)
    return change(document) or wire_payload(document)


def zstd_array(dtype: str, shape: list[int], size: int) -> dict:
    """A wire array whose zstd frame holds ``size`` zero bytes."""
    return {"dtype": dtype, "shape": shape, "data": zstandard.ZstdCompressor().compress(bytes(size))}


POINT_CASES = [
    pytest.param(Reason.MISSING_FIELD, "points.intensity", deleting("points", "intensity"), id="no-intensity"),
    pytest.param(Reason.UNKNOWN_FIELD, "ring", setting("points", "ring", value=1), id="unknown-field"),
    pytest.param(Reason.DTYPE, "points.xyz", setting("points", "xyz", "dtype", value="<f4"), id="xyz-f4"),
    pytest.param(Reason.DTYPE, "points.intensity", setting("points", "intensity", "dtype", value="<f4"),
                 id="intensity-f4"),
    pytest.param(Reason.SHAPE, "points.xyz", setting("points", "xyz", value=zstd_array("<i2", [40, 3], 240)),
                 id="xyz-as-rows"),
    pytest.param(Reason.SHAPE, "points.intensity",
                 setting("points", "intensity", value=zstd_array("|u1", [41], 41)), id="count-mismatch"),
    pytest.param(Reason.SHAPE, "points.xyz", setting("points", "xyz", value=zstd_array("<i2", [3, 40], 239)),
                 id="data-length"),
    pytest.param(Reason.SHAPE, "points.xyz", setting("points", "xyz", value=zstd_array("<i2", [3, 40], 2**24)),
                 id="zstd-bomb"),
    pytest.param(Reason.LIMIT, "points.xyz", setting("points", "xyz", "shape", value=[3, MAX_POINTS + 1]),
                 id="too-many-points"),
    pytest.param(Reason.MALFORMED, "points.xyz",
                 setting("points", "xyz", value=wire_array(POINT_FRAME.points.xyz)), id="xyz-not-zstd"),
    pytest.param(Reason.MALFORMED, "points", setting("points", value=b"\xc1"), id="channel-not-msgpack"),
]


@pytest.mark.parametrize("reason, field, change", POINT_CASES)
def test_a_malformed_point_cloud_is_refused_with_its_reason(reason, field, change):
    refused(crafted_points(change), reason, field)


@pytest.mark.parametrize("reason, field, change", [case for case in POINT_CASES if case.values[0] is not Reason.KIND])
def test_a_broken_cloud_leaves_the_rest_of_its_frame(reason, field, change):
    decoded = decode_channels(crafted_points(change))
    assert set(decoded.refused_channels) == {"points"} and decoded.refused_channels["points"].reason is reason
    assert decoded.message.points is None and decoded.message.fusion == "early"


@pytest.mark.parametrize("reason, change", [
    pytest.param(Reason.LIMIT, setting("agents", "queries", "shape", value=[10**12, 256]), id="10**12-agents"),
    pytest.param(Reason.MALFORMED, payload_of(b"\xdd\xff\xff\xff\xff"), id="array-of-4G"),
    pytest.param(Reason.MALFORMED, payload_of(b"\xdf\xff\xff\xff\xff"), id="map-of-4G"),
    pytest.param(Reason.MALFORMED, payload_of(b"\xc6\xff\xff\xff\xff"), id="bin-of-4GB"),
    pytest.param(Reason.MALFORMED, payload_of(b"\xdb\xff\xff\xff\xff"), id="str-of-4GB"),
])
def test_declared_sizes_are_refused_without_allocating(reason, change):
    payload = crafted(change)
    tracemalloc.start()
    try:
        with pytest.raises(WireError) as refused:
            decode(payload)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert refused.value.reason is reason
    assert peak < 1 << 20


# --- fuzzing: whatever arrives, decode() answers a message or a WireError ------------------------------

FUZZED = make_frame(**SMALL_FRAME, occupancy="uint8")
FUZZED_PAYLOAD = encode(FUZZED).payload
_occupancy_data = [(FUZZED_PAYLOAD.find(array.tobytes()), array.nbytes)
                   for array in (FUZZED.occupancy.p0, FUZZED.occupancy.p1)]
# The offsets outside the two large occupancy arrays: headers, structure, the small arrays, p1_scale.
STRUCTURE = [i for i in range(len(FUZZED_PAYLOAD)) if not any(0 <= i - start < size for start, size in _occupancy_data)]


def decode_or_refuse(payload: bytes) -> None:
    try:
        decode(payload)
    except WireError:
        pass


@FUZZ
@given(st.binary(max_size=4096))
def test_random_bytes(payload):
    decode_or_refuse(payload)


@FUZZ
@given(st.integers(0, len(FUZZED_PAYLOAD) - 1))
def test_every_truncation_is_refused(length):
    with pytest.raises(WireError):
        decode(FUZZED_PAYLOAD[:length])


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(STRUCTURE) | st.integers(0, len(FUZZED_PAYLOAD) - 1), st.integers(0, 7)),
                min_size=1, max_size=8))
def test_bit_flips(flips):
    payload = bytearray(FUZZED_PAYLOAD)
    for position, bit in flips:
        payload[position] ^= 1 << bit
    decode_or_refuse(bytes(payload))


def _paths(document: dict, prefix=()):
    for key, value in document.items():
        yield (*prefix, key)
        if isinstance(value, dict):
            yield from _paths(value, (*prefix, key))


PATHS = list(_paths(wire_document(FUZZED)))
MSGPACK_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=16)
    | st.binary(max_size=64),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=8)


@FUZZ
@given(st.sampled_from(PATHS), MSGPACK_VALUES)
def test_any_field_replaced_by_any_value(path, value):
    decode_or_refuse(crafted(setting(*path, value=value)))


@FUZZ
@given(st.sampled_from(list(_paths(wire_document(POINT_FRAME)))), MSGPACK_VALUES)
def test_any_field_of_a_cloud_replaced_by_any_value(path, value):
    decode_or_refuse(crafted_points(setting(*path, value=value)))


@pytest.mark.parametrize("fusion", ["", "Mid", "late fusion", "x" * 33, "ünī"])
def test_a_fusion_that_is_no_mode_s_name_is_refused(fusion):
    # (which names are modes, and which channels each carries, is the intake's: tests/test_vehicle_intake.py)
    with pytest.raises(WireError) as error:
        HybridFrame("rsu-0", 1, 1, np.eye(4), fusion=fusion)
    assert error.value.reason is Reason.KIND


def test_the_flow_travels_whole_or_as_its_basis_coefficients_never_both():
    frame = make_frame(agents=5, lanes=0, query_dim=16)
    rng = np.random.default_rng(1)
    compact = replace(frame.agents, flow_coefficients=rng.standard_normal((5, 4)).astype(np.float32))
    for precision in ("float32", "float16", "int8"):
        sent = replace(frame, agents=compact.quantised(precision))
        received = round_trip(sent)
        assert_same(sent, received)
        assert received.agents.flow is None and received.agents.has_flow
        np.testing.assert_allclose(received.agents.values("flow_coefficients"), compact.flow_coefficients,
                                   atol=0.05 if precision == "int8" else 1e-2)
    with pytest.raises(WireError) as both:
        replace(compact, flow=rng.standard_normal((5, 16)).astype(np.float32))
    assert both.value.reason is Reason.UNKNOWN_FIELD and "flow_coefficients" in str(both.value)
    assert not compact.without_flow().has_flow


def test_the_replay_spec_round_trips_and_names_what_is_wrong():
    spec = ReplaySpec("s", None, "rsu-0", "lockstep", 1.0, 10.0, 5, None, np.eye(4).tolist(), "cac47e41d0885ec0")
    assert ReplaySpec.from_json(spec.to_json()) == spec
    older = {k: v for k, v in json.loads(spec.to_json()).items() if k != "query_modules"}   # before the field
    assert ReplaySpec.from_json(json.dumps(older).encode()).query_modules is None
    for bad, reason in (({**older, "query_modules": 7}, Reason.FIELD_TYPE),
                        ({**older, "extra": 1}, Reason.UNKNOWN_FIELD),
                        ({k: v for k, v in older.items() if k != "hz"}, Reason.MISSING_FIELD)):
        with pytest.raises(WireError) as refused:
            ReplaySpec.from_json(json.dumps(bad).encode())
        assert refused.value.reason == reason


def test_a_spec_answer_is_a_unit_getting_ready_or_its_spec_and_names_what_is_wrong():
    spec = ReplaySpec("s", None, "rsu-0", "lockstep", 1.0, 10.0, 5, None, np.eye(4).tolist())
    preparing = Preparing("s", "rsu-0", "getting ready: loading the perception weights")
    assert answer_of(spec.to_json()) == spec and answer_of(preparing.to_json()) == preparing
    for bad, reason in ((b"[]", Reason.MALFORMED), (b'{"preparing": "soon"}', Reason.FIELD_TYPE),
                        (b'{"preparing": {"scene": "s", "rsu_id": "rsu-0"}}', Reason.FIELD_TYPE),
                        (b'{"preparing": {"scene": "s", "rsu_id": "rsu-0", "doing": ""}}', Reason.FIELD_TYPE),
                        (json.dumps({"preparing": {"scene": "s", "rsu_id": "r", "doing": "x" * 201}}).encode(),
                         Reason.FIELD_TYPE)):
        with pytest.raises(WireError) as refused:
            answer_of(bad)
        assert refused.value.reason == reason, bad

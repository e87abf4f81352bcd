"""Several roadside units and vehicles over a Zenoh router, every node its client: two units and
two vehicles of the corridor scene, each unit signing with its own key.

The same lockstep run twice: on this host's loopback with the units started first, and with
every process in its own network namespace (joined to the router's by veth pairs) with the
vehicles started first. The reports agree: a run decides the same whatever the start order and
the hosts. One vehicle trusts both units' keys, each bound to its unit; the other trusts only
rsu-0's and refuses rsu-1's frames, counted under their reason and their unit."""
from __future__ import annotations

import queue
import signal
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np
import pytest

from evaluation import netns
from evaluation.fleet import run_fleet
from evaluation.pair import NodeProcess, free_port
from evaluation.reports import VehicleReport
from models.detections import Detections
from models.fusion import INFRA_TRACK_OFFSET, TrackHandover
from models.learned.queries import QueryModules
from models.perception import SensorFrame
from protocol.messages import AgentChannel, HybridFrame
from protocol.auth import UNKNOWN_KEY, WRONG_UNIT, AuthError, Signer, Verifier, generate_keypair
from protocol.transport import hybrid_key, open_session, zenoh_config
from vehicle_node.pipeline import UnitView, VehiclePipeline

SCENE = "corridor@3s"
UNITS, VEHICLES = ("rsu-0", "rsu-1"), ("veh-0", "veh-2")


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    root = tmp_path_factory.mktemp("keys")
    return {unit: generate_keypair(root / unit) for unit in UNITS}   # unit -> (private, public)


def _fleet(keys, out, **kwargs):
    return run_fleet(SCENE, out, UNITS, VEHICLES,
                     node_args={"rsu-0": ["--key", str(keys["rsu-0"][0])], "rsu-1": ["--key", str(keys["rsu-1"][0])],
                                "veh-0": [f"--trust=rsu-0={keys['rsu-0'][1]}", f"--trust=rsu-1={keys['rsu-1'][1]}"],
                                # trusts only rsu-0, so it waits for one unit's clock
                                "veh-2": [f"--trust=rsu-0={keys['rsu-0'][1]}", "--units", "1"]}, **kwargs)


def _in_namespaces(keys, out):
    with netns.Namespaces([*UNITS, *VEHICLES]) as hosts:
        return _fleet(keys, out, hosts=hosts, order=[*VEHICLES[::-1], *UNITS[::-1]], tag="netns")


@pytest.fixture(scope="module")
def runs(keys, tmp_path_factory):
    """Both runs side by side (a lockstep run decides the same either way, sooner)."""
    with ThreadPoolExecutor(2) as pool:
        loopback = pool.submit(_fleet, keys, tmp_path_factory.mktemp("loopback"), tag="loopback")
        namespaces = None if netns.available() else pool.submit(_in_namespaces, keys, tmp_path_factory.mktemp("netns"))
        return {"loopback": loopback.result(), "netns": namespaces and namespaces.result()}


@pytest.fixture(scope="module")
def loopback(runs):
    return runs["loopback"]


@pytest.fixture(scope="module")
def namespaces(runs):
    if runs["netns"] is None:
        pytest.skip(f"network namespaces: {netns.available()}")
    return runs["netns"]


def _decided(report: VehicleReport) -> tuple:
    """What a lockstep run decides, without what it timed."""
    wire = report.wire
    return (report.frames, report.metrics, report.latency_ms, report.plausibility,
            {unit: sorted(a.seq for a in frames) for unit, frames in report.arrivals.items()},
            (wire.messages_received, wire.messages_lost, wire.messages_rejected, wire.bytes_received, wire.by_sender))


def test_a_vehicle_fuses_every_unit_and_accounts_per_unit(loopback):
    report = loopback.vehicles["veh-0"]
    by = report.wire.by_sender
    assert sorted(by) == list(UNITS)
    for unit in UNITS:
        sent = loopback.infra[unit]
        assert sent.signed and sent.messages_sent > 0
        assert by[unit].messages_received == sent.messages_sent and by[unit].messages_lost == 0
        assert by[unit].bytes_received == sent.bytes_sent and by[unit].frames_used > 0
        assert by[unit].latency_ms.p50 > 0 and by[unit].messages_rejected == {}
    assert sum(s.bytes_received for s in by.values()) == report.wire.bytes_received
    assert report.wire.bps == pytest.approx(sum(s.bps for s in by.values()))
    assert loopback.infra["rsu-0"].sequence != loopback.infra["rsu-1"].sequence
    assert report.frames.with_infra >= report.frames.vehicle - 2


def test_a_vehicle_trusting_one_unit_refuses_the_other(loopback):
    by = loopback.vehicles["veh-2"].wire.by_sender
    assert by["rsu-1"].messages_received == 0 and by["rsu-1"].frames_used == 0
    assert by["rsu-1"].messages_rejected[UNKNOWN_KEY] > loopback.infra["rsu-1"].messages_sent  # ticks too
    assert by["rsu-0"].messages_received == loopback.infra["rsu-0"].messages_sent
    rejected = by["rsu-1"].messages_rejected[UNKNOWN_KEY]
    assert loopback.vehicles["veh-2"].wire.messages_rejected == {UNKNOWN_KEY: rejected}


def test_the_same_run_in_network_namespaces_started_the_other_way_round(loopback, namespaces):
    """Every process in its own namespace, the vehicles first: every report as on loopback."""
    for vehicle in VEHICLES:
        assert _decided(namespaces.vehicles[vehicle]) == _decided(loopback.vehicles[vehicle])
    for unit in UNITS:
        assert [replace(m, wall_us=0) for m in namespaces.infra[unit].sent] == \
            [replace(m, wall_us=0) for m in loopback.infra[unit].sent]
    assert namespaces.router_cpu_s > 0


def test_a_unit_key_signs_for_its_unit_only(keys):
    verifier = Verifier.from_arguments([f"rsu-0={keys['rsu-0'][1]}", str(keys["rsu-1"][1])])
    payload = b"frame"
    rsu0, rsu1 = Signer(keys["rsu-0"][0]), Signer(keys["rsu-1"][0])
    verifier.verify(payload, rsu0.attachment(payload), "rsu-0")
    verifier.verify(payload, rsu1.attachment(payload), "rsu-0")   # an unbound key signs for any unit
    with pytest.raises(AuthError) as refused:
        verifier.verify(payload, rsu0.attachment(payload), "rsu-1")
    assert refused.value.reason == WRONG_UNIT
    with pytest.raises(AuthError) as refused:
        Verifier.from_arguments([str(keys["rsu-0"][1])]).verify(payload, rsu1.attachment(payload), "rsu-1")
    assert refused.value.reason == UNKNOWN_KEY


def test_track_ids_stay_with_an_object_handed_from_unit_to_unit():
    """A car seen by rsu-0 alone, then by both (one fused row), then by rsu-1 alone keeps its id;
    a car rsu-1 saw first keeps its own."""
    handover = TrackHandover()
    none = np.array([-1])
    first = handover.ids(none, {"rsu-0": np.array([7]), "rsu-1": none})[0]
    assert first == 7 + INFRA_TRACK_OFFSET
    assert handover.ids(none, {"rsu-0": np.array([7]), "rsu-1": np.array([30])})[0] == first
    assert handover.ids(none, {"rsu-0": none, "rsu-1": np.array([30])})[0] == first
    assert handover.ids(np.array([4]), {"rsu-0": none, "rsu-1": np.array([30])})[0] == first   # then the vehicle
    other = handover.ids(np.array([-1, -1]), {"rsu-0": np.array([-1, -1]), "rsu-1": np.array([30, 31])})
    assert other[0] == first and other[1] not in (first,)


def test_each_unit_is_synchronised_on_its_own():
    """The intake holds each unit's newest usable frame apart, and the lockstep clock waits for
    as many units as asked, each up to ``t_v`` (or its last tick)."""
    from protocol.codec import encode
    from protocol.messages import HybridFrame, Tick
    from protocol.process import Timeline
    from protocol.transport import hybrid_key, tick_key
    from vehicle_node.config import VehicleConfig
    from vehicle_node.inbox import Arrival
    from vehicle_node.intake import Intake

    t0 = 1_000_000_000
    intake = Intake(VehicleConfig(scene="s"), Timeline("lockstep", t0_us=t0, epoch_wall_us=0))

    def arrive(key: str, message) -> None:
        intake.take_in(Arrival(key, encode(message).payload, None, 0), t0 + 1_000_000)

    for unit, times in (("rsu-1", (100_000, 600_000)), ("rsu-0", (300_000,))):
        for seq, t in enumerate(times):
            arrive(hybrid_key("s", unit), HybridFrame(unit, seq, t0 + t, np.eye(4)))
    arrive(tick_key("s", "rsu-0"), Tick("rsu-0", 0, t0 + 300_000, True, False))
    assert not intake.wire.clock_reached(t0 + 300_000, 2)   # rsu-1 has not ticked yet
    arrive(tick_key("s", "rsu-1"), Tick("rsu-1", 0, t0 + 100_000, True, False))
    assert not intake.wire.clock_reached(t0 + 300_000, 2) and intake.wire.clock_reached(t0 + 100_000, 2)
    arrive(tick_key("s", "rsu-1"), Tick("rsu-1", 1, t0 + 600_000, True, True))
    assert intake.wire.clock_reached(t0 + 300_000, 2)
    assert [(h.frame.sender, h.frame.seq) for h in intake.newest_usable(t0 + 400_000)] == [("rsu-0", 0), ("rsu-1", 0)]
    assert [(h.frame.sender, h.frame.seq) for h in intake.newest_usable(t0 + 700_000)] == [("rsu-0", 0), ("rsu-1", 1)]


def test_two_linked_routers_carry_a_unit_s_frames_to_a_vehicle_on_the_other():
    """A longer road: router B links to router A; a publisher on A reaches a subscriber on B."""
    a, b = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    routers = [NodeProcess([sys.executable, "-m", "protocol.router", "--listen", a])]
    try:
        routers[0].wait_for(r"routing as", 30)
        routers.append(NodeProcess([sys.executable, "-m", "protocol.router", "--listen", b, "--connect", a]))
        routers[1].wait_for(r"routing as .*linked to", 30)
        got = queue.Queue()
        key = hybrid_key("road", "rsu-0")
        with open_session(zenoh_config("client", [], [b])) as vehicle, \
                open_session(zenoh_config("client", [], [a])) as unit:
            subscriber = vehicle.declare_subscriber(key, lambda sample: got.put(sample.payload.to_bytes()))  # noqa: F841
            publisher = unit.declare_publisher(key)
            matched = threading.Event()   # the subscription has reached the publisher's router
            listener = publisher.declare_matching_listener(lambda status: status.matching and matched.set())  # noqa: F841
            assert publisher.matching_status.matching or matched.wait(10)
            publisher.put(b"frame")
            assert got.get(timeout=10) == b"frame"
        for router in routers:
            router.send_signal(signal.SIGTERM)
            assert router.wait(30) == 130 and "cpu" in router.output
    finally:
        for router in routers:
            router.stop()


@dataclass
class Blind:
    """A vehicle backend that sees nothing: every object it fuses comes from the units."""

    reads_points: ClassVar[bool] = False
    weights_stack: ClassVar[str] = "emulated"

    def read(self, frame: SensorFrame) -> SensorFrame:
        return frame

    def perceive(self, frame: SensorFrame) -> Detections:
        return Detections.empty()

    def obstacles(self, frame: SensorFrame) -> np.ndarray:
        return np.zeros((0, 7))

    def summary(self) -> dict:
        return {"backend": "blind"}


def test_a_vehicle_that_sees_nothing_fuses_each_unit_s_queries_into_the_last_ones():
    """With no own detection, the first unit's queries become the vehicle's rows and the second
    unit's car fuses into them (one row, not two); rows each unit alone saw are kept."""
    qm = QueryModules.load()
    car = Detections(np.array([[12.0, 2.0, -1.0, 4.5, 1.9, 1.6, 0.3]]), np.array([[4.0, 1.0]]), np.array([0.9]),
                     np.array([0]), np.array([5]))
    other = Detections(np.array([[30.0, -6.0, -1.0, 4.4, 1.8, 1.5, 1.2]]), np.zeros((1, 2)), np.array([0.8]),
                       np.array([0]), np.array([9]))

    def unit(sender: str, dets: Detections) -> UnitView:
        queries, refs = qm.encode_agents(dets)
        agents = AgentChannel(queries, refs, dets.track_ids.astype(np.int32), dets.scores.astype(np.float32),
                              dets.classes.astype(np.uint8))
        return UnitView(HybridFrame(sender, 0, 1_000_000, np.eye(4), agents, fusion="univ2x"), np.eye(4))

    pipeline = VehiclePipeline("univ2x", None, 0, Blind())
    scene = pipeline.fuse(SensorFrame("vehicle", "000001", np.eye(4), 1_000_000),
                          [unit("rsu-0", car), unit("rsu-1", Detections.concatenate([car, other]))])
    assert len(scene.detections) == 2 and scene.from_infra.all()
    np.testing.assert_allclose(np.sort(scene.detections.boxes[:, 0]), [12.0, 30.0], atol=0.5)

"""Benchmark: what the project's transport path adds to a raw Zenoh put and receive of the same bytes.

    python bench/transport.py [--quick] [--count N] [--json PATH]

Two OS processes over loopback TCP, as the nodes run: this one publishes (the infra-node's
session config, listening), a spawned one receives (the vehicle-node's, connecting); both
sessions come from ``protocol.transport.open_session``, so shared memory and multicast scouting
are off as in the nodes. Two OS processes rather than two sessions in one: in one process both
ends would share one interpreter lock and one zenoh runtime, which the deployment never does.

Per message, one-way, from just before ``put`` to:
    raw        the receiver's subscriber callback holding the payload as bytes;
    unchecked  the least any decoder of this format does, in that callback: unpack the message
               and its channels, inflate the dense maps and view the arrays, checking nothing
               (the floor under the project's path, without its hand-off and its validation);
    project    a decoded, validated HybridFrame: the infra-node's publisher (BLOCK, DATA) on the
               hybrid key, the vehicle-node's ``Inbox`` (callback, hand-off to the receiving
               thread), then ``protocol.codec.decode``.
All variants use the same publisher QoS, so the differences are the receive paths; the
receiver also times the project's decode, which splits its difference into the hand-off to
the receiving thread and the decode itself.
They take turns message by message, in an order reversed every round (ABC CBA), one message
in flight at a time: the receiver
acknowledges each with its arrival time before the next is sent, and an 8-byte id in the
attachment (on both variants) pairs acknowledgements with messages.

The clock is CLOCK_MONOTONIC (``time.clock_gettime_ns``): one clock for every process of a Linux
host, never stepped by NTP, so a time taken in the receiver minus one taken here is a one-way
latency. Payloads: the largest univ2x hybrid frame HybridProducer builds on the scene, and
frames with 10, 100 and 200 placed agents (``common.BenchScene``).
"""
from __future__ import annotations

import argparse
import multiprocessing
import struct
import threading
import time

import msgpack
import numpy as np
import zenoh
import zstandard
from common import (BENCH_SCENE, BENCH_SEED, QUICK_SCENE, RSU_ID, BenchScene, add_output_arguments, machine,
                    machine_line, percentiles_with_count, write_results)

from evaluation.pair import free_port
from evaluation.table import markdown_table
from infra_node.producer import HybridProducer
from protocol.codec import decode, encode
from protocol.messages import CHANNEL_TYPES, HybridFrame, WireError
from protocol.transport import INFRA, VEHICLE, ZenohSettings, add_zenoh_arguments, hybrid_key, open_session
from scenarios.dataset import INFRASTRUCTURE
from vehicle_node.inbox import Inbox

VARIANTS = ("raw", "unchecked", "project")
PROJECT_PARTS = ("before_decode", "decode")
PAYLOAD_AGENTS = (10, 100, 200)
KEYS = {"raw": "bench/transport/raw", "unchecked": "bench/transport/unchecked",
        "project": hybrid_key(BENCH_SCENE, RSU_ID)}
ACK_KEY, STOP_KEY = "bench/transport/ack", "bench/transport/stop"
QOS = {"congestion_control": zenoh.CongestionControl.BLOCK, "priority": zenoh.Priority.DATA}  # the infra-node's
READY = b"ready"
ACK = struct.Struct("<QQQ?")  # message id, arrival time (ns), decode time (ns), decoded and valid
MESSAGE_ID = struct.Struct("<Q")
WARMUP_MESSAGES = 10          # per variant and payload, left out: the first ones of a new size run slower
QUICK_COUNT, FULL_COUNT = 10, 300
GAP_S = 0.01                  # between messages, so that none waits behind the previous one
ACK_TIMEOUT_S = 2.0           # a message not acknowledged by then counts as lost (as does one that is not valid)
PAYLOAD_TIMEOUT_S = 120.0     # a payload's messages stop here, however many are left (``n`` says how many counted)
CONNECT_TIMEOUT_S = 20.0
RECEIVER_LIFETIME_S = 600.0   # the receiver leaves by itself after this, whatever happens here
PAYLOAD_FRAMES = 5            # placed-agent frames built, so that tracks have velocities; the largest is sent


def now_ns() -> int:
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def session_args(role: str, flags: list[str]) -> ZenohSettings:
    """The zenoh flags as a node parses them, so that ``open_session`` builds the node's config."""
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    return ZenohSettings.of_args(parser.parse_args(flags), role)


# --- the receiving process ------------------------------------------------------------------------
def unchecked_arrays(payload: bytes, decompressor: zstandard.ZstdDecompressor) -> list[np.ndarray]:
    """Every array of a hybrid frame, as any decoder of the format must at least produce them."""
    arrays = []
    document = msgpack.unpackb(payload)
    for name, channel in CHANNEL_TYPES.items():
        if isinstance(document.get(name), bytes):
            for field, value in msgpack.unpackb(document[name]).items():
                if isinstance(value, dict):
                    data = value["data"]
                    if channel.ARRAYS[field].compressed:
                        data = decompressor.decompress(data)
                    arrays.append(np.frombuffer(data, value["dtype"]).reshape(value["shape"]))
    return arrays


def receive(endpoint: str) -> None:
    """Acknowledge every raw and unchecked message from its callback and every project message once decoded."""
    with open_session(session_args(VEHICLE, ["--connect", endpoint])) as session:
        acks = session.declare_publisher(ACK_KEY, **QOS)
        inbox, stop = Inbox(), threading.Event()
        decompressor = zstandard.ZstdDecompressor()  # used on one callback thread only

        def on_raw(sample: zenoh.Sample) -> None:
            sample.payload.to_bytes()
            arrived = now_ns()
            acks.put(ACK.pack(MESSAGE_ID.unpack(sample.attachment.to_bytes())[0], arrived, 0, True))

        def on_unchecked(sample: zenoh.Sample) -> None:
            valid = len(unchecked_arrays(sample.payload.to_bytes(), decompressor)) > 0
            arrived = now_ns()
            acks.put(ACK.pack(MESSAGE_ID.unpack(sample.attachment.to_bytes())[0], arrived, 0, valid))

        def on_stop(sample: zenoh.Sample) -> None:
            stop.set()
            inbox.notify()

        subscribers = [session.declare_subscriber(KEYS["project"], inbox.on_sample),  # noqa: F841 - kept alive
                       session.declare_subscriber(KEYS["raw"], on_raw),
                       session.declare_subscriber(KEYS["unchecked"], on_unchecked),
                       session.declare_subscriber(STOP_KEY, on_stop)]
        deadline = time.monotonic() + RECEIVER_LIFETIME_S
        while not acks.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        acks.put(READY)
        while not stop.is_set() and time.monotonic() < deadline:
            inbox.wait(0.05)
            for item in inbox.drain():
                started = now_ns()
                try:
                    valid = isinstance(decode(item.payload)[0], HybridFrame)
                except WireError:
                    valid = False
                decoded = now_ns()
                acks.put(ACK.pack(MESSAGE_ID.unpack(item.attachment)[0], decoded, decoded - started, valid))


# --- the publishing process ---------------------------------------------------------------------
class Acknowledgements:
    """The receiver's acknowledgements, by message id."""

    def __init__(self, session: zenoh.Session):
        self._cond = threading.Condition()
        self._arrived: dict[int, tuple[int, int, bool]] = {}
        self.ready = threading.Event()
        self._subscriber = session.declare_subscriber(ACK_KEY, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        if data == READY:
            self.ready.set()
            return
        message_id, *arrival = ACK.unpack(data)
        with self._cond:
            self._arrived[message_id] = tuple(arrival)
            self._cond.notify_all()

    def wait(self, message_id: int, timeout_s: float) -> tuple[int, int, bool] | None:
        """(arrival ns, decode ns, valid) of a message, or None if it was not acknowledged in time."""
        with self._cond:
            self._cond.wait_for(lambda: message_id in self._arrived, timeout_s)
            return self._arrived.pop(message_id, None)


def _wait_until(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


def time_payload(publishers: dict, acks: Acknowledgements, payload: bytes, count: int, ids) -> dict:
    """One-way milliseconds of ``count`` messages per variant, interleaved ABC CBA; for the project
    path also the part before decode (callback and hand-off) and the decode."""
    latencies: dict[str, list[float]] = {v: [] for v in (*VARIANTS, *PROJECT_PARTS)}
    lost = dict.fromkeys(VARIANTS, 0)
    deadline = time.monotonic() + PAYLOAD_TIMEOUT_S
    for i in range(WARMUP_MESSAGES + count):
        if time.monotonic() > deadline:
            break
        for variant in VARIANTS if i % 2 == 0 else VARIANTS[::-1]:
            message_id = next(ids)
            sent = now_ns()
            publishers[variant].put(payload, attachment=MESSAGE_ID.pack(message_id))
            ack = acks.wait(message_id, ACK_TIMEOUT_S)
            if ack is None or not ack[2]:
                lost[variant] += 1
            elif i >= WARMUP_MESSAGES:
                arrived_ns, decode_ns, _ = ack
                latencies[variant].append((arrived_ns - sent) / 1e6)
                if variant == "project":
                    latencies["before_decode"].append((arrived_ns - decode_ns - sent) / 1e6)
                    latencies["decode"].append(decode_ns / 1e6)
            time.sleep(GAP_S)
    if not all(latencies[v] for v in VARIANTS):
        raise RuntimeError(f"a variant had no acknowledged message (lost: {lost})")
    figures = {v: percentiles_with_count(latencies[v]) | {"lost": lost[v]} for v in VARIANTS}
    figures["project"] |= {part: percentiles_with_count(latencies[part]) for part in PROJECT_PARTS}
    return {"bytes": len(payload), **figures, "ratio_p50": figures["project"]["p50"] / figures["raw"]["p50"],
            "unchecked_ratio_p50": figures["unchecked"]["p50"] / figures["raw"]["p50"],
            "overhead_p50_ms": figures["project"]["p50"] - figures["raw"]["p50"]}


def measure(payloads: dict[str, bytes], count: int) -> dict[str, dict]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(session_args(INFRA, ["--listen", endpoint])) as session:
        acks = Acknowledgements(session)
        publishers = {v: session.declare_publisher(key, **QOS) for v, key in KEYS.items()}
        stop = session.declare_publisher(STOP_KEY)
        receiver = multiprocessing.get_context("spawn").Process(target=receive, args=(endpoint,), daemon=True)
        receiver.start()  # spawn, not fork: a child forked from a process with a zenoh session breaks
        try:
            def connected() -> bool:
                return acks.ready.is_set() and all(p.matching_status.matching for p in publishers.values())

            if not _wait_until(connected, CONNECT_TIMEOUT_S):
                raise RuntimeError(f"the receiver did not connect within {CONNECT_TIMEOUT_S:g} s")
            ids = iter(range(1, 1 << 62))
            return {name: time_payload(publishers, acks, payload, count, ids) for name, payload in payloads.items()}
        finally:
            stop.put(b"")
            receiver.join(timeout=10)
            if receiver.is_alive():
                receiver.kill()
                receiver.join()


# --- payloads -----------------------------------------------------------------------------------
def largest_payload(scene: BenchScene, pairs) -> bytes:
    """The largest univ2x frame a fresh producer builds over ``pairs`` (each one perceived, as the node does)."""
    producer = HybridProducer(scene.dataset, scene.sequence, RSU_ID, BENCH_SEED,
                              scene.perception(INFRASTRUCTURE, BENCH_SEED))
    largest = b""
    for seq, pair in enumerate(pairs):
        capture = producer.perceive(pair.infra)
        payload = encode(producer.frame(seq, pair.infra, capture)).payload
        largest = max(largest, payload, key=len)
    return largest


def hybrid_payloads(scene_name: str) -> dict[str, bytes]:
    scene = BenchScene.open(scene_name)
    scene.stage_file_labels()
    payloads = {"scene frame": largest_payload(scene, scene.pairs)}
    for n in PAYLOAD_AGENTS:
        scene.stage_agents(n, BENCH_SEED + n)
        payloads[f"{n} agents"] = largest_payload(scene, scene.pairs[:PAYLOAD_FRAMES])
    return payloads


def _cell(figure: dict) -> str:
    return f"{figure['p50']:.3f} / {figure['p95']:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=None,
                        help=f"messages per variant and payload (default {FULL_COUNT}, --quick {QUICK_COUNT})")
    add_output_arguments(parser, "transport")
    args = parser.parse_args()
    count = args.count or (QUICK_COUNT if args.quick else FULL_COUNT)
    description = machine()
    scene = QUICK_SCENE if args.quick else BENCH_SCENE
    results = measure(hybrid_payloads(scene), count)
    print(f"One-way publish to receive over loopback TCP, two processes, {count} messages per variant, "
          f"interleaved ({machine_line(description)})\n")
    print(markdown_table(["payload", "kB", "raw ms", "unchecked ms", "project ms", "ratio p50 unchecked / project",
                          "project before decode ms", "decode ms", "lost raw / unchecked / project"],
                         [[name, f"{r['bytes'] / 1e3:.1f}", _cell(r["raw"]), _cell(r["unchecked"]), _cell(r["project"]),
                           f"{r['unchecked_ratio_p50']:.2f} / {r['ratio_p50']:.2f}",
                           _cell(r["project"]["before_decode"]), _cell(r["project"]["decode"]),
                           " / ".join(str(r[v]["lost"]) for v in VARIANTS)] for name, r in results.items()]))
    print("\nms as p50 / p95; target: project p50 <= 1.5 x raw p50")
    write_results(args.json, {"bench": "transport", "scene": scene, "quick": args.quick, "count": count,
                              "warmup_messages": WARMUP_MESSAGES, "gap_s": GAP_S, "clock": "CLOCK_MONOTONIC",
                              "processes": 2, "target_ratio_p50": 1.5, "machine": description, "payloads": results})


if __name__ == "__main__":
    main()

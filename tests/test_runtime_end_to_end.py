"""The two nodes as separate OS processes over Zenoh on loopback, end to end.

Each step waits for what a node says (a log line, its exit), with a bounded time-out: never
for a guessed time. Speed (how soon a restarted infrastructure is fused again) is measured by
``bench/restart.py``, not asserted here."""
from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import sys
import time

import cv2
import pytest

from evaluation.pair import NodeProcess, free_port, run_pairs
from infra_node.cli import parse as parse_infra
from evaluation.reports import SCHEMA_VERSION, VehicleReport
from models.learned.queries import MODULES
from models.learned.weights import read as read_weights
from models.learned.weights import save as save_weights
from models.learned.weights import weights_dir
from scenarios.resolve import resolve_scene
from vehicle_node.cli import parse as parse_vehicle

SCENE = "occluded-crossing@6s"   # the scene's first seconds: what these runs check needs no more
WHOLE_SCENE = "occluded-crossing"   # a restart needs room in the scene for the new node to start
LINK = ["--latency-ms", "100", "--jitter-ms", "30", "--drop", "0.2", "--seed", "3"]
# the same perception noise (seed 3), over a link that also loses in bursts and duplicates
BURSTY_LINK = ["--drop", "0.2", "--burst", "3", "--duplicate", "0.3", "--seed", "3"]
LINE_TIMEOUT_S = 60.0   # for any one line a node should print, however busy the machine
FUSED = r"^vehicle-node: t_v \d+: .*infra seq (\d+)"
GONE = r"infrastructure gone at scene time"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Every lockstep run of this module, two at a time (lockstep: the same results as alone)."""
    out = tmp_path_factory.mktemp("runs")
    resolve_scene(SCENE)  # generate the scene once, before the processes ask for it
    fusion = {mode: {"infra_args": ["--fusion", mode], "vehicle_args": ["--fusion", mode]}
              for mode in ("late", "early")}
    arguments = {"univ2x": {"vehicle_args": ["--fusion", "univ2x", *LINK, "--record", str(out / "univ2x.rec")]},
                 "none": {"vehicle_args": ["--fusion", "none", *BURSTY_LINK]},
                 # started the other way round, and the vehicle asks the infrastructure what to replay
                 "again": {"vehicle_args": ["--fusion", "univ2x", *LINK], "vehicle_first": True,
                           "vehicle_told_scene": False},
                 **fusion,
                 "otherwise": {"infra_args": ["--fusion", "late"], "vehicle_args": ["--fusion", "univ2x"]}}
    done = run_pairs({name: {"scene": SCENE, "out_dir": out, "tag": name, **a} for name, a in arguments.items()})
    return {**done, "recording": out / "univ2x.rec"}


def _frames_in_scene(scene: str) -> int:
    resolved = resolve_scene(scene)
    return len(resolved.open().sequence_frames("vehicle", resolved.sequence))


def test_every_vehicle_frame_is_accounted_for(runs):
    frames = runs["univ2x"].vehicle.frames
    n = _frames_in_scene(SCENE)
    assert frames.vehicle == n
    assert frames.with_infra + frames.without_infra == n
    assert frames.with_infra > n // 2 and runs["none"].vehicle.frames.with_infra == 0


def test_the_vehicle_says_how_far_it_trusted_and_where_it_placed_every_unit_frame_it_fused(runs):
    vehicle = runs["univ2x"].vehicle
    trust, placed = vehicle.trust_by_unit["rsu-0"], vehicle.placement_by_unit["rsu-0"]
    assert trust.frames == placed.frames == vehicle.wire.by_sender["rsu-0"].frames_used > 0
    assert 0.0 <= trust.rows_min <= trust.rows_p50 <= 1.0 and 0.0 <= trust.pairs_min <= trust.pairs_p50 <= 1.0
    assert 0 < placed.confirmed <= placed.frames and placed.corrected <= placed.confirmed
    assert vehicle.age_trust and vehicle.pose_correction
    assert runs["none"].vehicle.trust_by_unit == runs["none"].vehicle.placement_by_unit == {}


def test_bytes_received_are_what_was_sent_minus_what_the_link_dropped(runs):
    infra, vehicle = runs["univ2x"].infra, runs["univ2x"].vehicle
    wire, link = vehicle.wire, vehicle.link
    # unbudgeted, every publish slot sends a frame; and the link model did drop some
    assert infra.messages_sent == infra.ticks_sent > 10 and link.messages_dropped > 0
    assert wire.messages_lost == 0 and wire.messages_rejected == {} and wire.channels_rejected == {}
    # an honest infrastructure trips none of the plausibility checks that drop things
    assert vehicle.plausibility.counts == {
        "pose_jump": 0, "pose_settled": 0, "agents_outside_coverage": 0, "agents_impossible_speed": 0}
    assert wire.bytes_received == infra.bytes_sent - link.bytes_dropped
    assert wire.messages_received == infra.messages_sent - link.messages_dropped
    assert sum(wire.bytes_by_channel.values()) == wire.bytes_received
    assert wire.bps == pytest.approx(wire.bytes_received / wire.scene_seconds)
    sizes = [m.bytes for m in infra.sent]
    assert min(sizes) <= wire.bytes_per_message.p50 <= wire.bytes_per_message.max <= max(sizes)
    lat = vehicle.latency_ms
    assert 70.0 <= lat.p50 <= lat.p95 <= lat.max  # at least the link's latency minus its jitter


def test_bursts_and_duplicates_on_the_link_are_counted_and_never_used_twice(runs):
    run = runs["none"]  # counting on the wire does not depend on what the vehicle fuses
    wire, link, sent = run.vehicle.wire, run.vehicle.link, run.infra.messages_sent
    assert link.burst == 3 and link.messages_dropped > 0 and wire.messages_rejected["duplicate_seq"] > 0
    assert wire.messages_received == sent - link.messages_dropped
    assert wire.messages_arrived == sent + wire.messages_rejected["duplicate_seq"]
    assert wire.bytes_received == run.infra.bytes_sent - link.bytes_dropped


def test_fusion_sees_what_the_ego_cannot(runs):
    fused, alone = runs["univ2x"].vehicle.metrics.detection, runs["none"].vehicle.metrics.detection
    assert fused.car_recall > alone.car_recall
    assert fused.car_ap > alone.car_ap


def test_lockstep_runs_are_identical_whatever_the_start_order(runs):
    a, b = runs["univ2x"].vehicle, runs["again"].vehicle
    assert b.scene == SCENE and "asking the infrastructure" in runs["again"].vehicle_log
    assert (a.frames, a.metrics, a.latency_ms, a.link, a.wire) == (b.frames, b.metrics, b.latency_ms, b.link, b.wire)


def _summary(log: str, node: str) -> dict[str, str]:
    """The rows of the summary a node's log ends with."""
    rows = {}
    for line in log[log.rindex(f"{node}: summary\n"):].splitlines()[1:]:
        if not line.startswith(f"{node}:   "):
            break
        name, value = re.split(r"\s{2,}", line.removeprefix(f"{node}:").strip(), maxsplit=1)
        rows[name] = value
    return rows


def test_both_nodes_end_with_a_summary_of_their_reports(runs):
    run = runs["univ2x"]
    vehicle, frames, metrics = _summary(run.vehicle_log, "vehicle-node"), run.vehicle.frames, run.vehicle.metrics
    latency = run.vehicle.latency_ms
    assert vehicle["frames"] == (f"{frames.vehicle} of {frames.in_sequence}: {frames.with_infra} with "
                                 f"infrastructure, {frames.without_infra} without")
    assert vehicle["received"].startswith(f"{run.vehicle.wire.bps:.0f} B/s")
    assert vehicle["latency"] == f"p50 {latency.p50:.0f} ms, p95 {latency.p95:.0f} ms"
    assert vehicle["car AP"] == f"{metrics.detection.car_ap:.3f}"
    assert vehicle["collision rate"].startswith(f"{metrics.planning.collision_rate['avg']:.2f} %")
    assert vehicle["report"].endswith("univ2x.vehicle.json")
    infra = _summary(run.infra_log, "infra-node")
    assert infra["frames"] == f"{run.infra.captures} captured, {run.infra.messages_sent} sent"
    assert infra["report"].endswith("univ2x.infra.json")


def test_an_unauthenticated_link_is_said_loudly(runs):
    run = runs["univ2x"]  # neither --key nor --trust
    assert "UNAUTHENTICATED" in run.vehicle_log and "UNSIGNED" in run.infra_log
    assert run.vehicle.link.authenticated is False


def test_a_recorded_run_replays_offline_with_identical_results(runs, tmp_path):
    replayed, broken = tmp_path / "replayed.json", tmp_path / "broken.rec"
    broken.write_bytes(b"not a recording")
    vehicle = [sys.executable, "-m", "vehicle_node.cli", "--replay"]
    dump, video = tmp_path / "frames.jsonl", tmp_path / "bev.avi"
    replay = NodeProcess([*vehicle, str(runs["recording"]), "--clock", "lockstep", "--report", str(replayed), *LINK,
                          "--dump", str(dump), "--video", str(video)])
    refused = NodeProcess([*vehicle, str(broken)])  # beside it: both only read
    try:
        assert replay.wait(120) == 0, replay.output[-2000:]
        assert refused.wait(60) == 2 and "broken.rec" in refused.output and "Traceback" not in refused.output
    finally:
        replay.stop()
        refused.stop()
    again, recorded = VehicleReport.from_json(replayed.read_text()), runs["univ2x"].vehicle
    for part in ("frames", "metrics", "latency_ms", "link", "wire"):
        assert getattr(again, part) == getattr(recorded, part), part
    # the replay's observers: a line per scored frame, and a video frame per frame
    records = [json.loads(line) for line in dump.read_text().splitlines()]
    assert len(records) == again.frames.vehicle - again.not_counted.frames_without_ground_truth
    assert sum(r["infra_seq"] is not None for r in records) > 0
    written = next(tmp_path.glob("bev.*"))   # (mp4 where this OpenCV writes it, else avi)
    capture = cv2.VideoCapture(str(written))
    try:
        assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == again.frames.vehicle
    finally:
        capture.release()


@contextlib.contextmanager
def realtime_pair(scene: str, report, rate: float, *vehicle_args: str):
    """An infra-node and a vehicle-node replaying ``scene`` in realtime at ``rate``, both verbose;
    ``nodes["restart_infra"](*extra)`` starts another infra-node on the same endpoint. Every
    process the block starts is killed at its end if it still runs."""
    resolve_scene(scene)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    infra_args = [sys.executable, "-m", "infra_node.cli", "--scene", scene, "--rate", str(rate), "--verbose",
                  "--listen", endpoint]
    nodes = {"infra": NodeProcess(infra_args),
             "vehicle": NodeProcess([sys.executable, "-m", "vehicle_node.cli", "--scene", scene, "--verbose",
                                     "--report", str(report), "--connect", endpoint, *vehicle_args])}
    nodes["restart_infra"] = lambda *extra: NodeProcess([*infra_args, *extra])
    try:
        yield nodes
    finally:
        for node in nodes.values():
            if isinstance(node, NodeProcess):
                node.stop()


def test_ctrl_c_exits_within_a_second():
    resolve_scene(SCENE)
    waiting = {"waiting for a vehicle": ["infra_node.cli", "--scene", SCENE, "--listen"],  # each on its own
               "waiting up to 30 s": ["vehicle_node.cli", "--scene", SCENE, "--wait-infra", "30", "--connect"]}
    nodes = {ready: NodeProcess([sys.executable, "-m", *args, f"tcp/127.0.0.1:{free_port()}"])
             for ready, args in waiting.items()}
    try:
        for ready, node in nodes.items():
            node.wait_for(ready, LINE_TIMEOUT_S)  # started, waiting for its peer
            start = time.monotonic()
            node.send_signal(signal.SIGINT)
            assert node.wait(10) in (0, 130)
            assert time.monotonic() - start < 1.0
    finally:
        for node in nodes.values():
            node.stop()


def test_the_vehicle_goes_on_when_the_infrastructure_vanishes(tmp_path):
    report, dump = tmp_path / "vehicle.json", tmp_path / "frames.jsonl"
    with realtime_pair(SCENE, report, 2, "--dump", str(dump)) as nodes:
        nodes["vehicle"].wait_for(FUSED, LINE_TIMEOUT_S)  # it fuses the infrastructure's frames
        nodes["infra"].proc.kill()
        assert nodes["vehicle"].wait(LINE_TIMEOUT_S) == 0
    result = VehicleReport.from_json(report.read_text())
    [(gone, back)] = result.link.outages
    assert 0.0 < gone < result.wire.scene_seconds and back is None  # it never came back
    assert result.frames.with_infra > 0 and result.frames.without_infra > 0
    assert result.frames.vehicle == result.frames.in_sequence  # it drove the scene to its end
    # ego-only from the frame the vehicle noticed, though what it held was not yet too old to use
    records = [json.loads(line) for line in dump.read_text().splitlines()]
    after = [r for r in records if r["scene_s"] >= gone]
    assert after and all(r["infra_seq"] is None for r in after)
    assert any(r["infra_seq"] is not None for r in records)


def test_sigterm_still_writes_the_report_atomically(tmp_path):
    report = tmp_path / "vehicle.json"
    with realtime_pair(SCENE, report, 2) as nodes:
        nodes["vehicle"].wait_for(FUSED, LINE_TIMEOUT_S)  # into the replay
        nodes["vehicle"].send_signal(signal.SIGTERM)
        assert nodes["vehicle"].wait(30) == 130
    assert json.loads(report.read_text())["schema_version"] == SCHEMA_VERSION
    result = VehicleReport.from_json(report.read_text())
    assert result.interrupted and 0 < result.frames.vehicle < result.frames.in_sequence
    assert result.not_counted.frames_not_processed == result.frames.in_sequence - result.frames.vehicle
    assert not list(tmp_path.glob("*.tmp"))


def test_a_restarted_infrastructure_rejoins_the_running_timeline(tmp_path):
    report, dump = tmp_path / "vehicle.json", tmp_path / "frames.jsonl"
    with realtime_pair(WHOLE_SCENE, report, 1, "--dump", str(dump)) as nodes:
        vehicle = nodes["vehicle"]
        fused, _, _ = vehicle.wait_for(FUSED, LINE_TIMEOUT_S)
        nodes["infra"].proc.kill()
        gone, _, _ = vehicle.wait_for(GONE, LINE_TIMEOUT_S, start=fused)
        second = nodes["second"] = nodes["restart_infra"]()
        _, _, joined = second.wait_for(r"joining the running timeline at scene time ([\d.]+) s", LINE_TIMEOUT_S)
        vehicle.wait_for(FUSED, LINE_TIMEOUT_S, start=gone)  # its frames fused
        vehicle.send_signal(signal.SIGTERM)  # the rest of the scene would show nothing more
        assert vehicle.wait(30) == 130
    result = VehicleReport.from_json(report.read_text())
    [(gone_s, back_s)] = result.link.outages
    assert back_s is not None and 0.0 < gone_s < back_s
    assert float(joined.group(1)) > gone_s  # it joined mid-scene rather than starting over
    assert "duplicate_seq" not in result.wire.messages_rejected
    records = [json.loads(line) for line in dump.read_text().splitlines()]
    before = [r["infra_seq"] for r in records if r["scene_s"] < gone_s and r["infra_seq"] is not None]
    since = [r["infra_seq"] for r in records if r["scene_s"] >= back_s and r["infra_seq"] is not None]
    assert before and since and min(since) > max(before)  # no sequence number used again


def test_baselines_are_real_wire_modes(runs):
    univ2x, late, early = runs["univ2x"], runs["late"], runs["early"]
    n = _frames_in_scene(SCENE)
    assert late.infra.fusion == "late" and early.infra.fusion == "early"
    for run in (late, early):
        assert run.vehicle.frames.with_infra > n * 5 // 6 and run.vehicle.wire.messages_rejected == {}
    bps = {name: run.vehicle.wire.bps_by_channel for name, run in
           (("univ2x", univ2x), ("late", late), ("early", early))}
    assert bps["late"]["boxes"] > 0 and bps["late"]["agents"] == bps["late"]["occupancy"] == 0
    assert bps["early"]["features"] > 0 and bps["early"]["boxes"] == bps["early"]["agents"] == 0
    assert bps["early"]["points"] == 0   # the emulated backend reads no points: the map, as it renders it
    # what crossed the wire, measured: dense features cost far more than boxes or queries
    assert early.vehicle.wire.bps > 20 * univ2x.infra.bps > 20 * late.vehicle.wire.bps
    assert late.vehicle.metrics.detection.car_recall > runs["none"].vehicle.metrics.detection.car_recall


def test_a_vehicle_fusing_otherwise_says_so_and_counts_it(runs):
    run = runs["otherwise"]
    assert run.vehicle.wire.messages_rejected == {"fusion_mismatch": run.infra.messages_sent}
    assert run.vehicle.frames.with_infra == 0
    assert "sends late frames but this vehicle fuses univ2x" in run.vehicle_log


def test_a_vehicle_refuses_queries_made_with_other_query_modules(tmp_path):
    """The infrastructure's spec names its query modules; a vehicle with others stops at start."""
    other = tmp_path / "weights"
    shutil.copytree(weights_dir(), other)
    state, meta = read_weights("queries", list(MODULES))
    save_weights("queries", state, {**meta, "retrained": True}, other)   # the same arrays, another file
    resolve_scene(SCENE)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    infra = NodeProcess([sys.executable, "-m", "infra_node.cli", "--scene", SCENE, "--listen", endpoint],
                        env={**os.environ, "V2X_WEIGHTS": str(other)})
    vehicle = NodeProcess([sys.executable, "-m", "vehicle_node.cli", "--scene", SCENE, "--connect", endpoint,
                           "--wait-infra", str(LINE_TIMEOUT_S), "--report", str(tmp_path / "vehicle.json")])
    try:
        vehicle.wait_for("encodes its queries with the modules [0-9a-f]{16}, this vehicle decodes with", LINE_TIMEOUT_S)
        assert vehicle.wait(LINE_TIMEOUT_S) != 0 and not (tmp_path / "vehicle.json").exists()
    finally:
        for node in (infra, vehicle):
            node.stop()



@pytest.mark.parametrize("node, flag", [("infra", "--rsu-id"), ("vehicle", "--vehicle-id")])
@pytest.mark.parametrize("value", ["", "a/b", "rsu*", "x?", "#1", "$"])
def test_a_node_id_that_is_not_one_key_chunk_is_refused_naming_it(node, flag, value, capsys):
    parse = {"infra": parse_infra, "vehicle": parse_vehicle}[node]
    with pytest.raises(SystemExit) as refused:
        parse(["--scene", SCENE, flag, value])
    assert refused.value.code == 2 and f"{flag}: {value!r} is not one key chunk" in capsys.readouterr().err
    assert parse(["--scene", SCENE, flag, "rsu-7"]) is not None

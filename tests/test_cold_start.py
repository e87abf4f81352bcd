"""A lockstep pair from an empty scene cache: a unit that is still getting ready (generating its
scene with its point clouds, loading its weights) says so at once, the vehicle waits for it, and
the report is the same whatever the cache and the machine's speed."""
from __future__ import annotations

import os
import sys

from evaluation.pair import NodeProcess, free_port
from evaluation.reports import VehicleReport

LINE_TIMEOUT_S = 60.0   # for any one line a node should print, however busy the machine

COLD_SCENE = "left-turn:2026@2s"   # an unseen seed, generated with its point clouds in each run's own empty cache
GETTING_READY = r"^infra-node: getting ready: resolving scene"


def _cold_lockstep_run(out, tag: str) -> tuple[VehicleReport, str]:
    """A lockstep pair from an empty scene and perception cache, over the link of the issue's
    trial; the vehicle gives a silent unit 1 s, so that only a unit saying it is getting ready
    keeps it waiting while the unit generates the scene and loads its weights."""
    env = {**os.environ, "V2X_SCENE_CACHE": str(out / f"{tag}-scenes"), "V2X_PERCEPTION_CACHE": str(out / tag),
           "V2X_SCENE_POINTCLOUDS": "1"}
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = ["--scene", COLD_SCENE, "--clock", "lockstep"]
    infra = NodeProcess([sys.executable, "-m", "infra_node.cli", *common, "--listen", endpoint], env=env)
    vehicle = None
    try:
        infra.wait_for(GETTING_READY, LINE_TIMEOUT_S)   # its queryable answers from here on
        vehicle = NodeProcess([sys.executable, "-m", "vehicle_node.cli", *common, "--connect", endpoint,
                               "--wait-infra", "1", "--latency-ms", "200", "--jitter-ms", "50", "--drop", "0.1",
                               "--report", str(out / f"{tag}.json")], env=env)
        assert vehicle.wait(240) == 0 and infra.wait(60) == 0, vehicle.output[-3000:] + infra.output[-3000:]
    finally:
        for node in (infra, vehicle):
            if node is not None:
                node.stop()
    return VehicleReport.from_json((out / f"{tag}.json").read_text()), vehicle.output


def test_lockstep_gives_the_same_report_from_an_empty_cache_however_long_the_unit_takes_to_get_ready(tmp_path):
    first, said = _cold_lockstep_run(tmp_path, "first")
    again, _ = _cold_lockstep_run(tmp_path, "again")
    assert "rsu-0 is getting ready:" in said and "driving alone" not in said
    assert first.frames == again.frames and first.frames.with_infra > 0
    assert first.metrics == again.metrics
    assert [(r.wire.messages_received, r.wire.bytes_received, r.wire.messages_lost) for r in (first, again)] == \
        [(again.wire.messages_received, again.wire.bytes_received, again.wire.messages_lost)] * 2

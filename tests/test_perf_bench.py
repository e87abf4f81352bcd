"""The performance benchmarks' quick forms, as a user runs them: each writes its JSON with the
expected structure and finite, positive figures. No timing is asserted: the figures depend on
the machine and on what else runs on it."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from vehicle_node.pipeline import STAGES

ROOT = Path(__file__).resolve().parents[1]
RESTART_PHASES = ("imports", "weights", "rejoin", "first_frame", "fused")
SCRIPTS = ("stages", "transport", "replay", "bytes", "detector", "restart")
MACHINE_KEYS = {"platform", "machine", "processor", "cpu_count", "load_average", "python", "numpy", "torch", "zenoh"}


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """Every script's quick form, two at a time (no figure here is asserted), but the restart
    benchmark alone: its nodes replay in realtime, and its vehicle must keep up."""
    out = tmp_path_factory.mktemp("perf")

    def run(script: str) -> dict:
        path = out / f"{script}.json"
        done = subprocess.run([sys.executable, str(ROOT / "bench" / f"{script}.py"), "--quick", "--json", str(path)],
                              check=False, cwd=ROOT, capture_output=True, text=True, timeout=180)
        assert done.returncode == 0, done.stderr[-3000:]
        assert "| " in done.stdout  # the markdown table
        return json.loads(path.read_text())

    lockstep = [script for script in SCRIPTS if script != "restart"]
    with ThreadPoolExecutor(2) as pool:
        found = dict(zip(lockstep, pool.map(run, lockstep)))
    return {**found, "restart": run("restart")}


def assert_figure(figure: dict) -> None:
    """A p50 / p95 pair of a positive, finite quantity."""
    assert figure["n"] > 0
    assert all(math.isfinite(figure[q]) and figure[q] > 0 for q in ("p50", "p95"))
    assert figure["p95"] >= figure["p50"]


@pytest.mark.parametrize("script", SCRIPTS)
def test_each_result_says_where_it_came_from(results, script):
    result = results[script]
    assert result["bench"] == script and result["quick"] is True
    assert MACHINE_KEYS <= result["machine"].keys()
    assert result["machine"]["cpu_count"] >= 1 and result["machine"]["platform"]


def test_stages_time_every_stage_of_both_nodes_at_every_agent_count(results):
    result = results["stages"]
    assert [p["agents"] for p in result["points"]] == ["scene", 10, 50, 100, 200]
    assert result["stages"]["vehicle"] == list(STAGES)
    for point in result["points"]:
        assert set(point["infra"]) == {"perception", "frame_building", "encode", "whole_frame"}
        assert set(point["vehicle"]) == {"decode", *STAGES, "step", "whole_frame", "fusion_and_planning"}
        for figure in [*point["infra"].values(), *point["vehicle"].values(), point["codec"]["round_trip"]]:
            assert_figure(figure)
        assert point["payload_bytes"] > 0 and point["infra_agents_sent"] > 0
    shared = [p["shared_agents"] for p in result["points"][1:]]
    assert all(0 < s <= n for s, n in zip(shared, (10, 50, 100, 200)))
    assert len(result["targets"]) == 4
    assert all(isinstance(t["met"], bool) and math.isfinite(t["p95_ms"]) for t in result["targets"])


def test_transport_compares_the_project_path_with_raw_zenoh_on_every_payload(results):
    result = results["transport"]
    assert result["processes"] == 2 and result["clock"] == "CLOCK_MONOTONIC"
    assert list(result["payloads"]) == ["scene frame", "10 agents", "100 agents", "200 agents"]
    for payload in result["payloads"].values():
        assert payload["bytes"] > 1000
        for variant in ("raw", "unchecked", "project"):
            assert_figure(payload[variant])
            assert payload[variant]["lost"] >= 0
        assert_figure(payload["project"]["before_decode"])
        assert_figure(payload["project"]["decode"])
        assert all(math.isfinite(payload[r]) and payload[r] > 0 for r in ("ratio_p50", "unchecked_ratio_p50"))


def test_replay_reports_end_to_end_and_steady_state_speed(results):
    result = results["replay"]
    (run,) = result["runs"]
    assert run["frames"] == run["frames_logged"] > 1  # every processed frame was seen in the log
    for key in ("scene_s", "wall_s", "end_to_end_speed", "startup_s", "steady_speed", "shutdown_s",
                "steady_ms_per_frame", "reported_vehicle_frame_p50_ms"):
        assert math.isfinite(result["median"][key]) and result["median"][key] > 0
    assert run["steady_wall_s"] < run["wall_s"]


def test_bytes_shrink_down_the_precision_ladder_from_the_raw_arrays(results):
    medians = results["bytes"]["medians"]
    arrays = medians.pop("arrays, float32")
    assert arrays["occupancy"] == 2 * 200 * 200 * 4  # P0 and P1 as float32, uncompressed
    assert list(medians) == ["float32 queries, float32 map", "float32 queries, float16 map",
                             "float32 queries, uint8 map", "float16 queries, uint8 map", "int8 queries, uint8 map",
                             "int8 queries, uint8 map, flow in the basis"]
    totals = [sizes["total"] for sizes in medians.values()]
    assert all(a > b for a, b in zip([arrays["total"], *totals], totals))
    f32, f16, i8, basis = (medians[v] for v in ("float32 queries, uint8 map", "float16 queries, uint8 map",
                                                  "int8 queries, uint8 map",
                                                  "int8 queries, uint8 map, flow in the basis"))
    assert f32["agents"] > f16["agents"] > i8["agents"] > basis["agents"] and basis["lanes"] == i8["lanes"]
    assert (f32["occupancy"] == f16["occupancy"] == i8["occupancy"]
            < medians["float32 queries, float32 map"]["occupancy"])


def test_restart_splits_a_restarted_infrastructure_s_way_back_into_its_phases(results):
    result = results["restart"]
    (restart,) = result["restarts"]
    phases = [restart[f"{p}_s"] for p in RESTART_PHASES]
    assert all(math.isfinite(t) and t >= 0 for t in phases) and restart["total_s"] > 0
    assert sum(phases) == pytest.approx(restart["total_s"])  # every phase this node prints a line for, in order
    assert restart["imports_s"] > 0 and restart["weights_s"] > 0
    assert restart["reference_s"] > 0
    assert result["median"]["total_s"] == restart["total_s"] and result["median"]["ratio_to_reference"] > 0


def test_detector_times_every_stage_of_the_lidar_backend_on_both_sides(results):
    result = results["detector"]
    assert [side["side"] for side in result["sides"]] == ["vehicle", "infrastructure"]
    for side in result["sides"]:
        assert side["frames"] == 5 and side["points_median"] > 20_000
        for stage in ("read", "raster", "network", "decode", "tracker", "perceive"):
            assert_figure(side[stage])

"""Benchmark: per-stage compute cost of both nodes, p50 and p95 in ms, against the number of agents.

    python bench/stages.py [--quick] [--frames N] [--json PATH]

On the cooperative pairs of a real scene (its map, calibration, ego poses and driving commands),
with the labels replaced by N agents per side placed in the grids (``common.BenchScene``), and
once with the scene's own labels. Per pair, in order, as the two nodes do it:

    infrastructure  perception (HybridProducer.perceive), frame building (HybridProducer.frame),
                    encode (protocol.codec.encode)
    vehicle         decode (protocol.codec.decode), then each stage VehiclePipeline.step reports
                    (vehicle_node.pipeline.STAGES, read at run time)

Whole frames: infrastructure = perception + frame building + encode; vehicle = decode + step
(the node's own ``compute_ms.vehicle_frame`` leaves decode out). The vehicle's fusion and
planning = the whole frame less its own perception (the emulated detector, mapping, occupancy
head and query encoding: a car runs those on its sensor data, on its accelerator): what the
issues' 25 ms target names. Codec round trip = encode + decode. Both nodes run univ2x,
unbudgeted. Prints markdown tables and writes the figures as JSON.
"""
from __future__ import annotations

import argparse

from common import (AGENT_COUNTS, BENCH_SCENE, BENCH_SEED, QUICK_SCENE, RSU_ID, BenchScene, add_output_arguments,
                    machine, machine_line, percentiles_with_count, write_results)

from evaluation.table import markdown_table
from infra_node.producer import HybridProducer
from models.learned.weights import use_node_threads
from models.perception import SensorFrame
from protocol.codec import decode, encode
from scenarios.dataset import INFRASTRUCTURE, VEHICLE
from models.fusion_modes import Stopwatch
from vehicle_node.pipeline import STAGES, UnitView, VehiclePipeline

WARMUP_FRAMES = 5        # left out of the figures: tracks are being created and caches filled
QUICK_FRAMES = 4
INFRA_STAGES = ("perception", "frame_building", "encode")
SCENE_POINT = "scene"    # the point with the scene's own labels
# issue 7's targets: (what, point, side, figure, p95 limit in ms)
TARGETS = (("vehicle fusion and planning at 100 + 100 agents", 100, "vehicle", "fusion_and_planning", 25.0),
           ("infra frame at 100 agents", 100, "infra", "whole_frame", 15.0),
           ("codec round trip, the scene's full hybrid frame", SCENE_POINT, "codec", "round_trip", 2.0),
           ("codec round trip at 100 agents", 100, "codec", "round_trip", 2.0))


def time_pairs(scene: BenchScene, frames: int) -> dict:
    """Both nodes over the staged labels of the sequence's first pairs, timed per stage.

    A fresh producer and pipeline per point, so that no tracks carry over from another point."""
    producer = HybridProducer(scene.dataset, scene.sequence, RSU_ID, BENCH_SEED,
                              scene.perception(INFRASTRUCTURE, BENCH_SEED))
    pipeline = VehiclePipeline("univ2x", scene.dataset.hd_map(scene.sequence), BENCH_SEED,
                               scene.perception(VEHICLE, BENCH_SEED))
    samples: dict[tuple[str, str], list[float]] = {}
    counts: dict[str, list[int]] = {"payload_bytes": [], "infra_agents_sent": [], "vehicle_own_detections": []}
    for seq, pair in enumerate(scene.pairs[:WARMUP_FRAMES + frames]):
        sensor = SensorFrame.of(scene.dataset, pair.vehicle)
        command = scene.track.command(pair.vehicle_index)
        laps = Stopwatch()
        capture = producer.perceive(pair.infra)
        laps.lap("perception")
        hybrid = producer.frame(seq, pair.infra, capture)
        laps.lap("frame_building")
        encoded = encode(hybrid)
        laps.lap("encode")
        received, _ = decode(encoded.payload)
        laps.lap("decode")
        result = pipeline.step(sensor, command, [UnitView(received, pair.T_inf_veh)])
        laps.lap("step")
        if seq < WARMUP_FRAMES:
            continue
        vehicle = {"decode": laps.ms["decode"], **{s: result.stage_ms.get(s, 0.0) for s in STAGES},
                   "step": laps.ms["step"], "whole_frame": laps.ms["decode"] + laps.ms["step"],
                   "fusion_and_planning": laps.ms["decode"] + laps.ms["step"] - result.stage_ms["perception"]}
        infra = {**{s: laps.ms[s] for s in INFRA_STAGES}, "whole_frame": sum(laps.ms[s] for s in INFRA_STAGES)}
        for side, figures in (("infra", infra), ("vehicle", vehicle),
                              ("codec", {"round_trip": laps.ms["encode"] + laps.ms["decode"]})):
            for name, ms in figures.items():
                samples.setdefault((side, name), []).append(ms)
        counts["payload_bytes"].append(encoded.total)
        counts["infra_agents_sent"].append(0 if hybrid.agents is None else len(hybrid.agents.track_ids))
        counts["vehicle_own_detections"].append(len(result.own))
    point: dict = {"infra": {}, "vehicle": {}, "codec": {}}
    for (side, name), values in samples.items():
        point[side][name] = percentiles_with_count(values)
    return point | {name: percentiles_with_count(values)["p50"] for name, values in counts.items()}


def measure(scene_name: str, frames: int | None) -> list[dict]:
    """Every point, timed over ``frames`` pairs each (None: all the sequence's after the warm-up)."""
    scene = BenchScene.open(scene_name)
    frames = min(frames or len(scene.pairs), len(scene.pairs) - WARMUP_FRAMES)
    scene.stage_file_labels()
    points = [{"agents": SCENE_POINT, "shared_agents": None, **time_pairs(scene, frames)}]
    for n in AGENT_COUNTS:
        shared = scene.stage_agents(n, BENCH_SEED + n)[WARMUP_FRAMES:WARMUP_FRAMES + frames]
        points.append({"agents": n, "shared_agents": sum(shared) / len(shared), **time_pairs(scene, frames)})
    return points


def _cell(figure: dict) -> str:
    return f"{figure['p50']:.2f} / {figure['p95']:.2f}"


def _tables(points: list[dict]) -> str:
    infra_names = (*INFRA_STAGES, "whole_frame")
    vehicle_names = ("decode", *STAGES, "step", "whole_frame", "fusion_and_planning")
    infra = markdown_table(["agents per side", "sent", *infra_names, "codec round trip", "payload kB"],
                           [[str(p["agents"]), f"{p['infra_agents_sent']:.0f}",
                             *(_cell(p["infra"][s]) for s in infra_names),
                             _cell(p["codec"]["round_trip"]), f"{p['payload_bytes'] / 1e3:.1f}"] for p in points])
    vehicle = markdown_table(["agents per side", "own dets", "shared", *vehicle_names],
                             [[str(p["agents"]), f"{p['vehicle_own_detections']:.0f}",
                               "-" if p["shared_agents"] is None else f"{p['shared_agents']:.0f}",
                               *(_cell(p["vehicle"][s]) for s in vehicle_names)] for p in points])
    return f"Infrastructure, ms p50 / p95\n\n{infra}\n\nVehicle, ms p50 / p95\n\n{vehicle}"


def check_targets(points: list[dict]) -> list[dict]:
    by_agents = {p["agents"]: p for p in points}
    return [{"target": what, "limit_ms": limit, "p95_ms": by_agents[at][side][figure]["p95"],
             "met": by_agents[at][side][figure]["p95"] <= limit}
            for what, at, side, figure, limit in TARGETS]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=None,
                        help="timed pairs per point (default: every pair of the sequence after the warm-up)")
    add_output_arguments(parser, "stages")
    args = parser.parse_args()
    frames = args.frames or (QUICK_FRAMES if args.quick else None)
    scene = QUICK_SCENE if args.quick else BENCH_SCENE
    use_node_threads()  # both nodes' code runs here as in its own process
    description = machine()
    points = measure(scene, frames)
    targets = check_targets(points)
    print(f"Per-stage cost on {scene}, {points[0]['infra']['perception']['n']} pairs per point "
          f"({machine_line(description)})\n")
    print(_tables(points))
    print("\nTargets (p95)\n")
    print(markdown_table(["target", "limit ms", "p95 ms", "met"],
                         [[t["target"], f"{t['limit_ms']:g}", f"{t['p95_ms']:.2f}", "yes" if t["met"] else "NO"]
                          for t in targets]))
    write_results(args.json, {"bench": "stages", "scene": scene, "quick": args.quick,
                              "warmup_frames": WARMUP_FRAMES, "stages": {"infra": list(INFRA_STAGES),
                                                                         "vehicle": list(STAGES)},
                              "machine": description, "points": points, "targets": targets})


if __name__ == "__main__":
    main()

"""Benchmark: the learned query modules' work per frame, in ms, on each node.

    python bench/queries.py [--quick] [--weights DIR] [--json PATH]

With 100 infrastructure and 100 vehicle agents that all match (the fusion MLP's worst case)
and 36 lanes, on one thread (as the nodes run them): the vehicle's (encode its own agents,
flow-compensate, move the reference points, rotate, transform, fuse, decode; rotate and decode
the lanes) and the infrastructure's (encode, pair with the previous frame, flow, encode the
lanes). Prints a markdown table and writes the figures as JSON.
"""
from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common import add_output_arguments, machine, machine_line, percentiles_with_count, write_results

from evaluation.table import markdown_table
from models.detections import Detections
from models.learned.queries import QueryModules, previous_by_track
from models.learned.weights import use_node_threads
from models.mapping import POLYLINE_POINTS
from scenarios.geometry import invert, transform_points, yaw_transform

RUNS, QUICK_RUNS = 200, 20


def inference_ms(qm: QueryModules, agents: int = 100, lanes: int = 36, runs: int = 200, seed: int = 0) -> dict:
    """Wall time (ms) per frame of the modules' work with ``agents`` infrastructure and
    ``agents`` vehicle agents that all match (the fusion MLP's worst case): on the vehicle (encode
    its own, flow-compensate, move reference points, rotate, transform, fuse, decode; rotate and
    decode the lanes) and on the infrastructure (encode, pair with the previous frame, flow,
    encode the lanes)."""
    rng = np.random.default_rng(seed)
    sizes = rng.normal([4.5, 1.9, 1.6], [0.3, 0.1, 0.1], (agents, 3))
    boxes = np.column_stack([rng.uniform(-50, 50, (agents, 2)), np.full(agents, -1.0), sizes,
                             rng.uniform(-np.pi, np.pi, agents)])
    own = Detections(boxes, rng.normal(0, 5, (agents, 2)), rng.uniform(0.3, 1, agents), np.zeros(agents, np.int64),
                     np.arange(agents))
    T = yaw_transform(40.0, -20.0, 4.5, 2.3)
    seen = own.transformed(invert(T))   # the same objects in the infrastructure's frame
    seen = Detections(seen.boxes + rng.normal(0, 0.2, seen.boxes.shape) * [1, 1, 0, 0, 0, 0, 0], seen.velocities,
                      seen.scores, seen.classes, seen.track_ids + 500)
    lines = np.linspace(0, 30, POLYLINE_POINTS)[None, :, None] * rng.uniform(-1, 1, (lanes, 1, 2)) \
        + rng.uniform(-40, 40, (lanes, 1, 2))
    lane_classes = rng.integers(0, 2, lanes)
    q_prev, _ = qm.encode_agents(seen)
    lane_q, lane_ref = qm.encode_lanes(lines, lane_classes)

    def infrastructure() -> None:
        q, _ = qm.encode_agents(seen)
        qm.agent_flow(q, previous_by_track(seen.track_ids, q, seen.track_ids, q_prev))
        qm.encode_lanes(lines, lane_classes)

    q_inf, ref_inf = qm.encode_agents(seen)
    flow = qm.agent_flow(q_inf, q_prev)

    def vehicle() -> None:
        dt = 0.3
        compensated = q_inf + dt * flow
        refs = transform_points(T, qm.moved_ref_points(ref_inf, compensated, dt))
        synced = qm.rotate_agents(compensated, T[:3, :3])
        qv, rv = qm.encode_agents(own)
        fused = qm.fuse_agent_queries(qv, rv, own.track_ids, synced, refs, seen.track_ids)
        qm.decode_agents(fused.queries, fused.ref_points, fused.track_ids)
        qm.decode_lanes(qm.rotate_lanes(lane_q, T[:3, :3]), transform_points(T, lane_ref))

    def timed_ms(work: Callable[[], None]) -> dict[str, float]:
        times = []
        for _ in range(runs):
            t0 = time.perf_counter()
            work()
            times.append((time.perf_counter() - t0) * 1e3)
        return percentiles_with_count(times)

    return {"agents": agents, "lanes": lanes, "runs": runs, "vehicle_ms": timed_ms(vehicle),
            "infrastructure_ms": timed_ms(infrastructure)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", type=Path, default=None, help="weights folder (default: the shipped one)")
    add_output_arguments(parser, "queries")
    args = parser.parse_args()
    use_node_threads()
    description = machine()
    figures = inference_ms(QueryModules.load(args.weights), runs=QUICK_RUNS if args.quick else RUNS)
    print(f"The query modules per frame, {figures['agents']} agents a side and {figures['lanes']} lanes "
          f"({machine_line(description)})\n")
    print(markdown_table(["node", "p50 ms", "p95 ms"],
                         [[node, f"{figures[f'{node}_ms']['p50']:.2f}", f"{figures[f'{node}_ms']['p95']:.2f}"]
                          for node in ("vehicle", "infrastructure")]))
    write_results(args.json, {"bench": "queries", "quick": args.quick, "machine": description, **figures})


if __name__ == "__main__":
    main()

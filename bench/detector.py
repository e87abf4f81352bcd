"""Benchmark: the ``lidar`` backend's perceive per frame, by stage, on a scene's point clouds.

    python bench/detector.py [--scene occluded-crossing:100] [--frames N] [--quick] [--json PATH]

``--quick`` times the first frames of ``QUICK_SCENE`` (the scene the lidar tests generate) only.

For each side, every frame of the scene (generated with its clouds, or taken from the cache) in
order, as a node runs it, on one thread: the cloud read from its PCD file (the data set's cost,
reported apart), then the stages of ``perceive``: raster, network (OpenCV running the shipped
graphs), decoding and the tracker (with the heading turned along the motion), as the backend
times them (``LidarPerception.stage_ms``). p50 / p95 in ms; the target is perceive (raster to tracker)
at most 15 ms. Prints a markdown table and writes the figures as JSON.
"""
from __future__ import annotations

import argparse

import numpy as np
from common import add_output_arguments, machine, machine_line, percentiles_with_count, write_results

from evaluation.table import markdown_table
from models.learned.weights import use_node_threads
from models.perception import PerceptionSource, SensorFrame, build_perception
from models.perception.lidar import STAGES
from scenarios.dataset import INFRASTRUCTURE, VEHICLE
from scenarios.resolve import resolve_scene

TARGET_MS = 15.0
QUICK_FRAMES = 5
QUICK_SCENE = "occluded-crossing@2s"


def time_side(scene: str, side: str, frames: int | None) -> dict:
    resolved = resolve_scene(scene, pointclouds=True)
    dataset = resolved.open()
    backend = build_perception("lidar", PerceptionSource(dataset, side, 0, scene))
    laps: dict[str, list[float]] = {name: [] for name in (*STAGES, "perceive")}
    points_per_frame, detections = [], []
    for frame in dataset.sequence_frames(side, resolved.sequence)[:frames]:
        points_before = backend.counts["points"]
        detections.append(len(backend.perceive(SensorFrame.of(dataset, frame))))
        points_per_frame.append(backend.counts["points"] - points_before)
        for name, ms in backend.stage_ms.items():
            laps[name].append(ms)
        laps["perceive"].append(sum(ms for name, ms in backend.stage_ms.items() if name != "read"))
    return {"side": side, "frames": len(points_per_frame), "points_median": float(np.median(points_per_frame)),
            "detections_median": float(np.median(detections)),
            **{name: percentiles_with_count(values) for name, values in laps.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default=None, help="default occluded-crossing:100 (--quick: QUICK_SCENE)")
    parser.add_argument("--frames", type=int, default=None, help="frames per side (default: all)")
    add_output_arguments(parser, "detector")
    args = parser.parse_args()
    use_node_threads()
    description = machine()
    frames = args.frames or (QUICK_FRAMES if args.quick else None)
    scene = args.scene or (QUICK_SCENE if args.quick else "occluded-crossing:100")
    sides = [time_side(scene, side, frames) for side in (VEHICLE, INFRASTRUCTURE)]
    print(f"lidar backend on {scene} ({machine_line(description)})\n")
    print(markdown_table(["side", "frames", "points", "detections", *STAGES, "perceive", "target met"],
                         [[s["side"], str(s["frames"]), f"{s['points_median']:.0f}", f"{s['detections_median']:.0f}",
                           *(f"{s[name]['p50']:.2f} / {s[name]['p95']:.2f}" for name in (*STAGES, "perceive")),
                           "yes" if s["perceive"]["p50"] <= TARGET_MS else "NO"] for s in sides]))
    write_results(args.json, {"bench": "detector", "scene": scene, "quick": args.quick, "machine": description,
                              "target_ms": TARGET_MS, "sides": sides})


if __name__ == "__main__":
    main()

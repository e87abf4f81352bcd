"""Benchmark: what early fusion's raw point cloud costs on the wire, for a roadside unit whose
perception reads points.

    python bench/points.py [--scene NAME] [--hz HZ] [--quick] [--json PATH]

Each capture the infra-node would publish at ``--hz`` (the first of each publish slot, as it
picks them) is built as it builds a points frame (``HybridProducer``'s early frame from the
capture's cloud: cropped to the unit's grid, 1 cm int16 planes and uint8 intensity, zstd) and
encoded; the vehicle's side decodes it and turns it back into float32. Reported: points per
capture (read, sent), bytes per frame and per second, the milliseconds each side spends, and what
the codec's zstd leaves of the int16 coordinates as they travel (three planes) and as rows of
x y z would, medians over the captures.
"""
from __future__ import annotations

import argparse
import statistics
import time

import zstandard

from common import (BENCH_SCENE, BENCH_SEED, QUICK_SCENE, RSU_ID, BenchScene, add_output_arguments, machine,
                    machine_line, write_results)

from evaluation.table import markdown_table
from infra_node.producer import Capture, HybridProducer
from models.detections import Detections
from models.perception import SensorFrame
from protocol.codec import ZSTD_LEVEL, decode, encode
from scenarios.dataset import INFRASTRUCTURE

DEFAULT_HZ = 2.0   # the infra-node's default publish rate
QUICK_FRAMES = 4


def measure(scene_name: str, hz: float, frames: int | None) -> dict:
    scene = BenchScene.open(scene_name)
    dataset = scene.dataset
    captures = dataset.sequence_frames(INFRASTRUCTURE, dataset.units(scene.sequence)[0])
    producer = HybridProducer(dataset, scene.sequence, RSU_ID, BENCH_SEED, scene.perception(INFRASTRUCTURE, BENCH_SEED),
                              fusion="early")
    published, last_slot = [], None
    for frame in captures:
        slot = int((frame.pointcloud_timestamp - captures[0].pointcloud_timestamp) // (1e6 / hz))
        if slot != last_slot:
            published.append(frame)
            last_slot = slot
    compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
    samples: dict[str, list[float]] = {}
    for seq, frame in enumerate(published[:frames]):
        sensor = SensorFrame.of(dataset, frame)
        cloud = sensor.cloud()
        started = time.perf_counter()
        built = producer.frame(seq, frame, Capture(Detections.empty(), sensor.T_sensor_world, cloud))
        encoded = encode(built)
        encoded_at = time.perf_counter()
        decode(encoded.payload)[0].points.cloud()
        decoded_at = time.perf_counter()
        figures = {"points read": len(cloud), "points sent": built.points.count,
                   "points bytes": encoded.channel_bytes["points"], "frame bytes": encoded.total,
                   "encode ms": (encoded_at - started) * 1e3, "decode ms": (decoded_at - encoded_at) * 1e3,
                   **{f"xyz as {layout}, packed": len(compressor.compress(xyz.tobytes())) / xyz.nbytes
                      for layout, xyz in (("planes", built.points.xyz), ("rows", built.points.xyz.T))}}
        for name, value in figures.items():
            samples.setdefault(name, []).append(value)
    medians = {name: float(statistics.median(values)) for name, values in samples.items()}
    medians["bytes per second"] = medians["frame bytes"] * hz
    medians["bytes per point"] = medians["points bytes"] / max(medians["points sent"], 1)
    return {"frames": len(samples["frame bytes"]), "medians": medians}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_output_arguments(parser, "points")
    parser.add_argument("--scene", default=None, help=f"the scene (default {BENCH_SCENE}; --quick: {QUICK_SCENE})")
    parser.add_argument("--hz", type=float, default=DEFAULT_HZ, help="publish rate (default %(default)s)")
    args = parser.parse_args()
    description = machine()
    scene = args.scene or (QUICK_SCENE if args.quick else BENCH_SCENE)
    result = measure(scene, args.hz, QUICK_FRAMES if args.quick else None)
    m = result["medians"]
    print(f"Early fusion's raw cloud from {scene}'s roadside unit at {args.hz:g} Hz, medians over "
          f"{result['frames']} frames ({machine_line(description)})\n")
    print(markdown_table(["points read", "points sent", "kB a frame", "bytes a point", "kB/s", "encode ms",
                          "decode ms"],
                         [[f"{m['points read']:.0f}", f"{m['points sent']:.0f}", f"{m['frame bytes'] / 1e3:.1f}",
                           f"{m['bytes per point']:.2f}", f"{m['bytes per second'] / 1e3:.0f}",
                           f"{m['encode ms']:.1f}", f"{m['decode ms']:.1f}"]]))
    print(f"\nzstd level {ZSTD_LEVEL} packs the int16 coordinates as planes (all x, all y, all z) to "
          f"{m['xyz as planes, packed']:.0%}, as rows of x y z to {m['xyz as rows, packed']:.0%}")
    write_results(args.json, {"bench": "points", "scene": scene, "hz": args.hz, "quick": args.quick,
                              "machine": description, **result})


if __name__ == "__main__":
    main()

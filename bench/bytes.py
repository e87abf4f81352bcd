"""Benchmark: bytes per channel of the default scene's hybrid frames, before and after quantisation
and compression.

    python bench/bytes.py [--quick] [--json PATH]

Every capture of the default scene, built as the infra-node builds it (``HybridProducer``,
univ2x, the scene's own labels), is sized per channel:

    arrays       the float32 arrays the modules put out, as they are (the sum of their bytes,
                 the occupancy map's uncompressed): what a frame would cost before any of this
    encoded      ``protocol.codec.encode`` at each (query, occupancy) precision of the budget's
                 ladder (``protocol.budget.PRECISION_LADDER``), then at its coarsest step with the
                 query flow as its coefficients in the flow basis (what a tight budget sends)

Medians over the frames, per channel and in total; the total adds the header (sender, pose, ...).
"""
from __future__ import annotations

import argparse
import statistics

from common import (BENCH_SCENE, BENCH_SEED, QUICK_SCENE, RSU_ID, BenchScene, add_output_arguments, machine,
                    machine_line, write_results)

from evaluation.table import markdown_table
from infra_node.producer import HybridProducer
from protocol.budget import PRECISION_LADDER
from protocol.codec import encode
from models.fusion_modes import MODES
from protocol.messages import CHANNEL_TYPES, HybridFrame
from scenarios.dataset import INFRASTRUCTURE

CHANNELS = MODES["univ2x"].channels
QUICK_FRAMES = 10
ARRAYS = "arrays, float32"
COMPACT_FLOW = "flow in the basis"


def array_bytes(frame: HybridFrame) -> dict[str, int]:
    """Per channel, the bytes of its arrays as float32 (integers as they are), uncompressed."""
    full = frame.quantised("float32", "float32")
    return {name: sum(value.nbytes for field in CHANNEL_TYPES[name].ARRAYS
                      if (value := getattr(channel, field)) is not None)
            if (channel := getattr(full, name)) is not None else 0 for name in CHANNELS}


def variant_sizes(whole: HybridFrame, compact: HybridFrame) -> dict[str, dict[str, int]]:
    """Bytes per channel, and in total, of one capture in every variant."""
    sizes = {ARRAYS: array_bytes(whole)}
    variants = {f"{q} queries, {o} map": whole.quantised(q, o) for q, o in PRECISION_LADDER}
    variants[f"{PRECISION_LADDER[-1][0]} queries, {PRECISION_LADDER[-1][1]} map, {COMPACT_FLOW}"] = \
        compact.quantised(*PRECISION_LADDER[-1])
    for name, frame in variants.items():
        encoded = encode(frame)
        sizes[name] = {**{c: encoded.channel_bytes[c] for c in CHANNELS}, "total": encoded.total}
    sizes[ARRAYS]["total"] = sum(sizes[ARRAYS].values()) + encode(whole).channel_bytes["header"]
    return sizes


def measure(scene_name: str, frames: int | None) -> dict[str, dict[str, float]]:
    scene = BenchScene.open(scene_name)
    scene.stage_file_labels()
    producers = [HybridProducer(scene.dataset, scene.sequence, RSU_ID, BENCH_SEED,
                                scene.perception(INFRASTRUCTURE, BENCH_SEED), compact_flow=compact)
                 for compact in (False, True)]
    samples: dict[str, dict[str, list[int]]] = {}
    for seq, pair in enumerate(scene.pairs[:frames]):
        whole, compact = (producer.frame(seq, pair.infra, producer.perceive(pair.infra)) for producer in producers)
        for variant, sizes in variant_sizes(whole, compact).items():
            for part, size in sizes.items():
                samples.setdefault(variant, {}).setdefault(part, []).append(size)
    return {variant: {part: float(statistics.median(values)) for part, values in parts.items()}
            for variant, parts in samples.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_output_arguments(parser, "bytes")
    args = parser.parse_args()
    description = machine()
    frames = QUICK_FRAMES if args.quick else None
    scene = QUICK_SCENE if args.quick else BENCH_SCENE
    medians = measure(scene, frames)
    print(f"Bytes per channel of {scene}'s univ2x frames, medians ({machine_line(description)})\n")
    print(markdown_table(["variant", *(f"{c} kB" for c in CHANNELS), "total kB", "of the arrays"],
                         [[variant, *(f"{sizes[c] / 1e3:.1f}" for c in CHANNELS), f"{sizes['total'] / 1e3:.1f}",
                           f"{sizes['total'] / medians[ARRAYS]['total']:.1%}"]
                          for variant, sizes in medians.items()]))
    write_results(args.json, {"bench": "bytes", "scene": scene, "quick": args.quick, "machine": description,
                              "medians": medians})


if __name__ == "__main__":
    main()

"""Benchmark: how long generating a 20 s synthetic scene takes (simulation, then writing the files).

    python bench/generate.py [--seeds 3] [--duration 20] [--json PATH]

Prints a markdown table of medians per scene and writes the raw figures as JSON.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from evaluation.table import markdown_table
from scenarios.synthetic.scenes import BUILTIN_SCENES, build_scene
from scenarios.synthetic.writer import write_scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--json", default="bench/results/generate.json")
    args = parser.parse_args()
    runs = []
    for name, spec in BUILTIN_SCENES.items():
        for seed in range(args.seeds):
            start = time.perf_counter()
            scene = build_scene(name, seed, replace(spec, duration=args.duration))
            built = time.perf_counter()
            with tempfile.TemporaryDirectory() as out:
                write_scene(scene, Path(out))
                done = time.perf_counter()
            runs.append({"scene": name, "seed": seed, "agents": len(scene.agents) - 1,
                         "simulate_s": built - start, "write_s": done - built, "total_s": done - start})
    print(f"Generating a {args.duration:.0f} s scene ({platform.processor() or platform.machine()}, "
          f"{args.seeds} seeds each; medians)\n")
    rows = []
    for name in BUILTIN_SCENES:
        med = {k: statistics.median(r[k] for r in runs if r["scene"] == name)
               for k in ("agents", "simulate_s", "write_s", "total_s")}
        rows.append([name, f"{med['agents']:.0f}", f"{med['simulate_s']:.2f}", f"{med['write_s']:.2f}",
                     f"{med['total_s']:.2f}"])
    print(markdown_table(["scene", "agents", "simulate s", "write s", "total s"], rows))
    overall = statistics.median(r["total_s"] for r in runs)
    print(f"\nmedian over all {len(runs)} runs: {overall:.2f} s (max {max(r['total_s'] for r in runs):.2f} s)")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"duration_s": args.duration, "median_total_s": overall, "runs": runs},
                                          indent=2))


if __name__ == "__main__":
    main()

"""Benchmark: the built-in scenes' point clouds: generation time, disk, read time, points per frame,
and who sees what (the labels come from the rays).

    python bench/lidar.py [--seed 0] [--scenes NAME ...] [--json PATH]

For each scene, the whole 18 s is generated twice, with both sides' clouds and without
(``--no-pointclouds``: the same labels), into a temporary folder; every frame's cloud is then
read back through ``Dataset.points`` (medians and 95th percentiles of the read time per frame).
Prints a markdown table and writes the raw figures as JSON.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from evaluation.table import markdown_table
from scenarios.dataset import INFRASTRUCTURE, VEHICLE, Dataset
from scenarios.summary import summarize
from scenarios.synthetic.scenes import BUILTIN_SCENES
from scenarios.synthetic.writer import generate


def _disk_mb(root: Path, pattern: str) -> float:
    return sum(p.stat().st_size for p in root.rglob(pattern)) / 1e6


def _scene(name: str, seed: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        generate(name, seed, Path(tmp) / "labels", pointclouds=False)
        labels_s = time.perf_counter() - start
        start = time.perf_counter()
        root = generate(name, seed, Path(tmp) / "clouds")
        clouds_s = time.perf_counter() - start
        ds = Dataset(root)
        same = all((root / rel).read_bytes() == (Path(tmp) / "labels" / rel).read_bytes()
                   for rel in (p.relative_to(root) for p in root.rglob("label/**/*.json")))
        sides = {}
        for side in (VEHICLE, INFRASTRUCTURE):
            counts, reads, cpu = [], [], []
            for frame in ds.frames[side].values():
                t0, c0 = time.perf_counter(), time.process_time()
                points = ds.points(frame)
                reads.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
                counts.append(len(points))
            sides[side] = {"frames": len(counts), "points_median": statistics.median(counts),
                           "points_min": min(counts), "points_max": max(counts),
                           "read_ms_median": 1e3 * statistics.median(reads),
                           "read_ms_p95": 1e3 * float(np.percentile(reads, 95)),
                           "read_cpu_ms_median": 1e3 * statistics.median(cpu)}
        summary = summarize(ds)
        return {"scene": name, "seed": seed, "generate_with_clouds_s": clouds_s, "generate_labels_only_s": labels_s,
                "labels_same_without_clouds": same, "pcd_mb": _disk_mb(root, "*.pcd"), "root_mb": _disk_mb(root, "*"),
                "infra_only_share": summary["infra_only_share"][ds.sequences[0]],
                "labels_by_class": summary["objects_by_class"], "sides": sides}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scenes", nargs="+", default=list(BUILTIN_SCENES), choices=list(BUILTIN_SCENES))
    parser.add_argument("--json", default="bench/results/lidar.json")
    args = parser.parse_args()
    runs = [_scene(name, args.seed) for name in args.scenes]
    print(f"Point clouds of the built-in scenes, 18 s, seed {args.seed} "
          f"({platform.processor() or platform.machine()}; reads per frame: wall median / wall p95 / CPU median)\n")
    rows = []
    for r in runs:
        v, i = r["sides"][VEHICLE], r["sides"][INFRASTRUCTURE]
        rows.append([r["scene"], f"{r['generate_with_clouds_s']:.1f} / {r['generate_labels_only_s']:.1f}",
                     f"{r['pcd_mb']:.0f} / {r['root_mb']:.0f}",
                     f"{v['points_median']:.0f} ({v['points_min']}-{v['points_max']})",
                     f"{i['points_median']:.0f} ({i['points_min']}-{i['points_max']})",
                     f"{v['read_ms_median']:.2f} / {v['read_ms_p95']:.2f} / {v['read_cpu_ms_median']:.2f}",
                     f"{i['read_ms_median']:.2f} / {i['read_ms_p95']:.2f} / {i['read_cpu_ms_median']:.2f}",
                     f"{r['infra_only_share']:.3f}"])
    print(markdown_table(["scene", "generate s (clouds / labels only)", "disk MB (clouds / root)",
                          "vehicle points per frame", "infra points per frame", "read ms vehicle", "read ms infra",
                          "infra-only share"], rows))
    print(f"\nlabels the same with and without clouds: {all(r['labels_same_without_clouds'] for r in runs)}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"seed": args.seed, "runs": runs}, indent=2))


if __name__ == "__main__":
    main()

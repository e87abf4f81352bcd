"""Benchmark: lockstep replay speed, scene seconds per wall second, of both nodes as OS processes.

    python bench/replay.py [--quick] [--runs N] [--perception NAME] [--perception-cache] [--json PATH]

Each run is ``evaluation.pair.run_pair`` on the default scene (lockstep, over Zenoh on
loopback, univ2x, the seed for both nodes' noise, both nodes on ``--perception``'s backend),
timed from the outside:

    end to end    the report's scene span (``wire.scene_seconds``) over the wall time of the whole
                  ``run_pair`` call: both processes' start, scene loading, connecting, the replay,
                  the reports and the exits (``run_pair`` also waits 0.5 s after starting each node)
    steady state  scene time over wall time between the vehicle's first and last processed frame

``--perception-cache`` times both nodes with their perception taken from a warm perception cache
(``models.perception.cache``): one untimed run first fills a cache of the benchmark's own, so every
timed run takes every frame's perception from it (what a sweep's points after its first do).

The reports hold no wall times, so the steady state is read from the vehicle's log as it is
written: run_pair starts the nodes with ``--verbose``, and the vehicle says ``t_v <µs>:`` once
per processed frame; a thread here notes when each such line appears (polled every 5 ms, so
both ends are known to 5 ms). Prints a markdown table (medians over the runs) and writes JSON.
"""
from __future__ import annotations

import argparse
import os
import re
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Self

from common import BENCH_SCENE, BENCH_SEED, QUICK_SCENE, add_output_arguments, machine, machine_line, write_results

from evaluation.pair import run_pair
from evaluation.table import markdown_table
from models.perception import add_perception_argument
from models.perception.cache import CACHE_ENV
from scenarios.resolve import resolve_scene

VEHICLE_FRAME = re.compile(r"^vehicle-node: t_v (\d+):", re.MULTILINE)  # one per processed frame
POLL_S = 0.005
RUN_TIMEOUT_S = 300.0
QUICK_RUNS, FULL_RUNS = 1, 3
TARGET_SPEED = 20.0          # x real time


class FrameLog:
    """When each frame line appears in a growing log file: (monotonic s, scene time µs)."""

    def __init__(self, path: Path, pattern: re.Pattern):
        self.path, self.pattern = path, pattern
        self.frames: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._follow, daemon=True)

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def _follow(self) -> None:
        offset, partial = 0, ""
        while not self._stop.wait(POLL_S):
            try:
                with open(self.path) as log:
                    log.seek(offset)
                    chunk = log.read()
                    offset = log.tell()
            except FileNotFoundError:  # the node has not started yet
                continue
            seen = time.monotonic()
            lines, _, partial = (partial + chunk).rpartition("\n")
            self.frames += [(seen, int(t_v)) for t_v in self.pattern.findall(lines)]


def timed_run(scene: str, out_dir: Path, tag: str, perception: str, cached: bool = False) -> dict:
    seeded = ["--seed", str(BENCH_SEED), "--perception", perception, *(["--perception-cache"] if cached else [])]
    with FrameLog(out_dir / f"{tag}.vehicle.log", VEHICLE_FRAME) as log:  # run_pair's log file name for the vehicle
        started = time.monotonic()
        run = run_pair(scene, out_dir, seeded, seeded, timeout_s=RUN_TIMEOUT_S, tag=tag)
        wall_s = time.monotonic() - started
    scene_s = run.vehicle.wire.scene_seconds
    (first_seen, first_tv), (last_seen, last_tv) = log.frames[0], log.frames[-1]
    steady_wall_s = last_seen - first_seen
    return {"frames": run.vehicle.frames.vehicle, "frames_logged": len(log.frames), "scene_s": scene_s,
            "wall_s": wall_s, "end_to_end_speed": scene_s / wall_s,
            "startup_s": first_seen - started, "steady_wall_s": steady_wall_s,
            "steady_scene_s": (last_tv - first_tv) / 1e6, "steady_speed": (last_tv - first_tv) / 1e6 / steady_wall_s,
            "shutdown_s": started + wall_s - last_seen,
            # wall time per frame in the steady state, beside the compute the vehicle reports for a frame
            # (perception, fusion and planning, without the per-frame scoring of the metrics)
            "steady_ms_per_frame": steady_wall_s / (len(log.frames) - 1) * 1e3,
            "reported_vehicle_frame_ms": run.vehicle.compute_ms.vehicle_frame.to_dict(),
            "reported_infra_frame_ms": run.infra.compute_ms.infra_frame.to_dict(),
            # frames each node took from the perception cache and perceived (None: not cached)
            "perception_cache": {node: report.perception.get("cache")
                                 for node, report in (("vehicle", run.vehicle), ("infra", run.infra))}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=None, help=f"runs (default {FULL_RUNS}, --quick {QUICK_RUNS})")
    add_perception_argument(parser)
    parser.add_argument("--perception-cache", action="store_true",
                        help="both nodes' perception from a warm perception cache (filled by an untimed run first)")
    add_output_arguments(parser, "replay")
    args = parser.parse_args()
    runs = args.runs or (QUICK_RUNS if args.quick else FULL_RUNS)
    description = machine()
    scene = QUICK_SCENE if args.quick else BENCH_SCENE
    resolve_scene(scene)  # generated (or found in the cache) before any run is timed
    with tempfile.TemporaryDirectory() as scratch:
        if args.perception_cache:   # filled by a run of its own, so that every timed run finds it warm
            os.environ[CACHE_ENV] = str(Path(scratch) / "perception-cache")
            timed_run(scene, Path(scratch), "fill", args.perception, cached=True)
        results = [timed_run(scene, Path(scratch), f"run{k}", args.perception, args.perception_cache)
                   for k in range(runs)]
    median = {key: statistics.median(r[key] for r in results)
              for key in ("scene_s", "wall_s", "end_to_end_speed", "startup_s", "steady_speed", "shutdown_s",
                          "steady_ms_per_frame")}
    for node in ("vehicle", "infra"):
        for q in ("p50", "p95"):
            median[f"reported_{node}_frame_{q}_ms"] = statistics.median(r[f"reported_{node}_frame_ms"][q]
                                                                        for r in results)
    cache = ", perception from a warm cache" if args.perception_cache else ""
    print(f"Lockstep replay of {scene}, both nodes as processes on {args.perception}{cache}, median of {runs} run(s) "
          f"({machine_line(description)})\n")
    print(markdown_table(["scene s", "wall s", "end to end x", "startup s", "steady state x", "shutdown s",
                          "steady ms / frame", "vehicle frame p50 / p95 ms", "infra frame p50 / p95 ms"],
                         [[f"{median['scene_s']:.1f}", f"{median['wall_s']:.2f}", f"{median['end_to_end_speed']:.1f}",
                           f"{median['startup_s']:.2f}", f"{median['steady_speed']:.1f}", f"{median['shutdown_s']:.2f}",
                           f"{median['steady_ms_per_frame']:.1f}",
                           *(f"{median[f'reported_{n}_frame_p50_ms']:.1f} / {median[f'reported_{n}_frame_p95_ms']:.1f}"
                             for n in ("vehicle", "infra"))]]))
    print(f"\ntarget: >= {TARGET_SPEED:g} x real time")
    write_results(args.json, {"bench": "replay", "scene": scene, "perception": args.perception,
                              "perception_cache": "warm" if args.perception_cache else "off", "quick": args.quick,
                              "target_speed": TARGET_SPEED,
                              "machine": description, "median": median, "runs": results})


if __name__ == "__main__":
    main()

"""Train the learned UniV2X modules from synthetic scenes the command generates itself.

    python -m training --all [--per-scene 6] [--seed 0] [--out DIR]
    python -m training --group queries [--group planner ...] [--budget-s S]

Training scenes are the built-in scenes at seeds from ``TRAIN_SEED_BASE`` (1000), never one the
tests or the sweeps evaluate on. The traces (both sides' perception replayed over each scene)
are built once and shared. Groups train in order, each within its time budget: the query
modules first (their encoder is what the others see), then the basis their flow travels in
under a budget, the occupancy heads and the planner (on the scene the pipeline fuses with the
groups before it). Each group's weights go to ``DIR/<group>.pt`` (default: the shipped ``models/weights``),
and ``DIR/training.json`` records every group's curves, held-out figures and times.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

from models.learned import weights
from models.perception import add_perception_argument
from training import flow_basis, occupancy, planner, queries
from training.samples import TRAIN_SEED_BASE, scene_trace, training_scenes

# group -> (trainer, default budget in seconds, whether it runs the learned modules as the nodes
# do); together well inside 30 minutes on 2 cores
GROUPS = {queries.GROUP: (queries.train, 540.0, False), flow_basis.GROUP: (flow_basis.train, 60.0, True),
          occupancy.GROUP: (occupancy.train, 300.0, False), planner.GROUP: (planner.train, 480.0, True)}
TRAINING_THREADS = 2  # at most, for the groups that train from scratch


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    chosen = parser.add_mutually_exclusive_group(required=True)
    chosen.add_argument("--all", action="store_true", help="every group, in order")
    chosen.add_argument("--group", action="append", choices=list(GROUPS), help="this group (repeatable)")
    parser.add_argument("--per-scene", type=int, default=6, help="training seeds per built-in scene")
    parser.add_argument("--budget-s", type=float, default=None, help="per group (default: each group's own)")
    parser.add_argument("--seed", type=int, default=0)
    add_perception_argument(parser)
    parser.add_argument("--out", type=Path, default=None, help="weights folder (default: the shipped one)")
    args = parser.parse_args(argv)
    out = args.out or weights.weights_dir()
    os.environ["V2X_WEIGHTS"] = str(out)  # a later group (the planner's fused scene) runs the earlier ones' weights
    threads = min(TRAINING_THREADS, torch.get_num_threads())
    # numpy runs the networks between torch's steps: its BLAS threads, spinning once a call
    # is done, would take the cores torch's threads need
    weights.use_node_threads()
    started = time.monotonic()
    scenes = training_scenes(args.per_scene)
    traces = [scene_trace(name, seed, args.perception) for name, seed in scenes]
    record = {"command": "python -m training " + " ".join(sys.argv[1:] if argv is None else argv),
              "machine": platform.platform(), "seed": args.seed, "perception": args.perception,
              "training_scenes": scenes, "train_seed_base": TRAIN_SEED_BASE,
              "trace_building_s": round(time.monotonic() - started, 1), "groups": {}}
    print(f"built {len(traces)} training traces in {record['trace_building_s']} s", flush=True)
    for group in GROUPS if args.all else args.group:
        trainer, budget_s, on_node_path = GROUPS[group]
        # the flow basis (from QueryFlowNet's flows) and the planner (on the pipeline's fused
        # scene) run the shipped modules as the nodes do; the same threads on every machine,
        # so that the weights do not depend on it
        torch.set_num_threads(weights.NODE_THREADS if on_node_path else threads)
        group_started = time.monotonic()
        modules, curves = trainer(traces, args.budget_s or budget_s, args.seed)
        path = weights.save(group, modules, {"seed": args.seed, "training_scenes": scenes}, out)
        record["groups"][group] = {**curves, "wall_s": round(time.monotonic() - group_started, 1),
                                   "weights_bytes": path.stat().st_size}
        print(f"{group}: {record['groups'][group]['wall_s']} s, wrote {path} "
              f"({path.stat().st_size / 1e6:.2f} MB)", flush=True)
    record["total_s"] = round(time.monotonic() - started, 1)
    summary = out / "training.json"
    if summary.is_file() and not args.all:  # a partial run keeps the other groups' record
        previous = json.loads(summary.read_text())
        record["groups"] = {**previous.get("groups", {}), **record["groups"]}
    summary.write_text(json.dumps(record, indent=1))
    print(f"trained in {record['total_s']} s; record in {summary}")


if __name__ == "__main__":
    main()

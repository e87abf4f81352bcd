"""Train the learned UniV2X modules from synthetic scenes the command generates itself, or from
data-set roots.

    python -m training --all --perception lidar [--per-scene 6] [--seed 0] [--out DIR]
    python -m training --group queries [--group planner ...] [--budget-s S] [--perception NAME]
    python -m training --all --data ROOT[:SEQUENCE] [ROOT[:SEQUENCE] ...] [--per-scene N]

Training scenes are the built-in scenes at seeds from ``TRAIN_SEED_BASE`` (1000), never one the
tests or the sweeps evaluate on. With ``--data`` the traces are those roots' sequences instead
(every sequence of a root named without one), and the built-in scenes only where ``--per-scene``
asks for them too; a root's sequence is seeded ``TRAIN_SEED_BASE`` + its place in the root. Of
every scene the highest seed, of every root the last sequence, is held out where there are
several. The planner and the query modules' lane stages learn from a map: they skip a sequence
without one (DAIR-V2X-C ships none), and refuse to run where no training sequence has one.
``DIR/training.json`` records which traces were trained on and which held out.

Groups train in order, each within its time budget, into the weights stack of ``--perception``'s
backend (``models/weights/<stack>``, see ``models.learned.weights``; default ``lidar``, and ``auto``
is ``lidar`` here: the built-in scenes are generated with their clouds). The ``lidar`` stack's
detector first, on the sources' point clouds and labels (built-in scenes are generated with their
clouds for it); a stack of boxes (``emulated``) has no detector. Then the traces (both sides'
perception, with ``--perception``'s backend, replayed over each source) are built once and shared
by the rest: the query modules (their encoder is what the others see), the basis their flow
travels in under a budget, the occupancy heads and the planner (on the scene the pipeline fuses
with the groups before it). Each group's weights go to ``DIR/<group>.npz`` (default: the shipped
stack's folder), and ``DIR/training.json`` records
every group's curves, held-out figures and times.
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
from models.lidar.detector import STACK as DETECTOR_STACK
from models.perception import add_perception_argument, backend_class, concrete
from scenarios.errors import DatasetError
from scenarios.resolve import SceneError
from training import detector, flow_basis, occupancy, planner, queries
from training.samples import (TRAIN_SEED_BASE, TraceSource, TrainingDataError, held_out_split, root_sources,
                              scene_trace, training_scenes)

# group -> (trainer, default budget in seconds, whether it runs the learned modules as the nodes
# do). The detector trains first, on the sources' point clouds and labels; the others on the
# traces, which perceive with the run's backend (``lidar``: the detector just trained).
GROUPS = {detector.GROUP: (detector.train, 1200.0, False),
          queries.GROUP: (queries.train, 540.0, False), flow_basis.GROUP: (flow_basis.train, 60.0, True),
          occupancy.GROUP: (occupancy.train, 300.0, False), planner.GROUP: (planner.train, 480.0, True)}
TRAINING_THREADS = 2  # at most, for the groups that train from scratch
DEFAULT_PER_SCENE = 6  # without --data
DEFAULT_PERCEPTION = "lidar"   # the stack the nodes run by default (auto) on the built-in scenes, which have clouds
# group -> what of it learns from a map: with no training sequence that has one, it cannot train
NEEDS_MAP = {queries.GROUP: "its lane stages learn the map's lanes", planner.GROUP: "it plans along the map's lanes"}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    chosen = parser.add_mutually_exclusive_group(required=True)
    chosen.add_argument("--all", action="store_true", help="every group, in order")
    chosen.add_argument("--group", action="append", choices=list(GROUPS), help="this group (repeatable)")
    parser.add_argument("--data", nargs="+", action="extend", metavar="ROOT[:SEQUENCE]",
                        help="train on these data-set roots' sequences (a root alone: every sequence of it)")
    parser.add_argument("--per-scene", type=int, default=None,
                        help=f"training seeds per built-in scene (default {DEFAULT_PER_SCENE}, with --data 0: "
                             "the roots alone)")
    parser.add_argument("--budget-s", type=float, default=None, help="per group (default: each group's own)")
    parser.add_argument("--seed", type=int, default=0)
    add_perception_argument(parser, default=DEFAULT_PERCEPTION)
    parser.add_argument("--out", type=Path, default=None,
                        help="weights folder (default: the shipped one of --perception's stack)")
    args = parser.parse_args(argv)
    # one stack for every source: auto as on the built-in scenes, which training generates with their clouds
    args.perception = concrete(args.perception, has_points=True)
    stack = backend_class(args.perception).weights_stack
    # the detector is the lidar stack's own; a stack of boxes (emulated) has none
    groups = [g for g in GROUPS if g != detector.GROUP or stack == DETECTOR_STACK] if args.all else args.group
    if detector.GROUP in groups and stack != DETECTOR_STACK:
        print(f"python -m training: --group {detector.GROUP} belongs to the {DETECTOR_STACK} stack "
              f"(--perception {DETECTOR_STACK}), not the {stack} one of --perception {args.perception}",
              file=sys.stderr)
        sys.exit(2)
    try:
        sources = _sources(args.data or [], args.per_scene, groups)
    except (SceneError, TrainingDataError, DatasetError) as e:
        print(f"python -m training: {e}", file=sys.stderr)
        sys.exit(2)
    out = args.out or weights.weights_dir(stack)
    os.environ["V2X_WEIGHTS"] = str(out)  # a later group (the planner's fused scene) runs the earlier ones' weights
    threads = min(TRAINING_THREADS, torch.get_num_threads())
    # numpy runs the networks between torch's steps: its BLAS threads, spinning once a call
    # is done, would take the cores torch's threads need
    weights.use_node_threads()
    started = time.monotonic()
    trained, held_out = held_out_split(sources)
    which = {"trained": [s.record() for s in trained], "held_out": [s.record() for s in held_out]}
    scenes = [[s.name, s.seed] for s in sources if not s.from_root]
    record = {"command": "python -m training " + " ".join(sys.argv[1:] if argv is None else argv),
              "machine": platform.platform(), "seed": args.seed, "perception": args.perception,
              "training_scenes": scenes, "data": args.data or [], "traces": which,
              "train_seed_base": TRAIN_SEED_BASE, "groups": {}}
    summary = out / "training.json"
    # a partial run keeps the other groups' record
    earlier = json.loads(summary.read_text()).get("groups", {}) if summary.is_file() and not args.all else {}
    inputs = {}   # what the groups train on: the detector its sources' frames, the others the traces
    for group in groups:
        trainer, budget_s, on_node_path = GROUPS[group]
        try:
            if group not in inputs:
                inputs.update(_inputs(group, sources, args.perception, record))
        except DatasetError as e:  # a malformed file deep in a root
            print(f"python -m training: {e}", file=sys.stderr)
            sys.exit(2)
        # the flow basis (from QueryFlowNet's flows) and the planner (on the pipeline's fused
        # scene) run the shipped modules as the nodes do; the same threads on every machine,
        # so that the weights do not depend on it
        torch.set_num_threads(weights.NODE_THREADS if on_node_path else threads)
        group_started = time.monotonic()
        try:
            modules, curves = trainer(inputs[group], args.budget_s or budget_s, args.seed)
        except weights.WeightsError as e:  # an earlier group's weights this run neither has nor trains
            print(f"python -m training: --group {group} runs the earlier groups' weights from the weights folder: {e}",
                  file=sys.stderr)
            sys.exit(2)
        except TrainingDataError as e:
            print(f"python -m training: --group {group}: {e}", file=sys.stderr)
            sys.exit(2)
        path = weights.save(group, modules, {"seed": args.seed, "training_scenes": scenes, "traces": which}, out)
        record["groups"][group] = {**curves, "wall_s": round(time.monotonic() - group_started, 1),
                                   "weights_bytes": path.stat().st_size}
        print(f"{group}: {record['groups'][group]['wall_s']} s, wrote {path} "
              f"({path.stat().st_size / 1e6:.2f} MB)", flush=True)
        _write_record(summary, record, earlier, started)   # after every group: a later one failing loses none
    print(f"trained in {record['total_s']} s; record in {summary}")


def _write_record(summary: Path, record: dict, earlier: dict, started: float) -> None:
    record["total_s"] = round(time.monotonic() - started, 1)
    summary.write_text(json.dumps({**record, "groups": {**earlier, **record["groups"]}}, indent=1))


def _inputs(group: str, sources: list[TraceSource], perception: str, record: dict) -> dict:
    """What ``group`` trains on, built when first needed: the detector's frames (the clouds and the
    labels), or the traces every other group shares, which perceive with the weights the groups
    before them wrote."""
    started = time.monotonic()
    if group == detector.GROUP:
        built, key = {group: [detector.scene_frames(source) for source in sources]}, "detector_frames_s"
    else:
        traces = [scene_trace(source, perception) for source in sources]
        built, key = {g: traces for g in GROUPS if g != detector.GROUP}, "trace_building_s"
    record[key] = round(time.monotonic() - started, 1)
    print(f"built the {key.removesuffix('_s').replace('_', ' ')} of {len(sources)} sources in {record[key]} s",
          flush=True)
    return built


def _sources(data: list[str], per_scene: int | None, groups: list[str]) -> list[TraceSource]:
    """The training traces' sources: the built-in scenes' training seeds and the roots' sequences
    (each once), checked for what the chosen groups need before any trace is built."""
    per_scene = per_scene if per_scene is not None else (0 if data else DEFAULT_PER_SCENE)
    if per_scene < 0:
        raise TrainingDataError(f"--per-scene {per_scene}: must be >= 0")
    # by identity: a sequence named twice (ROOT and ROOT:SEQUENCE) is one trace
    sources = {(s.name, s.seed): s for s in training_scenes(per_scene) + [s for v in data for s in root_sources(v)]}
    if not sources:
        raise TrainingDataError("nothing to train on: --per-scene 0 and no --data")
    fitting, _ = held_out_split(list(sources.values()))
    mapless = [s for s in fitting if not s.has_map]
    for group in (g for g in groups if g in NEEDS_MAP):
        if len(mapless) == len(fitting):
            raise TrainingDataError(f"--group {group}: no training sequence has a map ({NEEDS_MAP[group]}); "
                                    "add a root with maps/ or built-in scenes (--per-scene N)")
        if mapless:
            print(f"training: {group} skips {len(mapless)} of {len(fitting)} training sequences, which have no map "
                  f"({NEEDS_MAP[group]})", file=sys.stderr, flush=True)
    return list(sources.values())


if __name__ == "__main__":
    main()

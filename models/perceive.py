"""Run a perception backend over one side of a scene and write what it perceived in the
``results`` format (``models/perception/results.py``), for ``--perception results:DIR``:

    python -m models.perceive --scene X --side vehicle|infrastructure [--backend emulated] --out DIR
        [--seed N] [--no-tracks]

``DIR/<frame_id>.json`` per frame of the scene's sequence (the side's own frame ids) and
``DIR/obstacles/<frame_id>.json``. The seed is the node's ``--seed``: read back by ``results``,
the detections are the ones the node's own backend would give. ``--no-tracks`` writes boxes,
classes and scores only, as a detector without a tracker does (no ``track_id``, no
``velocity``): the run then tracks them with ``models.tracker``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from scenarios.classes import CLASS_TYPE, CLASSES
from scenarios.dataset import INFRASTRUCTURE, VEHICLE
from scenarios.errors import DatasetError
from scenarios.labels import box_fields
from scenarios.resolve import SceneError, resolve_scene

from .detections import Detections
from .perception import PerceptionError, PerceptionSource, SensorFrame, add_perception_argument, build_perception
from .perception.results import OBSTACLES_DIR


def records(dets: Detections, tracks: bool) -> list[dict]:
    """Detections as ``results`` objects: the label schema, ``score`` and, with ``tracks``, the
    track id and velocity."""
    out = []
    for i in range(len(dets)):
        obj = {"type": CLASS_TYPE[CLASSES[int(dets.classes[i])]], **box_fields(dets.boxes[i]),
               "score": float(dets.scores[i])}
        if tracks:
            obj["track_id"] = int(dets.track_ids[i])
            obj["velocity"] = {"x": float(dets.velocities[i, 0]), "y": float(dets.velocities[i, 1])}
        out.append(obj)
    return out


def perceive_scene(scene: str, side: str, backend: str, seed: int, out: Path, tracks: bool = True) -> dict:
    """Every frame of the scene's sequence of one side, in time order, written to ``out``."""
    resolved = resolve_scene(scene)
    dataset = resolved.open()
    perception = build_perception(backend, PerceptionSource(dataset, side, seed, scene))
    (out / OBSTACLES_DIR).mkdir(parents=True, exist_ok=True)
    frames = dataset.sequence_frames(side, resolved.sequence)
    detections = 0
    for frame in frames:
        sensor = SensorFrame.of(dataset, frame)
        dets = perception.perceive(sensor)
        obstacles = [box_fields(b) for b in np.asarray(perception.obstacles(sensor)).reshape(-1, 7)]
        (out / f"{frame.frame_id}.json").write_text(json.dumps(records(dets, tracks)))
        (out / OBSTACLES_DIR / f"{frame.frame_id}.json").write_text(json.dumps(obstacles))
        detections += len(dets)
    return {"scene": scene, "sequence": resolved.sequence, "side": side, "frames": len(frames),
            "detections": detections, "tracks": tracks, "out": str(out), "perception": perception.summary()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m models.perceive", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", required=True, help="built-in scene NAME[:SEED] or data-set root PATH[:SEQUENCE]")
    parser.add_argument("--side", required=True, choices=(VEHICLE, INFRASTRUCTURE))
    add_perception_argument(parser, "--backend")
    parser.add_argument("--out", required=True, type=Path, help="folder for the per-frame files")
    parser.add_argument("--seed", type=int, default=0, help="the node's --seed (the emulated noise)")
    parser.add_argument("--no-tracks", action="store_true", help="no track ids nor velocities, as a bare detector")
    args = parser.parse_args(argv)
    try:
        summary = perceive_scene(args.scene, args.side, args.perception, args.seed, args.out, not args.no_tracks)
    except (SceneError, DatasetError, PerceptionError) as e:
        print(f"models.perceive: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Training material: both sides' perception replayed over a built-in scene or a sequence of a
data-set root exactly as the nodes run it, with the ground truth each module learns from.

Training seeds start at ``TRAIN_SEED_BASE``, far from every seed the tests and the sweeps
evaluate on (0-9 and 100-102), so no evaluated scene is ever seen in training; each group's
held-out figures come from the training range too (``held_out_split``). A root's sequences are
seeded from there too, in their order in the root.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from scipy.optimize import linear_sum_assignment

from evaluation.ground_truth import SequenceTruth
from models.detections import Detections
from models.perception import (DEFAULT, BevStages, Perception, PerceptionSource, SensorFrame, build_perception,
                               needs_points)
from scenarios.classes import CLASS_INDEX
from scenarios.dataset import INFRASTRUCTURE, VEHICLE, Dataset
from scenarios.maps import HDMap
from scenarios.resolve import resolve_root, resolve_scene
from scenarios.synthetic.scenes import BUILTIN_SCENES

TRAIN_SEED_BASE = 1000
TRUTH_GATE_M = 2.0   # a detection further than this from every labelled object is a false positive


class TrainingDataError(ValueError):
    """What training was given that it cannot train on: a root it cannot replay as it stands, or
    no trace of what a chosen group needs."""


@dataclass(frozen=True)
class TraceSource:
    """What one training trace replays. ``name`` and ``seed`` are its identity in the records and
    the held-out policy: a built-in scene's name and training seed, or a root's resolved path and
    ``TRAIN_SEED_BASE`` + the sequence's place among the root's sequences."""

    name: str
    seed: int                  # both sides' perception seed
    value: str                 # the ``--scene`` value it resolves from
    scene: str                 # the scene string both sides' perception is built with
    from_root: bool = False    # a data-set root's sequence, else a built-in scene
    sequence: str | None = None    # that sequence
    has_map: bool = True       # the generator writes every built-in scene's map

    @classmethod
    def builtin(cls, name: str, seed: int, first_s: float | None = None) -> "TraceSource":
        scene = f"{name}:{seed}"
        return cls(name, seed, scene if first_s is None else f"{scene}@{first_s:g}s", scene)

    def record(self) -> dict:
        """What ``training.json`` says of it."""
        if self.from_root:
            return {"root": self.name, "sequence": self.sequence, "seed": self.seed}
        return {"scene": self.name, "seed": self.seed}


def root_sources(value: str) -> list[TraceSource]:
    """The traces of a ``--data`` value ``ROOT[:SEQUENCE]``: that sequence, else every sequence of
    the root. A sequence's perception seed is ``TRAIN_SEED_BASE`` + its place among the root's
    sequences and its scene string ``<root folder name>:<sequence>``, so that neither where the
    root lies nor which of its sequences a run names changes a trace's noise. Raises (``SceneError``,
    ``TrainingDataError``, ``DatasetError``) for a value training cannot replay, naming what is wrong."""
    root, sequences = resolve_root(value)
    root = root.resolve()
    dataset = Dataset(root)
    if not sequences:
        raise TrainingDataError(f"data-set root {value!r} has no vehicle frames")
    sources = []
    for sequence in sequences:
        where = f"{value!r}" if sequence is None else f"{value!r}, sequence {sequence!r}"
        units = dataset.units(sequence)
        if units != [sequence]:  # V2X-Seq-SPD and DAIR-V2X-C pair a sequence with its namesake
            raise TrainingDataError(f"data-set root {where}: paired with the infrastructure sequence(s) "
                                    f"{', '.join(map(str, units))}; training replays a vehicle sequence beside "
                                    f"the infrastructure sequence of its own name only")
        if not dataset.sequence_frames(INFRASTRUCTURE, sequence) or not dataset.sequence_pairs(sequence):
            raise TrainingDataError(f"data-set root {where}: no infrastructure frames paired with its vehicle frames")
        scene = root.name if sequence is None else f"{root.name}:{sequence}"
        sources.append(TraceSource(str(root), TRAIN_SEED_BASE + dataset.sequences.index(sequence),
                                   str(root) if sequence is None else f"{root}:{sequence}", scene, True, sequence,
                                   dataset.map_path_or_none(sequence) is not None))
    return sources


@dataclass(frozen=True)
class SideTrace:
    """One side's perception over a sequence, every frame in time order, in its sensor frame."""

    t_us: np.ndarray                 # (F,)
    T_sensor_world: np.ndarray       # (F, 4, 4)
    detections: list[Detections]
    truth_boxes: list[np.ndarray]    # (M, 7) that side's own labels
    truth_classes: list[np.ndarray]  # (M,)
    truth_of: list[np.ndarray]       # (N,) per detection: index into that frame's labels, -1 false positive
    p0: list[np.ndarray] | None = None   # float16 over the side's occupancy grid: its detector's occupancy head's


@dataclass(frozen=True)
class PairedFrame:
    """A vehicle frame with the infrastructure frame it is paired with."""

    vehicle_index: int               # into the vehicle trace
    infra_index: int                 # into the infrastructure trace
    T_inf_veh: np.ndarray            # the true pose chain of the pair
    command: str


class FromSource:
    """What is built from a ``source`` (a ``TraceSource``) goes by its ``name`` and ``seed`` in the
    records and the held-out policy."""

    @property
    def name(self) -> str:
        return self.source.name

    @property
    def seed(self) -> int:
        return self.source.seed


@dataclass(frozen=True)
class SceneTrace(FromSource):
    source: TraceSource
    perception: str                  # the backend both sides ran, NAME[:ARG] (auto: each side's as it resolves)
    dataset: Dataset
    sequence: str | None
    hd_map: HDMap | None
    vehicle: SideTrace
    infra: SideTrace
    pairs: list[PairedFrame]
    truth: SequenceTruth             # cooperative labels, expert future and map rasters per vehicle frame


def assign_truth(dets: Detections, boxes: np.ndarray, classes: np.ndarray, gate_m: float = TRUTH_GATE_M) -> np.ndarray:
    """Which labelled object each detection is (Hungarian on centre distance, same class), -1 for none."""
    out = np.full(len(dets), -1, np.int64)
    if len(dets) == 0 or len(boxes) == 0:
        return out
    cost = np.linalg.norm(dets.boxes[:, None, :2] - boxes[None, :, :2], axis=2)
    cost[dets.classes[:, None] != classes[None, :]] = 1e6
    rows, cols = linear_sum_assignment(cost)
    ok = cost[rows, cols] <= gate_m
    out[rows[ok]] = cols[ok]
    return out


def side_trace(dataset: Dataset, sequence: str | None, side: str, seed: int, perception: Perception) -> SideTrace:
    """Run that side's perception over every frame, as its node does (with the P0 of its detector's
    occupancy head, where it has one)."""
    t_us, poses, dets, boxes, classes, truth_of, p0 = [], [], [], [], [], [], []
    has_p0 = isinstance(perception, BevStages)
    for frame in dataset.sequence_frames(side, sequence):
        labels = dataset.labels(frame)  # the truth each module learns from, never the backend's input
        sensor = SensorFrame.of(dataset, frame)
        T = sensor.T_sensor_world
        d = perception.perceive(sensor)
        objects = [o for o in labels.objects if o.category is not None]
        b = np.array([o.box for o in objects], np.float64).reshape(-1, 7)
        c = np.array([CLASS_INDEX[o.category] for o in objects], np.int64)
        t_us.append(frame.pointcloud_timestamp)
        poses.append(T)
        dets.append(d)
        boxes.append(b)
        classes.append(c)
        truth_of.append(assign_truth(d, b, c))
        if has_p0:
            p0.append(perception.p0(sensor).astype(np.float16))
    return SideTrace(np.array(t_us, np.int64), np.stack(poses) if poses else np.zeros((0, 4, 4)), dets, boxes,
                     classes, truth_of, p0 if has_p0 else None)


def scene_trace(source: TraceSource, perception: str = DEFAULT) -> SceneTrace:
    """A built-in scene at a training seed (generated, or taken from the scene cache) or a sequence
    of a data-set root, replayed with the ``perception`` backend. Both sides' perception is seeded
    as the nodes seed theirs, with the source's seed and scene string."""
    # a backend that reads points needs the scene's clouds, whatever the cache's default (auto takes
    # what the cache gives, and each side resolves it on that)
    resolved = resolve_scene(source.value, pointclouds=needs_points(perception) or None)
    dataset, sequence = resolved.open(), resolved.sequence
    vehicle, infra = (side_trace(dataset, sequence, side, source.seed,
                                 side_perception(perception, dataset, side, source.seed, source.scene))
                      for side in (VEHICLE, INFRASTRUCTURE))
    vehicle_index = {f.frame_id: i for i, f in enumerate(dataset.sequence_frames(VEHICLE, sequence))}
    infra_index = {f.frame_id: i for i, f in enumerate(dataset.sequence_frames(INFRASTRUCTURE, sequence))}
    truth = SequenceTruth(dataset, sequence)
    pairs = []
    for pair in dataset.sequence_pairs(sequence):
        if pair.infrastructure_frame not in infra_index:
            continue
        k = vehicle_index[pair.vehicle_frame]
        pairs.append(PairedFrame(k, infra_index[pair.infrastructure_frame], dataset.pose_chain(pair).T_inf_veh,
                                 truth.track.command(k)))
    hd_map = dataset.hd_map(sequence) if dataset.map_path_or_none(sequence) else None
    return SceneTrace(source, perception, dataset, sequence, hd_map, vehicle, infra, pairs, truth)


def side_perception(perception: str, dataset: Dataset, side: str, seed: int, scene: str) -> Perception:
    """A fresh backend for one side's replay of a scene, as that side's node builds it."""
    return build_perception(perception, PerceptionSource(dataset, side, seed, scene))


def training_scenes(per_scene: int, names: tuple[str, ...] = tuple(BUILTIN_SCENES)) -> list[TraceSource]:
    """``per_scene`` training seeds of every built-in scene."""
    return [TraceSource.builtin(name, TRAIN_SEED_BASE + i) for name in names for i in range(per_scene)]


Identified = TypeVar("Identified", SceneTrace, TraceSource)


def held_out_split(traces: list[Identified]) -> tuple[list[Identified], list[Identified]]:
    """The one held-out policy of every training group: the highest training seed of every scene
    with more than one trace is left out of the fitting and scored on (of a data-set root: its last
    sequence, where training replays more than one); with none held out a group's figures are on
    its training traces (its record says so). Held-out seeds are drawn from the training range, so
    that no seed the tests, sweeps or evidence report on is ever looked at. The sources split as
    their traces do, so a run can check what each part holds before it builds them."""
    held = set()
    for name in {t.name for t in traces}:
        seeds = sorted(t.seed for t in traces if t.name == name)
        if len(seeds) > 1:
            held.add((name, seeds[-1]))
    train = [t for t in traces if (t.name, t.seed) not in held]
    return train, [t for t in traces if (t.name, t.seed) in held]

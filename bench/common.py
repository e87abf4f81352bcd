"""What the benchmarks share: the machine description, percentiles, argparse flags, JSON output,
and a real scene whose labels are replaced by N agents placed in the grids.

The scripts run as ``python bench/<name>.py`` (like ``bench/generate.py``), so this module is
imported as ``common`` from the script's own folder.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from models.fusion import EGO_FOOTPRINT, EGO_MARGIN_M
from scenarios.classes import class_of
from scenarios.dataset import INFRASTRUCTURE, VEHICLE, Dataset, SideFrame
from scenarios.ego import EgoTrack
from scenarios.geometry import INFRA_GRID, VEHICLE_GRID, BevGrid, transform_boxes
from models.perception import Perception, PerceptionSource, build_perception
from protocol.process import percentiles
from scenarios.labels import LabelSet, ObjectLabel
from scenarios.resolve import resolve_scene
from scenarios.synthetic.scenes import (BICYCLE_TYPES, CONE_SIZE, DEFAULT_SCENE, INFRA_SENSOR, PEDESTRIAN_SIZE,
                                        VEHICLE_MIX, VEHICLE_SENSOR, VEHICLE_TYPES)

BENCH_SEED = 100
BENCH_SCENE = f"{DEFAULT_SCENE}:{BENCH_SEED}"
QUICK_SCENE = f"{BENCH_SCENE}@6s"   # what --quick runs on: the scene's first seconds, plenty for the tests
AGENT_COUNTS = (10, 50, 100, 200)   # agents per side
RSU_ID = "rsu-0"
GRID_MARGIN_M = 1.0                 # agents keep their centre this far inside a grid's edge
# Type shares of the placed agents, close to the built-in scenes' mix: mostly vehicles, then
# pedestrians, cyclists and a few cones.
CLASS_SHARES = {"vehicle": 0.70, "Pedestrian": 0.17, "bicycle": 0.10, "Trafficcone": 0.03}
SIZES = {**{t: size for t, (size, _) in VEHICLE_TYPES.items()},
         **{t: size for t, (size, _) in BICYCLE_TYPES.items()},
         "Pedestrian": PEDESTRIAN_SIZE[0], "Trafficcone": CONE_SIZE[0]}


def _type_weights() -> dict[str, float]:
    bicycle_share = CLASS_SHARES["bicycle"] / len(BICYCLE_TYPES)
    return {**{t: CLASS_SHARES["vehicle"] * share for t, share in VEHICLE_MIX.items()},
            **{t: bicycle_share for t in BICYCLE_TYPES},
            "Pedestrian": CLASS_SHARES["Pedestrian"], "Trafficcone": CLASS_SHARES["Trafficcone"]}


TYPE_WEIGHTS = _type_weights()


# --- output -----------------------------------------------------------------------------------
def _package_version(name: str) -> str | None:
    try:
        return version(name)
    except PackageNotFoundError:
        return None


def machine() -> dict:
    """Where the figures came from; the load average says how busy the machine was at the start."""
    return {"platform": platform.platform(), "machine": platform.machine(),
            "processor": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "load_average": list(os.getloadavg()), "python": platform.python_version(),
            **{name: _package_version(package) for name, package in
               (("numpy", "numpy"), ("torch", "torch"), ("zenoh", "eclipse-zenoh"), ("msgpack", "msgpack"),
                ("zstandard", "zstandard"))}}


def machine_line(description: dict) -> str:
    return (f"{description['processor']}, {description['cpu_count']} CPUs, {description['platform']}, "
            f"Python {description['python']}, load average {description['load_average'][0]:.2f} at the start")


def add_output_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("--quick", action="store_true", help="a few repetitions only (for the tests)")
    parser.add_argument("--json", type=Path, default=Path(f"bench/results/{name}.json"),
                        help="where to write the figures (default: %(default)s)")


def percentiles_with_count(values) -> dict[str, float | int | None]:
    """The nodes' percentiles (p50, p95; None where there are no values), and ``n``: how many values."""
    return {**percentiles(values), "n": len(values)}


def write_results(path: Path, results: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2))
    print(f"\nfigures in {path}", file=sys.stderr)


# --- a real scene with N agents placed in its grids ---------------------------------------------
class StagedDataset(Dataset):
    """A scene's frames, calibration and map, with every frame's labels built beforehand.

    Perception is then timed without reading label files: it is the detector's compute that
    scales with the agents (a learned backend reads sensor data there instead)."""

    def __init__(self, root: Path):
        super().__init__(root)
        self.staged: dict[tuple[str, str], LabelSet] = {}

    def labels(self, frame: SideFrame) -> LabelSet:
        return self.staged[(frame.side, frame.frame_id)]

    def file_labels(self, frame: SideFrame) -> LabelSet:
        return super().labels(frame)


@dataclass(frozen=True)
class CoopFrame:
    """One cooperative pair of the sequence: both sides' frames, the vehicle's index and T_inf_veh."""

    vehicle: SideFrame
    infra: SideFrame
    vehicle_index: int
    T_inf_veh: np.ndarray


@dataclass
class BenchScene:
    dataset: StagedDataset
    sequence: str
    track: EgoTrack
    pairs: list[CoopFrame]

    def perception(self, side: str, seed: int) -> Perception:
        """The emulated backend over the staged labels, as a node builds it."""
        return build_perception("emulated", PerceptionSource(self.dataset, side, seed, BENCH_SCENE))

    @classmethod
    def open(cls, scene: str = BENCH_SCENE) -> BenchScene:
        resolved = resolve_scene(scene)
        dataset = StagedDataset(resolved.root)
        track = EgoTrack.of(dataset, resolved.sequence)
        index = {frame_id: k for k, frame_id in enumerate(track.frame_ids)}
        pairs = [CoopFrame(dataset.frame(VEHICLE, p.vehicle_frame),
                           dataset.frame(INFRASTRUCTURE, p.infrastructure_frame),
                           index[p.vehicle_frame], dataset.pose_chain(p).T_inf_veh)
                 for p in dataset.sequence_pairs(resolved.sequence)]
        return cls(dataset, resolved.sequence, track, pairs)

    def stage_file_labels(self) -> None:
        """The scene's own labels, read once."""
        for pair in self.pairs:
            for frame in (pair.vehicle, pair.infra):
                self.dataset.staged[(frame.side, frame.frame_id)] = self.dataset.file_labels(frame)

    def stage_agents(self, n: int, seed: int) -> list[int]:
        """N agents per side; returns how many of them the two sides share, per pair.

        The infrastructure's N agents stand still in its grid. The vehicle sees those of them
        that fall in its own grid (so that fusion has real matches), and the rest of its N are
        its own, fixed around it (traffic moving with the ego)."""
        rng = np.random.default_rng(seed)
        infra_types, infra_boxes = _random_agents(rng, n, INFRA_GRID, INFRA_SENSOR.height)
        own_types, own_boxes = _random_agents(rng, n, VEHICLE_GRID, VEHICLE_SENSOR.height, keep_clear=_ego_region)
        infra_labels = _label_set(infra_types, infra_boxes, [f"inf-{i}" for i in range(n)])
        shared_counts = []
        for pair in self.pairs:
            seen = transform_boxes(pair.T_inf_veh, infra_boxes)
            inside = np.flatnonzero(_inside(VEHICLE_GRID, seen[:, :2]) & ~_ego_region(seen[:, :2]))[:n]
            fill = n - len(inside)
            self.dataset.staged[(INFRASTRUCTURE, pair.infra.frame_id)] = infra_labels
            self.dataset.staged[(VEHICLE, pair.vehicle.frame_id)] = _label_set(
                [infra_types[i] for i in inside] + own_types[:fill], np.concatenate([seen[inside], own_boxes[:fill]]),
                [f"seen-{i}" for i in inside] + [f"own-{j}" for j in range(fill)])
            shared_counts.append(len(inside))
        return shared_counts


def _inside(grid: BevGrid, xy: np.ndarray) -> np.ndarray:
    m = GRID_MARGIN_M
    return ((xy[:, 0] > grid.x_min + m) & (xy[:, 0] < grid.x_max - m) &
            (xy[:, 1] > grid.y_min + m) & (xy[:, 1] < grid.y_max - m))


def _ego_region(xy: np.ndarray) -> np.ndarray:
    """Where the ego itself stands, with fusion's margin around it: no agent is placed on it."""
    half_l, half_w = EGO_FOOTPRINT[0] / 2 + EGO_MARGIN_M, EGO_FOOTPRINT[1] / 2 + EGO_MARGIN_M
    return (np.abs(xy[:, 0]) < half_l) & (np.abs(xy[:, 1]) < half_w)


def _random_agents(rng: np.random.Generator, n: int, grid: BevGrid, sensor_height: float,
                   keep_clear=None) -> tuple[list[str], np.ndarray]:
    """N boxes on the ground (``sensor_height`` below the sensor) at uniform places in ``grid``."""
    types = list(rng.choice(list(TYPE_WEIGHTS), n,
                            p=np.array(list(TYPE_WEIGHTS.values())) / sum(TYPE_WEIGHTS.values())))
    xy = np.zeros((0, 2))
    while len(xy) < n:  # a few draws at most: the ego's region is a small part of the grid
        draw = rng.uniform((grid.x_min + GRID_MARGIN_M, grid.y_min + GRID_MARGIN_M),
                           (grid.x_max - GRID_MARGIN_M, grid.y_max - GRID_MARGIN_M), (n, 2))
        xy = np.concatenate([xy, draw if keep_clear is None else draw[~keep_clear(draw)]])[:n]
    sizes = np.array([SIZES[t] for t in types]).reshape(-1, 3)
    boxes = np.column_stack([xy, -sensor_height + sizes[:, 2] / 2, sizes, rng.uniform(-np.pi, np.pi, n)])
    return [str(t) for t in types], boxes


def _label_set(types: list[str], boxes: np.ndarray, track_ids: list[str]) -> LabelSet:
    return LabelSet("placed", tuple(ObjectLabel(t, class_of(t), tuple(float(v) for v in box), track_id, 0, 0)
                                    for t, box, track_id in zip(types, boxes, track_ids)))

"""Training of the planner by imitation of the expert (``python -m training --group planner``).

The fused scene of every vehicle frame is the one the vehicle's own pipeline fuses
(``VehiclePipeline.fuse``, univ2x, the learned modules of the weights folder): the
infrastructure's hybrid frames built by its own producer at 2 Hz and used without latency, the
newest published by ``t_v``, the vehicle's perception, mapping and occupancy head as it runs
them.

The target is the expert's 10 waypoints, expressed along and across the reference path; the
network places its waypoints on the path, and the loss is their mean Euclidean distance to the
expert's, i.e. the L2 figure the metric reports.
Held-out seeds are scored with ``evaluation.planning`` for the baseline and the learned
planner, each with and without the refinement.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from evaluation.planning import PlanningAccumulator
from infra_node.producer import HybridProducer
from models.detections import Detections
from models.learned.planner import GROUP, LearnedPlanner, PlannerInputs  # noqa: F401
from models.learned.trainable import PlannerNet, params_of, torch_batch
from models.mapping import MapElements
from models.perception import SensorFrame
from models.plan_refinement import PlanRefiner
from models.planner import HISTORY_FRAMES, STEPS, BaselinePlanner
from scenarios.dataset import INFRASTRUCTURE, VEHICLE
from scenarios.geometry import VEHICLE_GRID
from scenarios.maps import HDMap
from training.loop import descend
from training.samples import SceneTrace, held_out_split, side_perception
from vehicle_node.pipeline import UnitView, VehiclePipeline

PUBLISH_PERIOD_US = 500_000
BATCH = 128
LEARNING_RATE = 2e-3
WEIGHT_DECAY = 1e-4
MAX_STEPS = 4000
CURVE_EVERY = 100


@dataclass(frozen=True)
class FusedFrame:
    """What the planner reads in one vehicle frame, and what it is scored against."""

    k: int
    history: np.ndarray        # (K, 4, 4)
    history_us: np.ndarray     # (K,)
    command: str
    occupancy: np.ndarray      # fused P(t_v), vehicle grid
    detections: Detections     # fused, confident
    lanes: MapElements
    expert: np.ndarray         # (10, 2)
    future_boxes: list
    drivable: np.ndarray


def _published(t_us: np.ndarray) -> np.ndarray:
    """Indices of the infrastructure frames its node publishes: the first of each 2 Hz slot."""
    slots = (t_us - t_us[0]) // PUBLISH_PERIOD_US
    return np.flatnonzero(np.concatenate([[True], np.diff(slots) > 0]))


def fused_frames(trace: SceneTrace) -> list[FusedFrame]:
    """Every vehicle frame with an expert future and a map, fused as the pipeline fuses it (univ2x)."""
    if trace.hd_map is None:
        return []
    scene = trace.source.scene
    producer = HybridProducer(trace.dataset, trace.sequence, "rsu-0", trace.seed,
                              side_perception(trace.perception, trace.dataset, INFRASTRUCTURE, trace.seed, scene))
    infra_frames = trace.dataset.sequence_frames(INFRASTRUCTURE, trace.sequence)
    published = set(_published(trace.infra.t_us).tolist())
    sent = {}  # the producer perceives every frame, in order (tracking and the query flow need them)
    for j, frame in enumerate(infra_frames):
        capture = producer.perceive(frame)
        if j in published:
            sent[j] = producer.frame(len(sent), frame, capture)
    pipeline = VehiclePipeline("univ2x", trace.hd_map, trace.seed,
                               side_perception(trace.perception, trace.dataset, VEHICLE, trace.seed, scene))
    vehicle, t_sent = trace.vehicle, np.array(sorted(sent))
    pair_of = {p.vehicle_index: p for p in trace.pairs}
    out = []
    for k, frame in enumerate(trace.dataset.sequence_frames(VEHICLE, trace.sequence)):
        arrived = t_sent[trace.infra.t_us[t_sent] <= vehicle.t_us[k]]
        pair = pair_of.get(k)
        infra = sent[int(arrived[-1])] if pair is not None and len(arrived) else None
        fused = pipeline.fuse(SensorFrame.of(trace.dataset, frame),
                              [UnitView(infra, pair.T_inf_veh)] if infra is not None else [])
        truth = trace.truth.at(k)
        if pair is None or truth is None or truth.expert is None or truth.drivable is None:
            continue
        first = max(0, k - HISTORY_FRAMES + 1)
        out.append(FusedFrame(k, vehicle.T_sensor_world[first:k + 1], vehicle.t_us[first:k + 1], pair.command,
                              fused.occupancy, fused.detections, fused.lanes, truth.expert, truth.future_boxes,
                              truth.drivable))
    return out


@dataclass
class Samples:
    inputs: list[PlannerInputs]
    along: np.ndarray    # (N, STEPS) the expert's arc length along the reference path
    across: np.ndarray   # (N, STEPS)


def samples_of(frames: list[FusedFrame], planner: LearnedPlanner) -> Samples:
    inputs, along, across = [], [], []
    for f in frames:
        path, x = planner.inputs(f.history, f.history_us, f.command, f.occupancy, f.detections, f.lanes)
        s, d = path.to_path_frame(f.expert)
        inputs.append(x)
        along.append(s)
        across.append(d)
    return Samples(inputs, np.array(along, np.float32).reshape(-1, STEPS),
                   np.array(across, np.float32).reshape(-1, STEPS))


def _l2(net: PlannerNet, x: dict[str, torch.Tensor], along: torch.Tensor, across: torch.Tensor) -> torch.Tensor:
    """Mean distance to the expert's waypoints: the plan keeps to the path, the expert strays across it."""
    return torch.sqrt((net(**x) - along) ** 2 + across ** 2 + 1e-6).mean()


def fit(samples: Samples, budget_s: float, seed: int, steps: int = MAX_STEPS) -> tuple[PlannerNet, list[float]]:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = PlannerNet()
    x = torch_batch(samples.inputs)
    along, across = torch.from_numpy(samples.along), torch.from_numpy(samples.across)
    optimiser = torch.optim.AdamW(net.parameters(), lr=LEARNING_RATE, weight_decay=WEIGHT_DECAY)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, steps)
    deadline = time.monotonic() + budget_s
    net.train()

    def loss_of() -> torch.Tensor:
        idx = torch.from_numpy(rng.integers(0, len(along), BATCH))
        return _l2(net, {k: v[idx] for k, v in x.items()}, along[idx], across[idx])

    curve = descend(loss_of, optimiser, schedule, steps, deadline, CURVE_EVERY)
    net.eval()
    return net, curve


def evaluate(net: PlannerNet, scenes: list[tuple[HDMap, list[FusedFrame]]], refiner: PlanRefiner | None = None) -> dict:
    """Planning metrics of the baseline and the learned planner, each without and with the
    refinement, on the same fused frames; and the learned planner's time per frame."""
    refiner = refiner or PlanRefiner(VEHICLE_GRID)
    variants = ("baseline", "baseline+refine", "learned", "learned+refine")
    scores = {v: PlanningAccumulator() for v in variants}
    network_ms, refine_ms = [], []
    for hd_map, frames in scenes:
        baseline = BaselinePlanner(hd_map, VEHICLE_GRID)
        learned = LearnedPlanner(hd_map, VEHICLE_GRID, params_of(net), refine=False)
        for f in frames:
            plans = {"baseline": baseline.plan(f.history, f.history_us, f.command, f.occupancy)}
            started = time.perf_counter()
            plans["learned"] = learned.plan(f.history, f.history_us, f.command, f.occupancy, f.detections, f.lanes)
            network_done = time.perf_counter()
            # the drivable raster the planner draws from the map is the one the metric reads
            plans["learned+refine"] = refiner.refine(plans["learned"], f.occupancy, f.detections, f.drivable)
            refine_done = time.perf_counter()
            plans["baseline+refine"] = refiner.refine(plans["baseline"], f.occupancy, f.detections, f.drivable)
            network_ms.append((network_done - started) * 1e3)
            refine_ms.append((refine_done - network_done) * 1e3)
            for v in variants:
                scores[v].add_frame(plans[v], f.expert, f.future_boxes, f.drivable)
    timing = {name: {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95))}
              for name, ms in (("network_ms", network_ms), ("refine_ms", refine_ms)) if ms}
    return {"frames": scores["learned"].num_frames, **{v: s.summary() for v, s in scores.items()}, "timing": timing}


def train(traces: list[SceneTrace], budget_s: float, seed: int) -> tuple[dict[str, torch.nn.Module], dict]:
    """The planner network within ``budget_s`` (fused scenes, training and held-out evaluation included)."""
    start = time.monotonic()
    traces, held_out = held_out_split(traces)
    # it plans along the map's lanes: a sequence without a map is no planner sample
    parts = [samples_of(fused_frames(trace), LearnedPlanner(trace.hd_map, VEHICLE_GRID)) for trace in traces
             if trace.hd_map is not None]
    samples = Samples([x for p in parts for x in p.inputs], np.concatenate([p.along for p in parts]),
                      np.concatenate([p.across for p in parts]))
    samples_s = time.monotonic() - start
    evaluation_reserve = 0.2 * budget_s if held_out else 0.0
    net, curve = fit(samples, max(budget_s - samples_s - evaluation_reserve, 1.0), seed)
    report = {"samples": len(samples.inputs), "sample_seconds": round(samples_s, 1),
              "train_seconds": round(time.monotonic() - start - samples_s, 1), "l2_loss": curve,
              "curve_every_steps": CURVE_EVERY}
    if held_out:
        scenes = [(trace.hd_map, fused_frames(trace)) for trace in held_out if trace.hd_map is not None]
        report["heldout"] = {"traces": [[t.name, t.seed] for t in held_out], **evaluate(net, scenes)}
    report["seconds"] = round(time.monotonic() - start, 1)
    return {"net": net}, report


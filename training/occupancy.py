"""Training of the occupancy heads (``python -m training --group occupancy``).

Two stages per side, each head in its own grid:

1. P0, supervised: binary cross-entropy of the head's P0 against the ground-truth occupancy of
   that side's own labelled boxes in the same frame (``evaluation.occupancy.occupancy_of_boxes``),
   on the cells the detections reach. A stack whose detector has an occupancy head (``lidar``)
   has no such stage: its P0 is the detector's (``models.lidar.occupancy``, trained with the
   detector), which the traces hold, and its heads are the flow nets alone.
2. P1 (OccFlowNet), self-supervised, labels-free: for a frame k and a later frame k' of the same
   side (2, 5, 7, 10, 12, 15, 17 and 20 frames later, i.e. Δ = t_k' - t_k from about 0.2 to 2 s),
   the target is P0 of frame k' (the stage-1 head's own, or the detector's), carried into
   frame k's grid through the side's own sensor poses (bilinear). What is judged downstream is
   whether P0(k) + Δ P1(k) reaches 0.5 (clipping to [0, 1] never changes that), so the loss reads
   the margin m = P0 + Δ P1 - 0.5 through sigmoid(10 m): one minus the soft IoU of the batch
   (the metric sums intersection and union over cells, as a batch of cells from many frames
   does) plus 0.05 x binary cross-entropy against the target. Cross-entropy alone calibrates,
   and a calibrated flow hedges a fast car's future below 0.5 everywhere. P0 is frozen here.

Evaluation (the held-out training seeds, ``training.samples.held_out_split``): IoU near and far
(``evaluation.occupancy``) of P(t) = clip(P0 + t P1, 0, 1) against the side's labels at t = 0, 0.5,
1, 1.5, 2 s, moved into the frame at capture, beside the interim analytic
``models.occupancy.occupancy_from_detections``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import nn

from evaluation.occupancy import OccupancyAccumulator, occupancy_of_boxes
from models.detections import Detections
from models.learned.occupancy import GROUP, SIDE_GRIDS, LearnedOccupancy, cell_features  # noqa: F401 - GROUP: what `python -m training` saves under
from models.learned.trainable import OccupancyHead, params_of
from models.occupancy import occupancy_from_detections
from scenarios.geometry import BevGrid, invert, transform_boxes, transform_points
from training.loop import descend
from training.samples import SceneTrace, SideTrace, held_out_split

SAMPLE_STRIDE = 3          # frames between training samples of one side
CELLS_PER_FRAME = 1024     # cells drawn per sample frame (neighbouring cells are much alike)
FLOW_STEPS = (2, 5, 7, 10, 12, 15, 17, 20)  # later frames of the flow targets: 0.2 to 2 s at 10 Hz
BATCH = 4096
LEARNING_RATE = 3e-3
MAX_STEPS = {"p0": 4000, "flow": 4000}   # per side; the time budget may stop it earlier
MARGIN_SHARPNESS = 10.0
FLOW_BCE_WEIGHT = 0.05  # mostly soft IoU: cross-entropy alone makes the flow hedge below 0.5
EVAL_STRIDE = 5
EVAL_TIMES_S = (0.0, 0.5, 1.0, 1.5, 2.0)
CURVE_EVERY = 100


def side_traces(trace: SceneTrace) -> dict[str, SideTrace]:
    return {"vehicle": trace.vehicle, "infra": trace.infra}


@dataclass
class SideSamples:
    """Training cells of one side, stacked over frames; ``xy`` in the frame of their capture."""

    features: np.ndarray      # (N, F)
    occupied: np.ndarray      # (N,) ground truth of the same frame, 0 / 1
    xy: np.ndarray            # (N, 2)
    frame: np.ndarray         # (N,) index into ``frames``
    frames: list[tuple[int, int]]  # (trace, frame k)
    p0: np.ndarray | None     # (N,) the detector's P0 there, where the traces have it


def _side_samples(traces: list[SceneTrace], side: str, rng: np.random.Generator) -> SideSamples:
    grid = SIDE_GRIDS[side]
    centres = grid.cell_centres().reshape(-1, 2)
    parts, frames = [], []
    for t, trace in enumerate(traces):
        trace_side = side_traces(trace)[side]
        for k in range(0, len(trace_side.t_us), SAMPLE_STRIDE):
            features = cell_features(trace_side.detections[k], grid)
            if len(features.cells) == 0:
                continue
            pick = rng.choice(len(features.cells), min(CELLS_PER_FRAME, len(features.cells)), replace=False)
            cells = features.cells[pick]
            truth = occupancy_of_boxes(trace_side.truth_boxes[k], grid).reshape(-1)[cells]
            p0 = trace_side.p0[k].reshape(-1)[cells] if trace_side.p0 is not None else np.full(len(cells), np.nan)
            parts.append((features.values[pick], truth.astype(np.float32), centres[cells].astype(np.float32),
                          np.full(len(cells), len(frames)), p0.astype(np.float32)))
            frames.append((t, k))
    if not parts:
        raise ValueError(f"no {side} detections in the training traces")
    features, occupied, xy, frame, p0 = (np.concatenate(column) for column in zip(*parts))
    if np.isnan(p0).any() and not np.isnan(p0).all():
        raise ValueError(f"{side} traces with and without the detector's P0: train on one perception backend")
    return SideSamples(features, occupied, xy, frame, frames, None if np.isnan(p0).all() else p0)


def _bilinear(image: np.ndarray, grid: BevGrid, xy: np.ndarray) -> np.ndarray:
    """``image`` (H, W) at metric points ``xy`` (N, 2), 0 outside the grid."""
    pix = grid.to_pixels(xy) - 0.5
    c0, r0 = np.floor(pix[:, 0]).astype(np.int64), np.floor(pix[:, 1]).astype(np.int64)
    fc, fr = pix[:, 0] - c0, pix[:, 1] - r0
    padded = np.pad(image, 1)  # so that the neighbours of an edge cell read 0
    rows, cols = image.shape
    out = np.zeros(len(xy), np.float32)
    for dr, dc, w in ((0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc), (1, 0, fr * (1 - fc)), (1, 1, fr * fc)):
        r, c = np.clip(r0 + dr + 1, 0, rows + 1), np.clip(c0 + dc + 1, 0, cols + 1)
        out += (w * padded[r, c]).astype(np.float32)
    return out


def _flow_targets(head: OccupancyHead, traces: list[SceneTrace], side: str, samples: SideSamples):
    """Per training cell and later step: P0 there at t_k' (the detector's where the traces hold it,
    else the head's own), Δ in seconds, and whether frame k' exists. Labels-free: only the side's
    perception and sensor poses."""
    grid = SIDE_GRIDS[side]
    model = LearnedOccupancy({side: params_of(head)}) if samples.p0 is None else None
    n = len(samples.occupied)
    target, dt, valid = (np.zeros((n, len(FLOW_STEPS)), np.float32) for _ in range(3))
    by_trace: dict[int, list[int]] = {}
    for f, (t, _) in enumerate(samples.frames):
        by_trace.setdefault(t, []).append(f)
    for t, frame_ids in by_trace.items():
        trace_side = side_traces(traces[t])[side]
        teacher: dict[int, np.ndarray] = {}
        for f in frame_ids:
            k = samples.frames[f][1]
            rows = np.flatnonzero(samples.frame == f)
            for j, step in enumerate(FLOW_STEPS):
                later = k + step
                if later >= len(trace_side.t_us):
                    continue
                if later not in teacher:
                    teacher[later] = trace_side.p0[later].astype(np.float32) if model is None else \
                        model.occupancy_maps(trace_side.detections[later], grid)[0]
                to_later = invert(trace_side.T_sensor_world[later]) @ trace_side.T_sensor_world[k]
                moved = transform_points(to_later, samples.xy[rows].astype(np.float64))
                target[rows, j] = _bilinear(teacher[later], grid, moved)
                dt[rows, j] = (trace_side.t_us[later] - trace_side.t_us[k]) / 1e6
                valid[rows, j] = 1.0
    return target, dt, valid


def _train_stage(loss_of: Callable[[np.ndarray], torch.Tensor], parameters, n: int, steps: int, deadline: float,
                 rng: np.random.Generator) -> list[float]:
    optimiser = torch.optim.Adam(parameters, lr=LEARNING_RATE)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, steps)
    return descend(lambda: loss_of(rng.integers(0, n, BATCH)), optimiser, schedule, steps, deadline, CURVE_EVERY)


def train_side(traces: list[SceneTrace], side: str, deadline_p0: float, deadline_flow: float, seed: int,
               steps: dict[str, int] = MAX_STEPS) -> tuple[OccupancyHead, dict]:
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    samples = _side_samples(traces, side, rng)
    head = OccupancyHead(makes_p0=samples.p0 is None)
    x = torch.from_numpy(samples.features)
    occupied = torch.from_numpy(samples.occupied)
    p0_curve = None
    if samples.p0 is None:
        bce = nn.BCEWithLogitsLoss()
        p0_curve = _train_stage(lambda idx: bce(head.p0_logit(x[idx]), occupied[idx]), head.p0_net.parameters(),
                                len(occupied), steps["p0"], deadline_p0, rng)
    head.eval()
    target, dt, valid = (torch.from_numpy(a) for a in _flow_targets(head, traces, side, samples))
    if samples.p0 is None:
        with torch.no_grad():
            p0 = torch.sigmoid(head.p0_logit(x))
    else:
        p0 = torch.from_numpy(samples.p0)

    def flow_loss(idx: np.ndarray) -> torch.Tensor:
        margin = p0[idx, None] + dt[idx] * head.flow(x[idx], p0[idx])[:, None] - 0.5
        logit, y, w = MARGIN_SHARPNESS * margin, target[idx], valid[idx]
        bce = ((nn.functional.binary_cross_entropy_with_logits(logit, y, reduction="none") * w).sum()
               / w.sum().clamp(min=1.0))
        p = torch.sigmoid(logit) * w
        soft_iou = (p * y).sum() / (p + y * w - p * y).sum().clamp(min=1e-6)
        return FLOW_BCE_WEIGHT * bce + (1.0 - soft_iou)

    head.train()
    flow_curve = _train_stage(flow_loss, head.flow_net.parameters(), len(occupied), steps["flow"], deadline_flow, rng)
    head.eval()
    return head, {"cells": int(len(occupied)), "frames": len(samples.frames), "p0_bce": p0_curve,
                  "flow_loss": flow_curve, "curve_every_steps": CURVE_EVERY}


MapsFn = Callable[[Detections, BevGrid, np.ndarray | None], tuple[np.ndarray, np.ndarray]]


def evaluate(maps: MapsFn, traces: list[SceneTrace], side: str, times_s=EVAL_TIMES_S) -> dict:
    """IoU near / far of clip(P0 + t P1) against the side's labels at t, in the frame at capture;
    ``maps`` is given each frame's detections, the grid and the detector's P0 (where the traces
    hold it)."""
    grid = SIDE_GRIDS[side]
    accumulators = {t: OccupancyAccumulator(grid) for t in times_s}
    for trace in traces:
        trace_side = side_traces(trace)[side]
        times = (trace_side.t_us - trace_side.t_us[0]) / 1e6
        for k in range(0, len(times), EVAL_STRIDE):
            if times[k] + max(times_s) > times[-1] + 0.05:
                break
            given = trace_side.p0[k].astype(np.float32) if trace_side.p0 is not None else None
            p0, p1 = maps(trace_side.detections[k], grid, given)
            for t, accumulator in accumulators.items():
                j = int(np.argmin(np.abs(times - times[k] - t)))
                boxes = transform_boxes(invert(trace_side.T_sensor_world[k]) @ trace_side.T_sensor_world[j],
                                        trace_side.truth_boxes[j])
                accumulator.add_frame(np.clip(p0 + t * p1, 0.0, 1.0), boxes)
    per_time = {f"{t:.1f}s": accumulator.summary() for t, accumulator in accumulators.items()}
    mean = {key: float(np.mean([v[key] for v in per_time.values() if v[key] is not None]))
            for key in ("iou_near", "iou_far")}
    return {"by_time": per_time, "mean": mean}


def evaluate_against_analytic(model: LearnedOccupancy, traces: list[SceneTrace]) -> dict:
    return {side: {"learned": evaluate(model.occupancy_maps, traces, side),
                   "analytic": evaluate(lambda dets, grid, _: occupancy_from_detections(dets, grid), traces, side)}
            for side in SIDE_GRIDS}


def train(traces: list[SceneTrace], budget_s: float, seed: int) -> tuple[dict[str, nn.Module], dict]:
    """Both sides' heads within ``budget_s`` (sample building and held-out evaluation included)."""
    start = time.monotonic()
    traces, held_out = held_out_split(traces)
    evaluation_reserve = 0.15 * budget_s
    share = (budget_s - evaluation_reserve) / len(SIDE_GRIDS)
    heads, curves = {}, {}
    for i, side in enumerate(SIDE_GRIDS):
        side_start = start + i * share
        heads[side], curves[side] = train_side(traces, side, side_start + 0.55 * share, side_start + share, seed + i)
    report = {"train_seconds": round(time.monotonic() - start, 1), "curves": curves}
    if held_out:
        learned = LearnedOccupancy({s: params_of(h) for s, h in heads.items()})
        report["heldout"] = {"traces": [[t.name, t.seed] for t in held_out],
                             **evaluate_against_analytic(learned, held_out)}
    report["seconds"] = round(time.monotonic() - start, 1)
    return heads, report


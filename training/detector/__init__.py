"""Training of the BEV detector of the ``lidar`` backend (``python -m training --group detector``).

The network: the raster (``models.lidar.raster``, 7 channels, 256 x 256 at 0.4 m) through a
strided 3 x 3 convolution to 16 channels at stride 2, then two stages of two 3 x 3 convolutions
(32 channels at stride 4, 64 at stride 8), the stride-8 features up to stride 4 (a 2 x 2
transposed convolution) and joined with the stride-4 ones by a 3 x 3 convolution (the BEV
features, 32 channels at 1.6 m), 1 x 1 heads
(``models.lidar.heads``: heat map per class, offset, height, log size, the axis as sin and cos of
twice the heading, the direction logit), and the occupancy head (``models.lidar.occupancy``: a
3 x 3 convolution and 16 logits per output cell, P0 at the raster's 0.4 m). 0.25 GMAC a frame;
each convolution with batch norm and ReLU.

Targets, per frame of a side, from that side's own labels (what its sensor has at least 5 returns
on): a Gaussian peak per object on its class's heat map, at its centre's cell, its radius from
the box's footprint in output cells (CenterNet's rule: the offset at which a box still overlaps
its shifted self by ``MIN_OVERLAP``); the regressions and the direction at that cell
(``models.lidar.heads.encode_heading``); the cells of the raster under the boxes' footprints.
Loss: CenterNet's focal loss on the heat maps, L1 on the regressions and binary cross-entropy on
the direction logit at the objects' cells, and binary cross-entropy plus one minus the soft IoU
on the occupancy. Augmentation: a mirror across the sensor's x axis (y and the heading negated;
the targets are made of the mirrored boxes), half the time.

One network serves both sides and both fusions that run it on what two sensors saw: the raster's
heights are above each frame's ground, so a roof and a pole LiDAR look alike but for their
viewpoint, and it trains on four kinds of frames, each side's own (its own labels), and the
vehicle's frames with a unit frame as old as the run's (the pair's, or up to five frames older,
in turn: ``frames.LATENCY_FRAMES``), against the cooperative labels (what either sensor has
returns on): ``merged``, the clouds merged as early fusion merges them (the unit's moving
labelled objects' returns moved to the vehicle's time, as the vehicle moves its tracks'), and
``fused``, feature fusion's map: the unit's backbone features warped into the vehicle's grid
(``grid_sample`` through the pair's pose chain, as ``models.fusion.warp_features_to_vehicle``
does), half the time only the cells where2comm sends, fused with the vehicle's by the learned
fusion (``network.FeatureFusionNet``: the maxout plus a correction told the unit's yaw, the
map's age and where it has cells), ``FUSED_SHARE`` of the steps, a half batch each, the
backbones and the fusion trained through the warp, each side's features only on the objects its
own cloud has returns on: ``seen``, ``taught_cells``). Evaluation, of the exported graphs as
the nodes run them: car AP (BEV IoU 0.5), headings and P0's occupancy IoU per kind of frame on
the held-out sources (``training.samples.held_out_split``'s policy), fused frames with the
unit's whole map (feature fusion's) and with its confident cells only (where2comm's,
``fused_sparse``).

The weights file holds the network as four ONNX graphs, the backbone (raster to features), the
heads (features to the maps), the occupancy head (features to its logits) and the fusion, batch
norm folded into the convolutions, which the nodes run with OpenCV (``models.lidar.detector``).

    network          the backbone, the heads, the occupancy head and the fusion
    frames           the sample frames of each kind, per training source
    gradient_mask    which objects each side's sensor saw, and the cells its features learn from
    feature_fusion   the fused frames' warp and fusion in torch
    batches          the targets, the mirror and the batches of inputs and targets
    losses           the loss of a batch and its parts
    evaluation       the held-out figures
    export           the ONNX graphs of the weights file
"""
from __future__ import annotations

import time

import numpy as np
import torch

from models.lidar.detector import GROUP, BevDetector
from models.lidar.raster import RASTERS
from scenarios.dataset import VEHICLE
from training.loop import descend
from training.samples import held_out_split

from .batches import batch_of, mirrored, targets
from .evaluation import car_heading_errors, graph_outputs, heading_shares, held_out_ap, held_out_figures
from .export import graphs
from .feature_fusion import fused_features, unit_theta
from .frames import FUSED, MERGED, SceneFrames, aged_unit, scene_frames
from .gradient_mask import SEEN_RETURNS, seen, taught_cells
from .losses import LOSSES, loss_of
from .network import BevCenterNet

__all__ = ["FUSED", "GROUP", "MERGED", "SEEN_RETURNS", "BevCenterNet", "aged_unit", "car_heading_errors",
           "fused_features", "graph_outputs", "graphs", "heading_shares", "held_out_ap",
           "held_out_figures", "mirrored", "scene_frames", "seen", "targets", "taught_cells", "train", "unit_theta"]

BATCH = 8
LEARNING_RATE = 2e-3
MAX_STEPS = 3000           # about 13 minutes here; the time budget is a safety stop
FUSED_SHARE = 0.3          # of the training steps, those on feature fusion's fused maps
CURVE_EVERY = 25


def train(scenes: list[SceneFrames], budget_s: float, seed: int, max_steps: int = MAX_STEPS,
          batch: int = BATCH) -> tuple[dict[str, dict[str, np.ndarray]], dict]:
    """The detector trained on ``scenes`` less the held-out ones within ``budget_s``: its weights
    file's arrays and its record (curves, held-out car AP, times)."""
    fitting, held = held_out_split(scenes)
    training = [side for scene in fitting for side in scene.sides]
    held_out = [side for scene in held for side in scene.sides]
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    started = time.monotonic()
    net = BevCenterNet()
    optimiser = torch.optim.AdamW(net.parameters(), lr=LEARNING_RATE, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, LEARNING_RATE, total_steps=max_steps, pct_start=0.1)
    plain = [(f, k) for f, side in enumerate(training) if side.kind != FUSED for k in range(len(side))]
    fused = [(f, k) for f, side in enumerate(training) if side.kind == FUSED for k in range(len(side))]
    parts: dict[str, list[float]] = {name: [] for name in LOSSES}

    def step_loss() -> torch.Tensor:
        # a fused sample runs the backbone twice: half as many of them make a step of the same cost
        pool, size = (fused, max(batch // 2, 1)) if fused and rng.random() < FUSED_SHARE else (plain, batch)
        picks = [pool[i] for i in rng.choice(len(pool), min(size, len(pool)), replace=False)]
        total, *losses = loss_of(net, batch_of(training, picks, rng))
        for name, loss in zip(parts, losses):
            parts[name].append(float(loss.detach()))
        return total

    curve = descend(step_loss, optimiser, schedule, max_steps, started + budget_s, CURVE_EVERY)
    trained_s = time.monotonic() - started
    record = {"loss": curve, "steps": len(parts["heat"]), "batch": batch, "train_frames": len(plain) + len(fused),
              **{f"{name}_loss_last": float(np.mean(values[-CURVE_EVERY:])) for name, values in parts.items()},
              "train_s": round(trained_s, 1)}
    exported = graphs(net)
    record["held_out"] = held_out_figures(BevDetector.from_graphs(exported, RASTERS[VEHICLE]), held_out) \
        if held_out else None
    record["traces"] = {"trained": [scene.source.record() for scene in fitting],
                        "held_out": [scene.source.record() for scene in held]}
    return {GROUP: exported}, record

"""The detector's losses on a batch: focal loss on the heat maps, L1 on the regressions, binary
cross-entropy on the direction, and binary cross-entropy plus one minus the soft IoU on the occupancy."""
from __future__ import annotations

import torch
from torch import nn

from models.lidar.heads import DIRECTION, NUM_CLASSES
from models.lidar.raster import STRIDE

from .batches import Batch
from .feature_fusion import fused_features
from .network import BevCenterNet


def outputs(net: BevCenterNet, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """The heads' maps and the occupancy logits of a batch (all of one kind: fused or not)."""
    if batch.unit_inputs is None:
        return net(batch.inputs)
    return net.decode(fused_features(net, batch.inputs, batch.unit_inputs, batch.unit_theta, batch.context,
                                     batch.sparse, batch.taught))


def focal_loss(logits: torch.Tensor, heat: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss (alpha 2, beta 4), per object."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    positive = heat.eq(1.0).float()
    pos = torch.log(p) * (1 - p) ** 2 * positive
    neg = torch.log(1 - p) * p ** 2 * (1 - heat) ** 4 * (1 - positive)
    return -(pos.sum() + neg.sum()) / positive.sum().clamp(min=1.0)


REGRESSED = slice(NUM_CLASSES, DIRECTION.start)   # the heads learnt by L1: offset, height, log size, axis


LOSSES = ("heat", "regression", "direction", "occupancy")


def loss_of(net: BevCenterNet, batch: Batch) -> tuple[torch.Tensor, ...]:
    """The loss of a batch and its parts (``LOSSES``): heat maps, regressions (per object), direction
    (per object), and occupancy (binary cross-entropy per cell plus one minus the batch's soft IoU:
    the cells under footprints are a few in a hundred, and the metric is their IoU)."""
    out, occupancy = outputs(net, batch)
    heat_loss = focal_loss(out[:, :NUM_CLASSES], batch.heat)
    mask, wanted = batch.mask, batch.wanted
    objects = mask.sum().clamp(min=1.0)
    # ``wanted`` holds the targets of the heads after the heat maps, in their order
    regression_loss = (torch.abs(out[:, REGRESSED] - wanted[:, :REGRESSED.stop - NUM_CLASSES])
                       * mask[:, None]).sum() / objects
    faces_along = (wanted[:, DIRECTION.start - NUM_CLASSES] > 0).float()
    direction_loss = (nn.functional.binary_cross_entropy_with_logits(out[:, DIRECTION.start], faces_along,
                                                                     reduction="none") * mask).sum() / objects
    logits, occupied = nn.functional.pixel_shuffle(occupancy, STRIDE)[:, 0], batch.occupied
    p = torch.sigmoid(logits)
    soft_iou = (p * occupied).sum() / (p + occupied - p * occupied).sum().clamp(min=1e-6)
    occupancy_loss = nn.functional.binary_cross_entropy_with_logits(logits, occupied) + (1.0 - soft_iou)
    parts = (heat_loss, regression_loss, direction_loss, occupancy_loss)
    return (sum(parts), *parts)

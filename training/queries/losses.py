"""The query modules' losses: decoded attributes against their targets, each term weighted."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from models.learned.queries import CLASS, HEADING, LANE_CLASS, LANE_POINTS, OFFSET, RANGE, SCORE, SIZE, VELOCITY

LATENT_WEIGHT = 10.0              # a rotated query against the encoding of the rotated attributes
AGENT_LOSS_WEIGHTS = {"size": 10.0, "heading": 10.0, "velocity": 10.0, "score": 1.0, "class": 1.0,
                      "offset": 10.0, "range": 1.0}
# fused boxes err by ~0.25 m in the centre but only ~2 % in size and ~1.5 deg in heading: without
# these weights the centre term drowns the others. The fused query's range is no sensor's: free.
FUSION_LOSS_WEIGHTS = {**AGENT_LOSS_WEIGHTS, "size": 100.0, "heading": 100.0, "velocity": 30.0, "range": 0.0}
LANE_POINT_WEIGHT = 1000.0        # normalised coordinates: 0.1 m is 0.004


def agent_loss(raw: torch.Tensor, target: torch.Tensor, velocity_known: torch.Tensor | None = None,
               weights_: dict[str, float] = AGENT_LOSS_WEIGHTS) -> torch.Tensor:
    """Decoder output against target attributes (the encoder's input layout)."""
    velocity = ((raw[:, VELOCITY] - target[:, VELOCITY]) ** 2).mean(1)
    if velocity_known is not None:
        velocity = velocity * velocity_known
    terms = {"size": F.mse_loss(raw[:, SIZE], target[:, SIZE]),
             "heading": F.mse_loss(raw[:, HEADING], target[:, HEADING]),
             "velocity": velocity.mean(),
             "score": F.binary_cross_entropy_with_logits(raw[:, SCORE], target[:, SCORE]),
             "class": F.cross_entropy(raw[:, CLASS], target[:, CLASS].argmax(1)),
             "offset": F.mse_loss(raw[:, OFFSET], target[:, OFFSET]),
             "range": F.mse_loss(raw[:, RANGE], target[:, RANGE])}
    return sum(weights_[k] * v for k, v in terms.items())


def lane_loss(raw: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (LANE_POINT_WEIGHT * F.mse_loss(raw[:, LANE_POINTS], target[:, LANE_POINTS])
            + F.cross_entropy(raw[:, LANE_CLASS], target[:, LANE_CLASS].argmax(1)))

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
               weights_: dict[str, float] = AGENT_LOSS_WEIGHTS, labelled: torch.Tensor | None = None) -> torch.Tensor:
    """Decoder output against target attributes (the encoder's input layout), per row; a row not
    ``labelled`` (a fused pair of no object) is held to its score alone."""
    def squared(part: slice) -> torch.Tensor:
        return ((raw[:, part] - target[:, part]) ** 2).mean(1)

    terms = {"size": squared(SIZE), "heading": squared(HEADING), "velocity": squared(VELOCITY),
             "class": F.cross_entropy(raw[:, CLASS], target[:, CLASS].argmax(1), reduction="none"),
             "offset": squared(OFFSET), "range": squared(RANGE)}
    if velocity_known is not None:
        terms["velocity"] = terms["velocity"] * velocity_known
    if labelled is not None:
        terms = {k: v * labelled for k, v in terms.items()}
    terms["score"] = F.binary_cross_entropy_with_logits(raw[:, SCORE], target[:, SCORE], reduction="none")
    return sum(weights_[k] * v.mean() for k, v in terms.items())


def lane_loss(raw: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (LANE_POINT_WEIGHT * F.mse_loss(raw[:, LANE_POINTS], target[:, LANE_POINTS])
            + F.cross_entropy(raw[:, LANE_CLASS], target[:, LANE_CLASS].argmax(1)))

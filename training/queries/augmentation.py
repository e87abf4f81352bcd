"""What the query modules train on besides the traces: random rotations, and agents, lanes and
queries augmented so that a net cannot learn the few training objects and the scenes' four
traffic directions instead of the task."""
from __future__ import annotations

import math

import torch

from models.learned.queries import FEATURE_OFFSET, HEADING, LANE_POINTS, OFFSET, OFFSET_SCALE, SIZE, VELOCITY
from models.mapping import POLYLINE_POINTS

from .schedule import BATCH

QUERY_NOISE = 0.05                # std of the noise the decoder learns to ignore (queries have unit variance)
ROTATION_INPUT_NOISE = 0.02       # compensated queries are near, not on, the encoder's manifold
FUSION_SIZE_STD = 0.15            # log-size augmentation of fusion pairs
ROLL_PITCH_STD = 0.02             # rad; the pose chain's rotation is mostly yaw
OFFSET_STD_M = 0.5


def random_rotations(n: int, gen: torch.Generator) -> torch.Tensor:
    """(n, 3, 3): yaw over the full circle, small roll and pitch."""
    yaw = (torch.rand(n, generator=gen) * 2 - 1) * math.pi
    pitch, roll = (torch.randn(2, n, generator=gen) * ROLL_PITCH_STD).unbind(0)
    cy, sy, cp, sp, cr, sr = yaw.cos(), yaw.sin(), pitch.cos(), pitch.sin(), roll.cos(), roll.sin()
    zero, one = torch.zeros(n), torch.ones(n)
    Rz = torch.stack([cy, -sy, zero, sy, cy, zero, zero, zero, one], 1).reshape(n, 3, 3)
    Ry = torch.stack([cp, zero, sp, zero, one, zero, -sp, zero, cp], 1).reshape(n, 3, 3)
    Rx = torch.stack([one, zero, zero, zero, cr, -sr, zero, sr, cr], 1).reshape(n, 3, 3)
    return Rz @ Ry @ Rx


def rotated_agents(a: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Agent attributes in the frame ``R`` turns into, as ``Detections.transformed`` and
    ``transform_boxes`` turn boxes. The range stays: it is the observing sensor's uncertainty."""
    out = a.clone()
    heading = torch.atan2(a[:, HEADING.start], a[:, HEADING.start + 1]) + torch.atan2(R[:, 1, 0], R[:, 0, 0])
    out[:, HEADING] = torch.stack([heading.sin(), heading.cos()], 1)
    out[:, VELOCITY] = torch.einsum("nij,nj->ni", R[:, :2, :2], a[:, VELOCITY])
    out[:, OFFSET] = torch.einsum("nij,nj->ni", R, a[:, OFFSET])
    return out


def augmented_agents(a: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Training detections turned by a random yaw (the scenes' traffic runs along four
    directions only), sizes jittered, and half of them given a random centre offset (what
    fused queries carry)."""
    out = rotated_agents(a, random_rotations(len(a), gen))
    out[:, SIZE] += 0.1 * torch.randn(len(a), 3, generator=gen)
    out[:, OFFSET] = random_offsets(len(a), gen)
    return out


def random_offsets(n: int, gen: torch.Generator) -> torch.Tensor:
    """(n, 3) centre offsets in the attributes' scale: half of the rows offset, half not."""
    with_offset = (torch.rand(n, 1, generator=gen) < 0.5).float()
    return with_offset * torch.randn(n, 3, generator=gen) * OFFSET_STD_M / OFFSET_SCALE


def augmented_pool(pool, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch of an ``AgentPool``: the encoder's input and the decoder's target. Boxes as
    ``augmented_agents``; a detector's features cannot be turned or resized, so its rows only get
    the random centre offset, on both sides."""
    rows = torch.randint(len(pool), (BATCH,), generator=gen)
    if not pool.of_features:
        a = augmented_agents(pool.attributes[rows], gen)
        return a, a
    inputs, targets = pool.inputs[rows].clone(), pool.attributes[rows].clone()
    offsets = random_offsets(BATCH, gen)
    inputs[:, FEATURE_OFFSET], targets[:, OFFSET] = offsets, offsets
    return inputs, targets


def rotated_lanes(a: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Lane attributes turned by the ground-plane part of ``R`` (as ``transform_map`` moves points)."""
    out = a.clone()
    points = a[:, LANE_POINTS].reshape(len(a), POLYLINE_POINTS, 2)
    out[:, LANE_POINTS] = torch.einsum("nij,npj->npi", R[:, :2, :2], points).reshape(len(a), -1)
    return out


def noisy_queries(q: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Queries with noise of a random strength per row, up to QUERY_NOISE: what the decoder learns to ignore."""
    return q + torch.rand(len(q), 1, generator=gen) * QUERY_NOISE * torch.randn(q.shape, generator=gen)

"""The training stages, each on the frozen modules of the ones before it (the package says what each learns)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from models.learned.queries import SIZE

from .augmentation import (FUSION_SIZE_STD, ROTATION_INPUT_NOISE, augmented_pool, noisy_queries, random_rotations,
                           rotated_agents, rotated_lanes)
from .losses import FUSION_LOSS_WEIGHTS, LATENT_WEIGHT, agent_loss, lane_loss
from .samples import AgentPool, FlowSamples, FusionSamples
from .schedule import BATCH, Schedule, batch_of, fit, frozen


def train_agent_codec(m: dict[str, nn.Module], pool: AgentPool, gen: torch.Generator, schedule: Schedule,
                      curves: dict) -> None:
    encoder, decoder = m["agent_encoder"], m["agent_decoder"]

    def step() -> torch.Tensor:
        inputs, target = augmented_pool(pool, gen)
        return agent_loss(decoder(noisy_queries(encoder(inputs), gen)), target)

    fit("agent_codec", [encoder, decoder], step, schedule, curves)
    frozen(encoder, decoder)


def train_agent_rotation(m: dict[str, nn.Module], pool: AgentPool, gen: torch.Generator, schedule: Schedule,
                         curves: dict) -> None:
    """Towards the rotated attributes' decoding, and for boxes also towards their encoding (a
    detector's features of the turned object were never seen: there the decoding alone)."""
    encoder, decoder, rotation = m["agent_encoder"], m["agent_decoder"], m["agent_rotation"]

    def step() -> torch.Tensor:
        inputs, a = augmented_pool(pool, gen)
        R = random_rotations(len(a), gen)
        target = rotated_agents(a, R)
        with torch.no_grad():
            q = encoder(inputs)
        q = q + ROTATION_INPUT_NOISE * torch.randn(q.shape, generator=gen)
        rotated = rotation(q, R.reshape(-1, 9))
        loss = agent_loss(decoder(rotated), target)
        if not pool.of_features:
            with torch.no_grad():
                q_target = encoder(target)
            loss = LATENT_WEIGHT * F.mse_loss(rotated, q_target) + loss
        return loss

    fit("agent_rotation", [rotation], step, schedule, curves)
    frozen(rotation)


def train_query_flow(m: dict[str, nn.Module], samples: FlowSamples, gen: torch.Generator, schedule: Schedule,
                     curves: dict) -> None:
    flow = m["query_flow"]

    def step() -> torch.Tensor:
        i = torch.randint(len(samples.current), (BATCH,), generator=gen)
        q = samples.queries[samples.current[i]]
        predicted = q + samples.dt_s[i, None] * flow(q, samples.queries[samples.previous[i]])
        return F.mse_loss(predicted, samples.queries[samples.later[i]])

    fit("query_flow", [flow], step, schedule, curves)
    frozen(flow)


def train_agent_fusion(m: dict[str, nn.Module], samples: FusionSamples, of_features: bool, gen: torch.Generator,
                       schedule: Schedule, curves: dict) -> None:
    """Each pair turned by a random yaw, both sides and the target alike: the training objects are
    few (a few hundred), and a net that could tell them apart would learn the scenes' lane
    directions instead of how to fuse. Queries of boxes are also scaled by a random size factor,
    and changed by what their encoder changes for the changed attributes, which keeps whatever the
    synchronisation left in them beside them; a detector's queries, whose features cannot be
    turned, are turned by the rotation-aware transform just trained."""
    fusion, encoder, decoder, rotation = m["agent_fusion"], m["agent_encoder"], m["agent_decoder"], m["agent_rotation"]

    def step() -> torch.Tensor:
        i = torch.randint(len(samples.vehicle), (BATCH,), generator=gen)
        R = random_rotations(BATCH, gen)
        log_scale = torch.zeros(BATCH, 1) if of_features else FUSION_SIZE_STD * torch.randn(BATCH, 1, generator=gen)

        def augmented(a: torch.Tensor) -> torch.Tensor:
            out = rotated_agents(a, R)
            out[:, SIZE] += log_scale
            return out

        with torch.no_grad():
            pairs = ((samples.vehicle, samples.vehicle_attributes), (samples.infra, samples.infra_attributes))
            queries = [rotation(q[i], R.reshape(-1, 9)) if of_features
                       else q[i] + encoder(augmented(a[i])) - encoder(a[i]) for q, a in pairs]
        fused = fusion(*queries, torch.einsum("nij,nj->ni", R, samples.centre_diff[i]))
        return agent_loss(decoder(fused), augmented(samples.target[i]), samples.velocity_known[i], FUSION_LOSS_WEIGHTS,
                          samples.labelled[i])

    if len(samples.vehicle):
        fit("agent_fusion", [fusion], step, schedule, curves)
    frozen(fusion)


def train_lane_codec(m: dict[str, nn.Module], pool: torch.Tensor, gen: torch.Generator, schedule: Schedule,
                     curves: dict) -> None:
    encoder, decoder = m["lane_encoder"], m["lane_decoder"]

    def step() -> torch.Tensor:
        a = batch_of(pool, gen)
        return lane_loss(decoder(noisy_queries(encoder(a), gen)), a)

    fit("lane_codec", [encoder, decoder], step, schedule, curves)
    frozen(encoder, decoder)


def train_lane_rotation(m: dict[str, nn.Module], pool: torch.Tensor, gen: torch.Generator, schedule: Schedule,
                        curves: dict) -> None:
    encoder, decoder, rotation = m["lane_encoder"], m["lane_decoder"], m["lane_rotation"]

    def step() -> torch.Tensor:
        a = batch_of(pool, gen)
        R = random_rotations(len(a), gen)
        target = rotated_lanes(a, R)
        with torch.no_grad():
            q, q_target = encoder(a), encoder(target)
        rotated = rotation(q, R.reshape(-1, 9))
        return LATENT_WEIGHT * F.mse_loss(rotated, q_target) + lane_loss(decoder(rotated), target)

    fit("lane_rotation", [rotation], step, schedule, curves)
    frozen(rotation)

"""Training of the learned query modules (``models.learned.queries``) from scene traces.

Stages, each on the frozen modules of the ones before it:
    agent codec     encoder + decoder on both sides' detections, noise on the queries and random
                    centre offsets; boxes' headings and velocities also turned by a random yaw
                    and their sizes jittered (a detector's features cannot be: its queries are
                    of the features at the peaks with the tracked velocity)
    agent rotation  the decoding of rotate(encode(d), R) towards R d; for boxes also the query
                    towards encode(R d)
    query flow      self-supervised on the infrastructure's tracks:
                    Q(t) + dt flow(Q(t), Q(t - 0.1 s)) towards Q(t + dt), dt from 0.1 s to 1 s
    agent fusion    every pair of (vehicle, synchronised infrastructure) queries the gated match
                    makes, towards the label at t_v of the object it sees (the vehicle's own
                    label where it has one; score 1), with the true velocity from the static
                    infrastructure's labels, or towards score 0 where neither detection is of a
                    labelled object; each pair turned by a random yaw
    lane codec, lane rotation   the same for polylines of the training maps seen from random poses

The step count of each stage follows from the budget at a fixed rate, so a run is
deterministic; a deadline only guards a slower machine (the curves then say so). The highest
seed of every scene with more than one trace is held out for the evaluation figures.

    schedule      each stage's share of the budget, and its fit on the shared loop
    augmentation, losses, labels, samples    what the stages train on and against
    stages        the stages themselves
    evaluation    the held-out figures
"""
from __future__ import annotations

import time

import torch
from torch import nn

from models.learned.queries import WEIGHTS_GROUP
from models.learned.trainable import build_query_modules, query_modules
from training.samples import SceneTrace, TrainingDataError, held_out_split

from .evaluation import evaluate_agent_codec, evaluate_flow, evaluate_fusion, evaluate_lanes
from .labels import track_labels
from .samples import agent_pool, feature_dim, flow_samples, fusion_samples, lane_pool
from .schedule import EVALUATION_SHARE, Schedule
from .stages import (train_agent_codec, train_agent_fusion, train_agent_rotation, train_lane_codec, train_lane_rotation,
                     train_query_flow)

GROUP = WEIGHTS_GROUP


def train(traces: list[SceneTrace], budget_s: float, seed: int) -> tuple[dict[str, nn.Module], dict]:
    """The query modules trained on ``traces`` within about ``budget_s`` seconds, and a JSON-able
    record: loss curves per stage, sample counts, held-out figures."""
    started = time.monotonic()
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    schedule = Schedule(budget_s, started + (1.0 - EVALUATION_SHARE) * budget_s)
    training, held_out = held_out_split(traces)
    evaluation = held_out or training
    features = feature_dim(training)
    modules = build_query_modules(features)
    qm = query_modules(modules)
    curves: dict = {}
    record: dict = {"seed": seed, "budget_s": budget_s, "training_traces": [[t.name, t.seed] for t in training],
                    "held_out_traces": [[t.name, t.seed] for t in held_out], "curves": curves}
    labels = [track_labels(t) for t in training]
    pool = agent_pool(training, features is not None)
    if len(pool) == 0:
        raise TrainingDataError("no detection in the training traces to train the agent queries on (was the "
                                "perception's detector trained?)")
    record["agent_detections"] = len(pool)
    record["agent_queries_of"] = "boxes" if features is None else f"the detector's {features}-channel features"
    train_agent_codec(modules, pool, gen, schedule, curves)
    train_agent_rotation(modules, pool, gen, schedule, curves)
    flow = flow_samples(qm, training)
    record["flow_samples"] = len(flow.current)
    train_query_flow(modules, flow, gen, schedule, curves)
    fusion, record["fusion_pairs"] = fusion_samples(qm, training, labels)
    train_agent_fusion(modules, fusion, pool.of_features, gen, schedule, curves)
    lanes = lane_pool(training, seed)
    record["lane_polylines"] = len(lanes)
    if len(lanes):
        train_lane_codec(modules, lanes, gen, schedule, curves)
        train_lane_rotation(modules, lanes, gen, schedule, curves)
    record["training_s"] = round(time.monotonic() - started, 1)
    held_labels = [track_labels(t) for t in evaluation]
    record["evaluation"] = {"held_out": bool(held_out),
                            "agent_codec": evaluate_agent_codec(qm, evaluation, seed + 1),
                            "flow": evaluate_flow(qm, evaluation, held_labels),
                            "fusion": evaluate_fusion(qm, evaluation, held_labels)}
    held_lanes = lane_pool(evaluation, seed + 1)
    if len(held_lanes):
        record["evaluation"]["lanes"] = evaluate_lanes(qm, held_lanes, seed + 1)
    record["total_s"] = round(time.monotonic() - started, 1)
    return modules, record

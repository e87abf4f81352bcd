"""Training of the learned query modules (``models.learned.queries``) from scene traces.

Stages, each on the frozen modules of the ones before it:
    agent codec     encoder + decoder on both sides' detections, headings and velocities turned
                    by a random yaw, sizes jittered, random centre offsets, noise on the queries
    agent rotation  rotate(encode(d), R) towards encode(R d), and its decoding towards R d
    query flow      self-supervised on the infrastructure's tracks:
                    Q(t) + dt flow(Q(t), Q(t - 0.1 s)) towards Q(t + dt), dt from 0.1 s to 1 s
    agent fusion    matched (vehicle, synchronised infrastructure) queries of one labelled object
                    towards the vehicle's own label of it at t_v (its box; score 1), with the
                    true velocity from the static infrastructure's labels
    lane codec, lane rotation   the same for polylines of the training maps seen from random poses

The step count of each stage follows from the budget at a fixed rate, so a run is
deterministic; a deadline only guards a slower machine (the curves then say so). The highest
seed of every scene with more than one trace is held out for the evaluation figures.

    python -m training.queries --per-scene N --budget-s S --out DIR
"""
from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from models.detections import Detections
from models.fusion import fuse_agents, spatial_sync, temporal_sync
from protocol.messages import Fusion
from models.learned import weights
from models.learned.queries import (AGENT_IN, CLASS, HEADING, LANE_CLASS, LANE_IN, LANE_POINTS, LANE_SCALE, OFFSET,
                                    OFFSET_SCALE, QUERY_DIM, RANGE, SCORE, SIZE, VELOCITY,
                                    WEIGHTS_GROUP, QueryModules, agent_attributes, build_modules, fused_ref_points,
                                    lane_attributes, match_gated, previous_by_track)
from models.mapping import MAPPING_REACH_M, POLYLINE_POINTS, MapPerception
from scenarios.dataset import INFRASTRUCTURE, VEHICLE
from scenarios.geometry import (
    INFRA_GRID,
    VEHICLE_GRID,
    invert,
    transform_boxes,
    transform_points,
    wrap_angle,
    yaw_transform,
)
from training.samples import SceneTrace, scene_trace, training_scenes

GROUP = WEIGHTS_GROUP

# share of the budget per stage, and the steps per second each one runs at on one thread of
# the development machine (batch BATCH); sample building and evaluation take the rest
STAGE_SHARE = {"agent_codec": 0.12, "agent_rotation": 0.15, "query_flow": 0.12, "agent_fusion": 0.15,
               "lane_codec": 0.13, "lane_rotation": 0.18}
EVALUATION_SHARE = 0.06           # the deadline of the training stages leaves this much for the figures
STEPS_PER_S = {"agent_codec": 120.0, "agent_rotation": 70.0, "query_flow": 100.0, "agent_fusion": 75.0,
               "lane_codec": 140.0, "lane_rotation": 110.0}
BATCH = 256
LEARNING_RATE = 2e-3
CURVE_EVERY = 25                  # steps per point of a loss curve (their mean)
MIN_STAGE_STEPS = 50              # every stage trains at least this long, whatever the deadline

QUERY_NOISE = 0.05                # std of the noise the decoder learns to ignore (queries have unit variance)
ROTATION_INPUT_NOISE = 0.02       # compensated queries are near, not on, the encoder's manifold
LATENT_WEIGHT = 10.0
AGENT_LOSS_WEIGHTS = {"size": 10.0, "heading": 10.0, "velocity": 10.0, "score": 1.0, "class": 1.0,
                      "offset": 10.0, "range": 1.0}
# fused boxes err by ~0.25 m in the centre but only ~2 % in size and ~1.5 deg in heading: without
# these weights the centre term drowns the others. The fused query's range is no sensor's: free.
FUSION_LOSS_WEIGHTS = {**AGENT_LOSS_WEIGHTS, "size": 100.0, "heading": 100.0, "velocity": 30.0, "range": 0.0}
FUSION_SIZE_STD = 0.15            # log-size augmentation of fusion pairs
LANE_POINT_WEIGHT = 1000.0        # normalised coordinates: 0.1 m is 0.004
ROLL_PITCH_STD = 0.02             # rad; the pose chain's rotation is mostly yaw
OFFSET_STD_M = 0.5

FLOW_HORIZON_FRAMES = 10          # flow targets 1 to 10 infrastructure frames (0.1 s to ~1 s) later
LATENCY_FRAMES = (0, 1, 2, 3, 4, 5)   # infrastructure frames older than the pair's, for fusion samples
FUSION_FRAME_STRIDE = 2           # every second vehicle frame
EVAL_FLOW_FRAMES = 5              # 0.5 s
LANE_POSES_PER_TRACE = 40
LANE_POSE_SHIFT_M = 20.0


@dataclass(frozen=True)
class TrackLabels:
    """What the traces do not keep: the label track ids of each frame (aligned with
    ``SideTrace.truth_boxes``) and which infrastructure track each vehicle track is."""

    vehicle: list[list[str]]
    infra: list[list[str]]
    infra_of_vehicle: dict[str, str]


def track_labels(trace: SceneTrace) -> TrackLabels:
    dataset, sequence = trace.dataset, trace.sequence

    def ids(side: str, frames: int) -> list[list[str]]:
        return [[o.track_id for o in dataset.labels(f).objects if o.category is not None]
                for f in dataset.sequence_frames(side, sequence)[:frames]]

    link = {}
    for pair in dataset.sequence_pairs(sequence):
        for o in dataset.cooperative_labels(pair).objects:
            if o.veh_track_id not in (None, "-1") and o.inf_track_id not in (None, "-1"):
                link[o.veh_track_id] = o.inf_track_id
    return TrackLabels(ids(VEHICLE, len(trace.vehicle.t_us)), ids(INFRASTRUCTURE, len(trace.infra.t_us)), link)


def infra_label_velocity(trace: SceneTrace, labels: TrackLabels, j: int, track: str) -> np.ndarray | None:
    """True ground velocity (infrastructure frame, m/s) of a labelled track at infrastructure
    frame ``j``: a central difference of its labels (the sensor is static, so this is exact)."""
    def centre(k: int) -> np.ndarray | None:
        if 0 <= k < len(labels.infra) and track in labels.infra[k]:
            return trace.infra.truth_boxes[k][labels.infra[k].index(track), :2]
        return None
    before, after = (j - 1, centre(j - 1)), (j + 1, centre(j + 1))
    if before[1] is None:
        before = (j, centre(j))
    if after[1] is None:
        after = (j, centre(j))
    if before[1] is None or after[1] is None or before[0] == after[0]:
        return None
    return (after[1] - before[1]) / ((trace.infra.t_us[after[0]] - trace.infra.t_us[before[0]]) / 1e6)


# ---------------------------------------------------------------- augmentation and losses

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
    with_offset = (torch.rand(len(a), 1, generator=gen) < 0.5).float()
    out[:, OFFSET] = with_offset * torch.randn(len(a), 3, generator=gen) * OFFSET_STD_M / OFFSET_SCALE
    return out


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


def rotated_lanes(a: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Lane attributes turned by the ground-plane part of ``R`` (as ``transform_map`` moves points)."""
    out = a.clone()
    points = a[:, LANE_POINTS].reshape(len(a), POLYLINE_POINTS, 2)
    out[:, LANE_POINTS] = torch.einsum("nij,npj->npi", R[:, :2, :2], points).reshape(len(a), -1)
    return out


def lane_loss(raw: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (LANE_POINT_WEIGHT * F.mse_loss(raw[:, LANE_POINTS], target[:, LANE_POINTS])
            + F.cross_entropy(raw[:, LANE_CLASS], target[:, LANE_CLASS].argmax(1)))


# ---------------------------------------------------------------- the training loop

@dataclass
class Schedule:
    budget_s: float
    deadline: float               # time.perf_counter() past which every stage stops

    def steps(self, stage: str) -> int:
        return max(MIN_STAGE_STEPS, int(STAGE_SHARE[stage] * self.budget_s * STEPS_PER_S[stage]))


def fit(stage: str, modules: list[nn.Module], loss_of_step: Callable[[], torch.Tensor], schedule: Schedule,
        curves: dict) -> None:
    """Adam with a cosine decay over the stage's planned steps; the curve holds the mean loss
    of every ``CURVE_EVERY`` steps."""
    params = [p for m in modules for p in m.parameters()]
    planned = schedule.steps(stage)
    opt = torch.optim.Adam(params, lr=LEARNING_RATE)
    decay = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s / planned, 1.0))))
    losses, started = [], time.perf_counter()
    for module in modules:
        module.train()
    for step in range(planned):
        if step >= MIN_STAGE_STEPS and time.perf_counter() > schedule.deadline:
            break
        loss = loss_of_step()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        decay.step()
        losses.append(loss.item())
    for module in modules:
        module.eval()
    curve = [float(np.mean(losses[i:i + CURVE_EVERY])) for i in range(0, len(losses), CURVE_EVERY)]
    curves[stage] = {"loss": curve, "steps_per_point": CURVE_EVERY, "steps": len(losses), "planned_steps": planned,
                     "cut_by_deadline": len(losses) < planned, "seconds": round(time.perf_counter() - started, 1)}


def frozen(*modules: nn.Module) -> None:
    for module in modules:
        module.requires_grad_(False)


def batch_of(pool: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    return pool[torch.randint(len(pool), (BATCH,), generator=gen)]


# ---------------------------------------------------------------- agent codec and rotation

def agent_pool(traces: list[SceneTrace]) -> torch.Tensor:
    dets = Detections.concatenate([d for t in traces for side in (t.vehicle, t.infra) for d in side.detections])
    return torch.from_numpy(agent_attributes(dets))


def noisy_queries(q: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Queries with noise of a random strength per row, up to QUERY_NOISE: what the decoder learns to ignore."""
    return q + torch.rand(len(q), 1, generator=gen) * QUERY_NOISE * torch.randn(q.shape, generator=gen)


def train_agent_codec(m: dict[str, nn.Module], pool: torch.Tensor, gen: torch.Generator, schedule: Schedule,
                      curves: dict) -> None:
    encoder, decoder = m["agent_encoder"], m["agent_decoder"]

    def step() -> torch.Tensor:
        a = augmented_agents(batch_of(pool, gen), gen)
        return agent_loss(decoder(noisy_queries(encoder(a), gen)), a)

    fit("agent_codec", [encoder, decoder], step, schedule, curves)
    frozen(encoder, decoder)


def train_agent_rotation(m: dict[str, nn.Module], pool: torch.Tensor, gen: torch.Generator, schedule: Schedule,
                         curves: dict) -> None:
    encoder, decoder, rotation = m["agent_encoder"], m["agent_decoder"], m["agent_rotation"]

    def step() -> torch.Tensor:
        a = augmented_agents(batch_of(pool, gen), gen)
        R = random_rotations(len(a), gen)
        target = rotated_agents(a, R)
        with torch.no_grad():
            q, q_target = encoder(a), encoder(target)
        q = q + ROTATION_INPUT_NOISE * torch.randn(q.shape, generator=gen)
        rotated = rotation(q, R.reshape(-1, 9))
        return LATENT_WEIGHT * F.mse_loss(rotated, q_target) + agent_loss(decoder(rotated), target)

    fit("agent_rotation", [rotation], step, schedule, curves)
    frozen(rotation)


# ---------------------------------------------------------------- query flow

@dataclass(frozen=True)
class FlowSamples:
    """Rows into ``queries``: a query, its track's previous one, the same track later, dt (s)."""

    queries: torch.Tensor
    current: torch.Tensor
    previous: torch.Tensor
    later: torch.Tensor
    dt_s: torch.Tensor


def infra_queries(qm: QueryModules, trace: SceneTrace) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Every infrastructure frame's queries, reference points and previous-frame queries."""
    queries, refs, previous = [], [], []
    for j, dets in enumerate(trace.infra.detections):
        q, r = qm.encode_agents(dets)
        last = trace.infra.detections[j - 1] if j else Detections.empty()
        previous.append(previous_by_track(dets.track_ids, q, last.track_ids, queries[-1] if j else q[:0]))
        queries.append(q)
        refs.append(r)
    return queries, refs, previous


def flow_samples(qm: QueryModules, traces: list[SceneTrace]) -> FlowSamples:
    """Every infrastructure detection whose track is still there 1 to ``FLOW_HORIZON_FRAMES``
    frames later, once per later frame."""
    blocks, current, previous, later, dt = [], [], [], [], []
    base = 0
    for trace in traces:
        queries, _, prev = infra_queries(qm, trace)
        start = np.cumsum([0] + [len(q) for q in queries])
        n = int(start[-1])
        rows_of = [{int(t): r for r, t in enumerate(d.track_ids)} for d in trace.infra.detections]
        for j, rows in enumerate(rows_of):
            for track, r in rows.items():
                for k in range(j + 1, min(j + FLOW_HORIZON_FRAMES + 1, len(rows_of))):
                    if track in rows_of[k]:
                        current.append(base + start[j] + r)
                        previous.append(base + n + start[j] + r)   # the previous queries follow the trace's queries
                        later.append(base + start[k] + rows_of[k][track])
                        dt.append((trace.infra.t_us[k] - trace.infra.t_us[j]) / 1e6)
        blocks += queries + prev
        base += 2 * n
    return FlowSamples(torch.from_numpy(np.concatenate(blocks)), torch.tensor(current), torch.tensor(previous),
                       torch.tensor(later), torch.tensor(dt, dtype=torch.float32))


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


# ---------------------------------------------------------------- agent fusion

@dataclass(frozen=True)
class SyncedFrame:
    """The infrastructure's agents of frame ``j`` synchronised to vehicle frame ``k``, both ways."""

    k: int
    j: int
    dt_s: float
    T_inf_veh: np.ndarray
    queries: np.ndarray          # learned: flow, rotation-aware transform, T_inf_veh on the reference points
    ref_points: np.ndarray
    interim: Detections          # the interim rule: moved along the captured velocity, then transformed


def synced_frames(qm: QueryModules, trace: SceneTrace) -> list[SyncedFrame]:
    queries, refs, previous = infra_queries(qm, trace)
    frames = []
    for pair in trace.pairs[::FUSION_FRAME_STRIDE]:
        k, R = pair.vehicle_index, pair.T_inf_veh[:3, :3]
        for j in (pair.infra_index - lag for lag in LATENCY_FRAMES if pair.infra_index >= lag):
            dt = (trace.vehicle.t_us[k] - trace.infra.t_us[j]) / 1e6
            compensated = queries[j] + dt * qm.agent_flow(queries[j], previous[j])
            moved = qm.moved_ref_points(refs[j], compensated, dt)
            interim = spatial_sync(temporal_sync(trace.infra.detections[j], dt), pair.T_inf_veh)
            frames.append(SyncedFrame(k, j, dt, pair.T_inf_veh, qm.rotate_agents(compensated, R),
                                      transform_points(pair.T_inf_veh, moved).astype(np.float32), interim))
    return frames


def same_object(trace: SceneTrace, labels: TrackLabels, k: int, v: int, j: int, i: int) -> bool:
    """Vehicle detection ``v`` of frame ``k`` and infrastructure detection ``i`` of frame ``j`` see
    one labelled object."""
    tv, ti = trace.vehicle.truth_of[k][v], trace.infra.truth_of[j][i]
    return tv >= 0 and ti >= 0 and labels.infra_of_vehicle.get(labels.vehicle[k][tv]) == labels.infra[j][ti]


def truth_velocity(trace: SceneTrace, labels: TrackLabels, frame: SyncedFrame, j_now: int,
                   i: int) -> np.ndarray | None:
    """The true velocity at ``t_v`` (vehicle axes) of the object infrastructure detection ``i`` of
    ``frame.j`` is; ``j_now`` the infrastructure frame paired with the vehicle frame."""
    truth = trace.infra.truth_of[frame.j][i]
    if truth < 0:
        return None
    v = infra_label_velocity(trace, labels, j_now, labels.infra[frame.j][truth])
    return None if v is None else frame.T_inf_veh[:2, :2] @ v


@dataclass(frozen=True)
class FusionSamples:
    vehicle: torch.Tensor        # (K, 256)
    infra: torch.Tensor          # (K, 256) synchronised
    vehicle_attributes: torch.Tensor   # (K, AGENT_IN) what the vehicle query encodes
    infra_attributes: torch.Tensor     # (K, AGENT_IN) what the synchronised query decodes to
    centre_diff: torch.Tensor    # (K, 3) metres
    target: torch.Tensor         # (K, AGENT_IN): the label box about the fused reference point, score 1
    velocity_known: torch.Tensor  # (K,)


def attributes_of_decoded(raw: torch.Tensor) -> torch.Tensor:
    """Decoder output in the encoder's input layout: the score from its logit, the class one-hot."""
    a = raw.clone()
    a[:, SCORE] = torch.sigmoid(raw[:, SCORE])
    a[:, CLASS] = F.one_hot(raw[:, CLASS].argmax(1), CLASS.stop - CLASS.start).float()
    return a


def fusion_samples(qm: QueryModules, traces: list[SceneTrace], labels: list[TrackLabels]) -> tuple[FusionSamples, dict]:
    rows = {"vehicle": [], "infra": [], "diff": [], "target": [], "known": []}
    counts = {"matched_same_object": 0, "matched_other": 0}
    for trace, lab in zip(traces, labels):
        paired_infra = {p.vehicle_index: p.infra_index for p in trace.pairs}
        vehicle_queries = {}
        for frame in synced_frames(qm, trace):
            k = frame.k
            own = trace.vehicle.detections[k]
            if k not in vehicle_queries:
                vehicle_queries[k] = qm.encode_agents(own)
            qv, rv = vehicle_queries[k]
            dv = qm.decode_agents(qv, rv, own.track_ids)
            di = qm.decode_agents(frame.queries, frame.ref_points, trace.infra.detections[frame.j].track_ids)
            for v, i in zip(*match_gated(dv, di)):
                if not same_object(trace, lab, k, v, frame.j, i):
                    counts["matched_other"] += 1
                    continue
                counts["matched_same_object"] += 1
                label = trace.vehicle.truth_boxes[k][trace.vehicle.truth_of[k][v]]
                ref = fused_ref_points(dv.boxes[[v], :3], dv.scores[[v]], di.boxes[[i], :3], di.scores[[i]])[0]
                velocity = truth_velocity(trace, lab, frame, paired_infra[k], i)
                known = np.zeros((1, 2)) if velocity is None else velocity[None]
                target = agent_attributes(Detections(label[None], known, np.ones(1), own.classes[[v]],
                                                     own.track_ids[[v]]))[0]
                target[OFFSET] = (label[:3] - ref) / OFFSET_SCALE
                rows["vehicle"].append(qv[v])
                rows["infra"].append(frame.queries[i])
                rows["diff"].append(di.boxes[i, :3] - dv.boxes[v, :3])
                rows["target"].append(target)
                rows["known"].append(velocity is not None)

    def as_tensor(key: str, shape: tuple[int, ...]) -> torch.Tensor:
        return torch.from_numpy(np.asarray(rows[key], np.float32).reshape(shape))

    vehicle, infra = as_tensor("vehicle", (-1, QUERY_DIM)), as_tensor("infra", (-1, QUERY_DIM))
    decoder = qm.modules["agent_decoder"]
    with torch.no_grad():
        samples = FusionSamples(vehicle, infra, attributes_of_decoded(decoder(vehicle)),
                                attributes_of_decoded(decoder(infra)), as_tensor("diff", (-1, 3)),
                                as_tensor("target", (-1, AGENT_IN)), as_tensor("known", (-1,)))
    return samples, counts


def train_agent_fusion(m: dict[str, nn.Module], samples: FusionSamples, gen: torch.Generator, schedule: Schedule,
                       curves: dict) -> None:
    """Each pair turned by a random yaw and scaled by a random size factor, both sides and the
    target alike: the training objects are few (a few hundred), and a net that could tell them
    apart would learn their sizes and the scenes' lane directions instead of how to fuse. A query
    is changed by what its encoder changes for the changed attributes, which keeps whatever the
    synchronisation left in it beside them."""
    fusion, encoder, decoder = m["agent_fusion"], m["agent_encoder"], m["agent_decoder"]

    def step() -> torch.Tensor:
        i = torch.randint(len(samples.vehicle), (BATCH,), generator=gen)
        R = random_rotations(BATCH, gen)
        log_scale = FUSION_SIZE_STD * torch.randn(BATCH, 1, generator=gen)

        def augmented(a: torch.Tensor) -> torch.Tensor:
            out = rotated_agents(a, R)
            out[:, SIZE] += log_scale
            return out

        with torch.no_grad():
            queries = [q[i] + encoder(augmented(a[i])) - encoder(a[i]) for q, a in
                       ((samples.vehicle, samples.vehicle_attributes), (samples.infra, samples.infra_attributes))]
        fused = fusion(*queries, torch.einsum("nij,nj->ni", R, samples.centre_diff[i]))
        return agent_loss(decoder(fused), augmented(samples.target[i]), samples.velocity_known[i], FUSION_LOSS_WEIGHTS)

    if len(samples.vehicle):
        fit("agent_fusion", [fusion], step, schedule, curves)
    frozen(fusion)


# ---------------------------------------------------------------- lanes

def lane_pool(traces: list[SceneTrace], seed: int) -> torch.Tensor:
    """Lane attributes of the traces' maps seen by the vehicle's and the infrastructure's mapping
    heads from the traces' own poses turned by a random yaw and shifted (rotation and
    translation augmentation)."""
    rng = np.random.default_rng(seed)
    parts = []
    for n, trace in enumerate(traces):
        if trace.hd_map is None:
            continue
        heads = [MapPerception(trace.hd_map, VEHICLE_GRID, seed + n, reach_m=MAPPING_REACH_M),
                 MapPerception(trace.hd_map, VEHICLE_GRID, seed + n), MapPerception(trace.hd_map, INFRA_GRID, seed + n)]
        poses = np.concatenate([trace.vehicle.T_sensor_world, trace.infra.T_sensor_world])
        for _ in range(LANE_POSES_PER_TRACE):
            T = poses[rng.integers(len(poses))].copy()
            yaw = rng.uniform(-np.pi, np.pi)
            c, s = np.cos(yaw), np.sin(yaw)
            T[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ T[:3, :3]
            T[:2, 3] += rng.normal(0.0, LANE_POSE_SHIFT_M, 2)
            elements = heads[rng.integers(len(heads))].perceive(T)
            if len(elements):
                parts.append(lane_attributes(elements.polylines, elements.classes)[0])
    return torch.from_numpy(np.concatenate(parts)) if parts else torch.zeros(0, LANE_IN)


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


# ---------------------------------------------------------------- held-out evaluation

def _stats(errors: list | np.ndarray, digits: int = 3) -> dict:
    e = np.asarray(errors, np.float64)
    if len(e) == 0:
        return {"n": 0}
    return {"mean": round(float(e.mean()), digits), "p95": round(float(np.percentile(e, 95)), digits), "n": len(e)}


def heading_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs(wrap_angle(np.asarray(a) - np.asarray(b))))


def box_errors(pred: np.ndarray, truth: np.ndarray) -> dict[str, np.ndarray]:
    """Per box: centre distance (ground plane, m), size error (% of each of l, w, h, mean), heading (deg)."""
    return {"centre_m": np.linalg.norm(pred[:, :2] - truth[:, :2], axis=1),
            "size_pct": 100 * np.abs(pred[:, 3:6] / truth[:, 3:6] - 1).mean(axis=1),
            "heading_deg": heading_error_deg(pred[:, 6], truth[:, 6])}


def agent_errors(dets: Detections, row: int, label: np.ndarray, velocity: np.ndarray | None) -> dict[str, float]:
    errors = {k: float(v[0]) for k, v in box_errors(dets.boxes[[row]], label[None]).items()}
    if velocity is not None:
        errors["velocity_mps"] = float(np.linalg.norm(dets.velocities[row] - velocity))
    return errors


def error_summary(rows: list[dict[str, float]]) -> dict:
    keys = ("centre_m", "size_pct", "heading_deg", "velocity_mps")
    return {key: _stats([r[key] for r in rows if key in r]) for key in keys}


def evaluate_agent_codec(qm: QueryModules, traces: list[SceneTrace], seed: int) -> dict:
    dets = Detections.concatenate([d for t in traces for side in (t.vehicle, t.infra) for d in side.detections])
    q, ref = qm.encode_agents(dets)
    back = qm.decode_agents(q, ref, dets.track_ids)
    errors = box_errors(back.boxes, dets.boxes)
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-np.pi, np.pi, 16)
    rotated_heading, rotated_velocity, untransformed = [], [], []
    for theta in yaw:
        c, s = np.cos(theta), np.sin(theta)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        turned = qm.decode_agents(qm.rotate_agents(q, R), ref, dets.track_ids)
        rotated_heading.append(heading_error_deg(turned.boxes[:, 6], dets.boxes[:, 6] + theta))
        rotated_velocity.append(np.linalg.norm(turned.velocities - dets.velocities @ R[:2, :2].T, axis=1))
        untransformed.append(heading_error_deg(back.boxes[:, 6], dets.boxes[:, 6] + theta))
    return {"detections": len(dets),
            "heading_error_deg": _stats(errors["heading_deg"]),
            "size_error_pct": _stats(errors["size_pct"]),
            "velocity_error_mps": _stats(np.linalg.norm(back.velocities - dets.velocities, axis=1)),
            "centre_offset_m": _stats(np.linalg.norm(back.boxes[:, :3] - dets.boxes[:, :3], axis=1)),
            "score_error": _stats(np.abs(back.scores - dets.scores)),
            "class_accuracy": round(float(np.mean(back.classes == dets.classes)), 4) if len(dets) else None,
            "rotated": {"heading_error_deg": _stats(np.concatenate(rotated_heading)),
                        "velocity_error_mps": _stats(np.concatenate(rotated_velocity)),
                        "untransformed_heading_error_deg": _stats(np.concatenate(untransformed))}}


def evaluate_flow(qm: QueryModules, traces: list[SceneTrace], labels: list[TrackLabels]) -> dict:
    """Infrastructure agents at t_i moved to t_i + ~0.5 s, against the labels of that later frame."""
    ways = ("no_sync", "interim_velocity", "learned_flow", "learned_flow_midpoint_velocity")
    err = {w: {"centre_m": [], "heading_deg": [], "velocity_mps": []} for w in ways}
    latent = {"uncompensated": [], "compensated": []}
    for trace, lab in zip(traces, labels):
        queries, refs, previous = infra_queries(qm, trace)
        for j in range(len(queries) - EVAL_FLOW_FRAMES):
            later = j + EVAL_FLOW_FRAMES
            dets = trace.infra.detections[j]
            dt = (trace.infra.t_us[later] - trace.infra.t_us[j]) / 1e6
            flow = qm.agent_flow(queries[j], previous[j])
            compensated = queries[j] + dt * flow
            midpoint = queries[j] + 0.5 * dt * flow
            now = qm.decode_agents(queries[j], refs[j], dets.track_ids)
            ahead = qm.decode_agents(compensated, qm.moved_ref_points(refs[j], compensated, dt), dets.track_ids)
            ahead_mid = qm.decode_agents(compensated, qm.moved_ref_points(refs[j], midpoint, dt), dets.track_ids)
            boxes = {"no_sync": now.boxes, "interim_velocity": now.moved(dt).boxes,
                     "learned_flow": ahead.boxes, "learned_flow_midpoint_velocity": ahead_mid.boxes}
            velocity = {"no_sync": now.velocities, "interim_velocity": now.velocities,
                        "learned_flow": ahead.velocities, "learned_flow_midpoint_velocity": ahead.velocities}
            later_rows = {int(t): r for r, t in enumerate(trace.infra.detections[later].track_ids)}
            for r, truth in enumerate(trace.infra.truth_of[j]):
                if truth < 0 or lab.infra[j][truth] not in lab.infra[later]:
                    continue
                track = lab.infra[j][truth]
                target = trace.infra.truth_boxes[later][lab.infra[later].index(track)]
                v_true = infra_label_velocity(trace, lab, later, track)
                for w in ways:
                    err[w]["centre_m"].append(float(np.linalg.norm(boxes[w][r, :2] - target[:2])))
                    err[w]["heading_deg"].append(float(heading_error_deg(boxes[w][r, 6], target[6])))
                    if v_true is not None:
                        err[w]["velocity_mps"].append(float(np.linalg.norm(velocity[w][r] - v_true)))
                if int(dets.track_ids[r]) in later_rows:
                    q_later = queries[later][later_rows[int(dets.track_ids[r])]]
                    latent["uncompensated"].append(float(np.linalg.norm(queries[j][r] - q_later)))
                    latent["compensated"].append(float(np.linalg.norm(compensated[r] - q_later)))
    return {"horizon_frames": EVAL_FLOW_FRAMES,
            **{w: {k: _stats(v) for k, v in e.items()} for w, e in err.items()},
            "query_distance_to_later": {k: _stats(v) for k, v in latent.items()}}


def evaluate_fusion(qm: QueryModules, traces: list[SceneTrace], labels: list[TrackLabels]) -> dict:
    """Per vehicle detection of an object the infrastructure frame also detected: the box after
    fusion (learned, interim score-weighted mean) and the vehicle's own, against its label at t_v;
    per infrastructure detection of an object the vehicle did not detect: the synchronised box
    (learned, interim) against the infrastructure's label at t_v through ``T_inf_veh``.
    Velocities against the infrastructure's labels (central differences)."""
    fused = {"vehicle_only": [], "interim_mean": [], "learned": []}
    appended = {"interim": [], "learned": []}
    counts = {"pairs": 0, "learned_matched_same": 0, "learned_not_matched": 0, "learned_dropped": 0}
    for trace, lab in zip(traces, labels):
        paired_infra = {p.vehicle_index: p.infra_index for p in trace.pairs}
        for frame in synced_frames(qm, trace):
            k, j, j_now = frame.k, frame.j, paired_infra[frame.k]
            own, infra = trace.vehicle.detections[k], trace.infra.detections[j]
            qv, rv = qm.encode_agents(own)
            out = qm.fuse_agent_queries(qv, rv, own.track_ids, frame.queries, frame.ref_points, infra.track_ids)
            learned = out.detections
            row_of = {int(t): r for r, t in enumerate(learned.track_ids)}
            interim = fuse_agents(own, frame.interim, Fusion.UNIV2X)
            infra_learned = qm.decode_agents(frame.queries, frame.ref_points, infra.track_ids)
            matches = set(zip(*(r.tolist() for r in match_gated(qm.decode_agents(qv, rv, own.track_ids),
                                                                 infra_learned))))
            seen_by_vehicle = set()
            for v in range(len(own)):
                partner = [i for i in range(len(infra)) if same_object(trace, lab, k, v, j, i)]
                if not partner:
                    continue
                seen_by_vehicle.add(partner[0])
                counts["pairs"] += 1
                label = trace.vehicle.truth_boxes[k][trace.vehicle.truth_of[k][v]]
                velocity = truth_velocity(trace, lab, frame, j_now, partner[0])
                fused["vehicle_only"].append(agent_errors(own, v, label, velocity))
                fused["interim_mean"].append(agent_errors(interim, v, label, velocity))
                r = row_of.get(int(own.track_ids[v]))
                if r is None:
                    counts["learned_dropped"] += 1
                    continue
                counts["learned_matched_same" if (v, partner[0]) in matches else "learned_not_matched"] += 1
                fused["learned"].append(agent_errors(learned, r, label, velocity))
            for i, truth in enumerate(trace.infra.truth_of[j]):
                if truth < 0 or i in seen_by_vehicle or lab.infra[j][truth] not in lab.infra[j_now]:
                    continue
                now = trace.infra.truth_boxes[j_now][lab.infra[j_now].index(lab.infra[j][truth])]
                label = transform_boxes(frame.T_inf_veh, now)[0]
                velocity = truth_velocity(trace, lab, frame, j_now, i)
                appended["interim"].append(agent_errors(frame.interim, i, label, velocity))
                appended["learned"].append(agent_errors(infra_learned, i, label, velocity))
    return {"counts": counts, "fused_pairs": {k: error_summary(v) for k, v in fused.items()},
            "infra_only": {k: error_summary(v) for k, v in appended.items()}}


def evaluate_lanes(qm: QueryModules, pool: torch.Tensor, seed: int) -> dict:
    """Decoded polyline error per point (m) after the round trip, and after a random rotation."""
    a = pool.numpy()
    points = a[:, LANE_POINTS].reshape(-1, POLYLINE_POINTS, 2) * LANE_SCALE
    classes = a[:, LANE_CLASS].argmax(1)
    q, ref = qm.encode_lanes(points, classes)
    back = qm.decode_lanes(q, ref)
    rng = np.random.default_rng(seed)
    turned_errors = []
    for theta in rng.uniform(-np.pi, np.pi, 8):
        c, s = np.cos(theta), np.sin(theta)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        turned = qm.decode_lanes(qm.rotate_lanes(q, R), ref @ R[:2, :2].T)
        turned_errors.append(np.linalg.norm(turned.polylines - points @ R[:2, :2].T, axis=2).ravel())
    return {"polylines": len(points),
            "roundtrip_point_error_m": _stats(np.linalg.norm(back.polylines - points, axis=2).ravel()),
            "rotated_point_error_m": _stats(np.concatenate(turned_errors)),
            "class_accuracy": round(float(np.mean(back.classes == classes)), 4) if len(points) else None}


# ---------------------------------------------------------------- the entry points

def held_out_split(traces: list[SceneTrace]) -> tuple[list[SceneTrace], list[SceneTrace]]:
    """The highest seed of every scene with more than one trace is held out; with none held
    out the figures are on the training traces (the curves say so)."""
    held = set()
    for name in {t.name for t in traces}:
        seeds = sorted(t.seed for t in traces if t.name == name)
        if len(seeds) > 1:
            held.add((name, seeds[-1]))
    train = [t for t in traces if (t.name, t.seed) not in held]
    return train, [t for t in traces if (t.name, t.seed) in held]


def train(traces: list[SceneTrace], budget_s: float, seed: int) -> tuple[dict[str, nn.Module], dict]:
    """The query modules trained on ``traces`` within about ``budget_s`` seconds, and a JSON-able
    record: loss curves per stage, sample counts, held-out figures."""
    started = time.perf_counter()
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    schedule = Schedule(budget_s, started + (1.0 - EVALUATION_SHARE) * budget_s)
    training, held_out = held_out_split(traces)
    evaluation = held_out or training
    modules = build_modules()
    qm = QueryModules(modules)
    curves: dict = {}
    record: dict = {"seed": seed, "budget_s": budget_s, "training_traces": [[t.name, t.seed] for t in training],
                    "held_out_traces": [[t.name, t.seed] for t in held_out], "curves": curves}
    labels = [track_labels(t) for t in training]
    pool = agent_pool(training)
    record["agent_detections"] = len(pool)
    train_agent_codec(modules, pool, gen, schedule, curves)
    train_agent_rotation(modules, pool, gen, schedule, curves)
    flow = flow_samples(qm, training)
    record["flow_samples"] = len(flow.current)
    train_query_flow(modules, flow, gen, schedule, curves)
    fusion, record["fusion_pairs"] = fusion_samples(qm, training, labels)
    train_agent_fusion(modules, fusion, gen, schedule, curves)
    lanes = lane_pool(training, seed)
    record["lane_polylines"] = len(lanes)
    if len(lanes):
        train_lane_codec(modules, lanes, gen, schedule, curves)
        train_lane_rotation(modules, lanes, gen, schedule, curves)
    record["training_s"] = round(time.perf_counter() - started, 1)
    held_labels = [track_labels(t) for t in evaluation]
    record["evaluation"] = {"held_out": bool(held_out),
                            "agent_codec": evaluate_agent_codec(qm, evaluation, seed + 1),
                            "flow": evaluate_flow(qm, evaluation, held_labels),
                            "fusion": evaluate_fusion(qm, evaluation, held_labels)}
    held_lanes = lane_pool(evaluation, seed + 1)
    if len(held_lanes):
        record["evaluation"]["lanes"] = evaluate_lanes(qm, held_lanes, seed + 1)
    record["total_s"] = round(time.perf_counter() - started, 1)
    return modules, record


def inference_ms(qm: QueryModules, agents: int = 100, lanes: int = 36, runs: int = 200, seed: int = 0) -> dict:
    """Median wall time (ms) per frame of the modules' work with ``agents`` infrastructure and
    ``agents`` vehicle agents that all match (the fusion MLP's worst case): on the vehicle (encode
    its own, flow-compensate, move reference points, rotate, transform, fuse, decode; rotate and
    decode the lanes) and on the infrastructure (encode, pair with the previous frame, flow,
    encode the lanes)."""
    rng = np.random.default_rng(seed)
    sizes = rng.normal([4.5, 1.9, 1.6], [0.3, 0.1, 0.1], (agents, 3))
    boxes = np.column_stack([rng.uniform(-50, 50, (agents, 2)), np.full(agents, -1.0), sizes,
                             rng.uniform(-np.pi, np.pi, agents)])
    own = Detections(boxes, rng.normal(0, 5, (agents, 2)), rng.uniform(0.3, 1, agents), np.zeros(agents, np.int64),
                     np.arange(agents))
    T = yaw_transform(40.0, -20.0, 4.5, 2.3)
    seen = own.transformed(invert(T))   # the same objects in the infrastructure's frame
    seen = Detections(seen.boxes + rng.normal(0, 0.2, seen.boxes.shape) * [1, 1, 0, 0, 0, 0, 0], seen.velocities,
                      seen.scores, seen.classes, seen.track_ids + 500)
    lines = np.linspace(0, 30, POLYLINE_POINTS)[None, :, None] * rng.uniform(-1, 1, (lanes, 1, 2)) \
        + rng.uniform(-40, 40, (lanes, 1, 2))
    lane_classes = rng.integers(0, 2, lanes)
    q_prev, _ = qm.encode_agents(seen)
    lane_q, lane_ref = qm.encode_lanes(lines, lane_classes)

    def infrastructure() -> None:
        q, _ = qm.encode_agents(seen)
        qm.agent_flow(q, previous_by_track(seen.track_ids, q, seen.track_ids, q_prev))
        qm.encode_lanes(lines, lane_classes)

    q_inf, ref_inf = qm.encode_agents(seen)
    flow = qm.agent_flow(q_inf, q_prev)

    def vehicle() -> None:
        dt = 0.3
        compensated = q_inf + dt * flow
        refs = transform_points(T, qm.moved_ref_points(ref_inf, compensated, dt))
        synced = qm.rotate_agents(compensated, T[:3, :3])
        qv, rv = qm.encode_agents(own)
        fused = qm.fuse_agent_queries(qv, rv, own.track_ids, synced, refs, seen.track_ids)
        qm.decode_agents(fused.queries, fused.ref_points, fused.track_ids)
        qm.decode_lanes(qm.rotate_lanes(lane_q, T[:3, :3]), transform_points(T, lane_ref))

    def median_ms(work: Callable[[], None]) -> float:
        times = []
        for _ in range(runs):
            t0 = time.perf_counter()
            work()
            times.append((time.perf_counter() - t0) * 1e3)
        return round(float(np.median(times)), 3)

    return {"agents": agents, "lanes": lanes, "runs": runs, "vehicle_ms": median_ms(vehicle),
            "infrastructure_ms": median_ms(infrastructure)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="train the learned query modules on freshly built traces, or "
                                                 "time the shipped ones (--bench)")
    parser.add_argument("--per-scene", type=int, default=2, help="training seeds per built-in scene")
    parser.add_argument("--budget-s", type=float, default=120.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="folder for queries.pt and queries.json")
    parser.add_argument("--bench", action="store_true", help="time inference of the weights in --weights")
    parser.add_argument("--weights", type=Path, default=None, help="weights folder for --bench (default: shipped)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.bench:
        print(json.dumps(inference_ms(QueryModules.load(args.weights))))
        return
    if args.out is None:
        parser.error("--out is required for training")
    started = time.perf_counter()
    traces = [scene_trace(name, seed) for name, seed in training_scenes(args.per_scene)]
    built_s = time.perf_counter() - started
    modules, record = train(traces, args.budget_s, args.seed)
    record["trace_building_s"] = round(built_s, 1)
    meta = {"trained": {k: record[k] for k in ("seed", "budget_s", "training_traces", "held_out_traces")},
            "evaluation": record["evaluation"]}
    path = weights.save(GROUP, modules, meta, args.out)
    (args.out / f"{GROUP}.json").write_text(json.dumps(record, indent=1))
    print(json.dumps(record["evaluation"], indent=1))
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB), trained in {record['total_s']} s")


if __name__ == "__main__":
    main()

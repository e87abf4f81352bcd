"""What each stage trains on, built from the traces with the modules of the stages before it:
the agent and lane pools, the query flow's (query, later query) samples, and the fusion's
matched pairs of synchronised queries."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from models.detections import Detections
from models.fusion import spatial_sync, temporal_sync
from models.learned.nets import NUMPY
from models.learned.queries import (AGENT_IN, CLASS, LANE_IN, OFFSET, OFFSET_SCALE, QUERY_DIM, SCORE, QueryModules,
                                    agent_attributes, decode, feature_inputs, fused_ref_points, lane_attributes,
                                    match_gated, previous_by_track)
from models.mapping import MAPPING_REACH_M, MapPerception
from scenarios.geometry import INFRA_GRID, VEHICLE_GRID, transform_boxes, transform_points
from training.samples import SceneTrace

from .labels import TrackLabels, infra_label_velocity

FLOW_HORIZON_FRAMES = 10          # flow targets 1 to 10 infrastructure frames (0.1 s to ~1 s) later
LATENCY_FRAMES = (0, 1, 2, 3, 4, 5)   # infrastructure frames older than the pair's, for fusion samples
FUSION_FRAME_STRIDE = 2           # every second vehicle frame
LANE_POSES_PER_TRACE = 40
LANE_POSE_SHIFT_M = 20.0


@dataclass(frozen=True)
class AgentPool:
    """Both sides' detections as the agent codec trains on them: what the encoder reads and the
    attributes the decoder gives back. Of boxes both are the attributes (``inputs`` is
    ``attributes``); of a detector the inputs are its features at the peaks (``feature_inputs``)."""

    inputs: torch.Tensor
    attributes: torch.Tensor

    @property
    def of_features(self) -> bool:
        return self.inputs is not self.attributes

    def __len__(self) -> int:
        return len(self.attributes)


def feature_dim(traces: list[SceneTrace]) -> int | None:
    """The width of the features every detection of the traces carries; None where one has none
    (a backend of boxes): what the agent encoder is built to read."""
    widths = {None if d.features is None else d.features.shape[1]
              for t in traces for side in (t.vehicle, t.infra) for d in side.detections if len(d)}
    return widths.pop() if len(widths) == 1 else None


def agent_pool(traces: list[SceneTrace], features: bool) -> AgentPool:
    dets = Detections.concatenate([d for t in traces for side in (t.vehicle, t.infra) for d in side.detections])
    attributes = torch.from_numpy(agent_attributes(dets))
    return AgentPool(torch.from_numpy(feature_inputs(dets)) if features else attributes, attributes)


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


def track_velocity(trace: SceneTrace, labels: TrackLabels, frame: SyncedFrame, j_now: int,
                   track: str | None) -> np.ndarray | None:
    """The true velocity at ``t_v`` (vehicle axes) of infrastructure label track ``track``;
    ``j_now`` the infrastructure frame paired with the vehicle frame."""
    v = None if track is None else infra_label_velocity(trace, labels, j_now, track)
    return None if v is None else frame.T_inf_veh[:2, :2] @ v


def truth_velocity(trace: SceneTrace, labels: TrackLabels, frame: SyncedFrame, j_now: int,
                   i: int) -> np.ndarray | None:
    """The true velocity at ``t_v`` (vehicle axes) of the object infrastructure detection ``i`` of
    ``frame.j`` is."""
    truth = trace.infra.truth_of[frame.j][i]
    return None if truth < 0 else track_velocity(trace, labels, frame, j_now, labels.infra[frame.j][truth])


# what a matched (vehicle, infrastructure) pair of detections sees; truth_of is of the detection's class
PAIR_KINDS = ("same_object", "two_objects", "vehicle_true", "infra_true", "neither", "gone")


@dataclass(frozen=True)
class PairLabel:
    kind: str                   # one of PAIR_KINDS
    box: np.ndarray | None      # (7,) the object's label at t_v, vehicle frame; None: no object to learn
    infra_track: str | None     # its infrastructure label track, for the true velocity


def pair_label(trace: SceneTrace, labels: TrackLabels, frame: SyncedFrame, j_now: int, v: int, i: int) -> PairLabel:
    """The labelled object the fused row of matched pair (``v``, ``i``) should be: the vehicle's
    where its detection is of one (whatever the infrastructure's is: the fused row keeps the
    vehicle's track), else the infrastructure's (the vehicle's label of it, or its own label at
    ``j_now`` through ``T_inf_veh``). A pair of two detections of no labelled object of their class
    (``neither``: low peaks of a wrong class on a real object, mostly) should be no row at all.
    ``gone``: the infrastructure's object has left its labels by ``j_now`` and the vehicle has no
    label of it, so nothing says where it is."""
    k, j = frame.k, frame.j
    tv, ti = trace.vehicle.truth_of[k][v], trace.infra.truth_of[j][i]
    infra_track = labels.infra[j][ti] if ti >= 0 else None
    if tv >= 0:
        track = labels.infra_of_vehicle.get(labels.vehicle[k][tv])
        kind = "vehicle_true" if ti < 0 else "same_object" if track == infra_track else "two_objects"
        return PairLabel(kind, trace.vehicle.truth_boxes[k][tv], track)
    if ti < 0:
        return PairLabel("neither", None, None)
    vehicle_track = labels.vehicle_of_infra.get(infra_track)
    if vehicle_track in labels.vehicle[k]:
        return PairLabel("infra_true", trace.vehicle.truth_boxes[k][labels.vehicle[k].index(vehicle_track)],
                         infra_track)
    if infra_track in labels.infra[j_now]:
        now = trace.infra.truth_boxes[j_now][labels.infra[j_now].index(infra_track)]
        return PairLabel("infra_true", transform_boxes(frame.T_inf_veh, now[None])[0], infra_track)
    return PairLabel("gone", None, None)


@dataclass(frozen=True)
class FusionSamples:
    vehicle: torch.Tensor        # (K, 256)
    infra: torch.Tensor          # (K, 256) synchronised
    vehicle_attributes: torch.Tensor   # (K, AGENT_IN) what the vehicle query encodes
    infra_attributes: torch.Tensor     # (K, AGENT_IN) what the synchronised query decodes to
    centre_diff: torch.Tensor    # (K, 3) metres
    target: torch.Tensor         # (K, AGENT_IN): the label box about the fused reference point, score 1; or score 0
    labelled: torch.Tensor       # (K,) the pair sees a labelled object (else only its score 0 is learnt)
    velocity_known: torch.Tensor  # (K,)


def attributes_of_decoded(raw: torch.Tensor) -> torch.Tensor:
    """Decoder output in the encoder's input layout: the score from its logit, the class one-hot."""
    a = raw.clone()
    a[:, SCORE] = torch.sigmoid(raw[:, SCORE])
    a[:, CLASS] = F.one_hot(raw[:, CLASS].argmax(1), CLASS.stop - CLASS.start).float()
    return a


def fusion_samples(qm: QueryModules, traces: list[SceneTrace], labels: list[TrackLabels]) -> tuple[FusionSamples, dict]:
    """Every pair ``match_gated`` makes, as the vehicle fuses them: towards its object's label at
    ``t_v`` with score 1, or towards score 0 where it sees none (``pair_label``). Pairs of one
    object alone would teach that every match is a confident object, whatever its scores."""
    rows = {"vehicle": [], "infra": [], "diff": [], "target": [], "labelled": [], "known": []}
    counts = dict.fromkeys(PAIR_KINDS, 0)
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
                label = pair_label(trace, lab, frame, paired_infra[k], v, i)
                counts[label.kind] += 1
                if label.kind == "gone":
                    continue
                velocity = track_velocity(trace, lab, frame, paired_infra[k], label.infra_track)
                if label.box is None:
                    target = np.zeros(AGENT_IN, np.float32)
                    target[CLASS.start + own.classes[v]] = 1.0
                else:
                    ref = fused_ref_points(dv.boxes[[v], :3], dv.scores[[v]], di.boxes[[i], :3], di.scores[[i]])[0]
                    known = np.zeros((1, 2)) if velocity is None else velocity[None]
                    target = agent_attributes(Detections(label.box[None], known, np.ones(1), own.classes[[v]],
                                                         own.track_ids[[v]]))[0]
                    target[OFFSET] = (label.box[:3] - ref) / OFFSET_SCALE
                rows["vehicle"].append(qv[v])
                rows["infra"].append(frame.queries[i])
                rows["diff"].append(di.boxes[i, :3] - dv.boxes[v, :3])
                rows["target"].append(target)
                rows["labelled"].append(label.box is not None)
                rows["known"].append(label.box is not None and velocity is not None)

    def as_tensor(key: str, shape: tuple[int, ...]) -> torch.Tensor:
        return torch.from_numpy(np.asarray(rows[key], np.float32).reshape(shape))

    vehicle, infra = as_tensor("vehicle", (-1, QUERY_DIM)), as_tensor("infra", (-1, QUERY_DIM))

    def decoded(queries: torch.Tensor) -> torch.Tensor:
        return attributes_of_decoded(torch.from_numpy(decode(NUMPY, qm.params["agent_decoder"], queries.numpy())))

    samples = FusionSamples(vehicle, infra, decoded(vehicle), decoded(infra), as_tensor("diff", (-1, 3)),
                            as_tensor("target", (-1, AGENT_IN)), as_tensor("labelled", (-1,)),
                            as_tensor("known", (-1,)))
    return samples, counts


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

"""The learned UniV2X query modules behind numpy functions: agent and lane query codecs, the
rotation-aware query transform, QueryFlowNet and agent fusion. They run on numpy; torch
only trains them (``models.learned.trainable``).

An agent query (256-d) is made of what its perception saw, in its sensor's frame; the reference
point (x, y, z, the box centre) travels beside it. Of a learned detector (the ``lidar`` stack)
it is the detector's own BEV feature at the detection's peak with the tracker's velocity and the
peak's score and class (``feature_inputs``), as query-based detectors take object queries from
heat-map peaks. Of a backend that gives boxes alone (the ``emulated`` stack) it holds what
UniV2X keeps inside the feature: size, heading, velocity, score, class and a position
uncertainty (the range from the sensor, since the emulated perception's noise grows with it;
``agent_attributes``). Either way it decodes to the box (size, heading, velocity, score, class)
and a small centre offset from the reference point, which fused queries use. The agent encoder's
input width says which it reads. A lane query holds a 20-point polyline about its reference
point (the centroid, (x, y)) and its class. Orientation lives only inside the query, so a change
of frame needs the rotation-aware transform, an MLP on ``[query, R.flatten()]``; the reference
points go through the full transform elsewhere.

Every encoder ends in a LayerNorm without affine terms, so every query lies on the same
unit-variance shell: noise, flows and residual updates have one scale for all queries.
"""
from __future__ import annotations

import functools
import hashlib
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from models.detections import Detections
from models.fusion import INFRA_TRACK_OFFSET, MIN_FUSED_SCORE, SAME_OBJECT_M
from models.mapping import POLYLINE_POINTS, MapElements
from scenarios.classes import CLASSES

from . import weights
from .nets import NUMPY, Params, mlp

WEIGHTS_GROUP = "queries"
FLOW_BASIS_GROUP = "flow_basis"
FLOW_BASIS_DIM = 32              # the query flow lies close to a subspace this small (training.flow_basis)
QUERY_DIM = 256                  # as UniV2X
HIDDEN = 256
NUM_CLASSES = len(CLASSES)
LANE_CLASSES = 2                 # models.mapping.LANE, CROSSWALK

# scales that bring every attribute to about unit size inside the networks
VELOCITY_SCALE = 10.0            # m/s
RANGE_SCALE = 100.0              # m
OFFSET_SCALE = 1.0               # m
CENTRE_DIFF_SCALE = 5.0          # m, the infrastructure-minus-vehicle box centre in the fusion input
LANE_SCALE = 25.0                # m, polyline points about their centroid

# agent attributes: the encoder's input, the decoder's target and its output share this layout
# (the output holds the score as a logit and class logits where the input has a one-hot)
SIZE, HEADING, VELOCITY, SCORE, OFFSET, RANGE = (slice(0, 3), slice(3, 5), slice(5, 7), slice(7, 8),
                                                 slice(8, 11), slice(11, 12))
AGENT_ATTRIBUTES = 12
AGENT_IN = AGENT_OUT = AGENT_ATTRIBUTES + NUM_CLASSES
CLASS = slice(AGENT_ATTRIBUTES, AGENT_ATTRIBUTES + NUM_CLASSES)
# a detector's agent input: its feature at the peak, then the tracked velocity, the peak's score and
# class (which of the class heat maps it peaked in: peaks of two classes share a cell and its feature)
# and a centre offset (zero in the nodes; training offsets centres, so that the decoder reads offsets
# as fused queries hold them)
FEATURE_EXTRA = 2 + 1 + NUM_CLASSES + 3
FEATURE_OFFSET = slice(-3, None)
LANE_POINTS = slice(0, 2 * POLYLINE_POINTS)
LANE_CLASS = slice(2 * POLYLINE_POINTS, 2 * POLYLINE_POINTS + LANE_CLASSES)
LANE_IN = LANE_OUT = 2 * POLYLINE_POINTS + LANE_CLASSES

# matching gate: an ellipse about the vehicle's box, its half-axes half the pair's mean decoded
# length (along the vehicle box's heading) and width (across) plus this margin for sync error
GATE_MARGIN_M = 1.0


MODULES = ("agent_encoder", "agent_decoder", "agent_rotation", "query_flow", "agent_fusion",
           "lane_encoder", "lane_decoder", "lane_rotation")


# the forward passes (``nets``): ``p`` a module's parameters, the torch layout in ``trainable``
def encode(ops, p, attributes):
    """Attributes to a query. The linear path keeps attributes nearly linearly readable, which a
    pure MLP reaches only after a long training."""
    return ops.layer_norm(ops.linear(p.linear, attributes) + mlp(ops, p.net, attributes, 2, ops.gelu))


def decode(ops, p, queries):
    return ops.linear(p.linear, queries) + mlp(ops, p.net, queries, 2, ops.gelu)


def rotate(ops, p, queries, rotations):
    """UniV2X's rotation-aware query transform, in residual form: ``Q + MLP([Q, R.flatten()])``;
    ``rotations`` (N, 9) or (1, 9), row-major 3x3."""
    return queries + mlp(ops, p.net, ops.cat([queries, ops.rows(rotations, len(queries))]), 3, ops.gelu)


def query_flow(ops, p, queries, previous):
    """Query flow per second from a query and its track's query one frame earlier."""
    return mlp(ops, p.net, ops.cat([queries, previous]), 3, ops.gelu)


def fuse(ops, p, vehicle, infra, centre_diff):
    """A matched pair to one query, as a residual on the pair's mean (an untrained net averages).
    Beside the two queries it reads where the infrastructure's decoded box centre lies from the
    vehicle's: without it the decoder's offset could not correct the fused reference point."""
    return 0.5 * (vehicle + infra) + mlp(ops, p.net, ops.cat([vehicle, infra, centre_diff / CENTRE_DIFF_SCALE]), 3,
                                         ops.gelu)


def agent_input_width(p: dict[str, Params]) -> int:
    return int(np.shape(p["agent_encoder"].linear.weight)[1])


def _probes(p: dict[str, Params]) -> list[weights.Probe]:
    q, R, diff = np.zeros((1, QUERY_DIM), np.float32), np.eye(3, dtype=np.float32).reshape(1, 9), np.zeros((1, 3))
    agents, lanes = np.zeros((1, agent_input_width(p)), np.float32), np.zeros((1, LANE_IN), np.float32)
    return [("agent_encoder", lambda: encode(NUMPY, p["agent_encoder"], agents), QUERY_DIM),
            ("agent_decoder", lambda: decode(NUMPY, p["agent_decoder"], q), AGENT_OUT),
            ("agent_rotation", lambda: rotate(NUMPY, p["agent_rotation"], q, R), QUERY_DIM),
            ("query_flow", lambda: query_flow(NUMPY, p["query_flow"], q, q), QUERY_DIM),
            ("agent_fusion", lambda: fuse(NUMPY, p["agent_fusion"], q, q, diff), QUERY_DIM),
            ("lane_encoder", lambda: encode(NUMPY, p["lane_encoder"], lanes), QUERY_DIM),
            ("lane_decoder", lambda: decode(NUMPY, p["lane_decoder"], q), LANE_OUT),
            ("lane_rotation", lambda: rotate(NUMPY, p["lane_rotation"], q, R), QUERY_DIM)]


def _basis_probes(p: dict[str, Params]) -> list[weights.Probe]:
    return [("basis", lambda: FlowBasis.of(p["basis"]).flow(np.zeros((1, FLOW_BASIS_DIM), np.float32)), QUERY_DIM)]


@dataclass(frozen=True)
class FlowBasis:
    """The principal directions of the query flow: a flow is ``mean + coefficients @ components``."""

    mean: np.ndarray          # (256,) float32
    components: np.ndarray    # (FLOW_BASIS_DIM, 256) float32

    @classmethod
    def of(cls, p: Params) -> "FlowBasis":
        return cls(np.asarray(p.mean, np.float32), np.asarray(p.components, np.float32))

    def coefficients(self, flow: np.ndarray) -> np.ndarray:
        """``(N, FLOW_BASIS_DIM)`` float32: the flow in the basis (what travels under a budget)."""
        return ((_queries(flow) - self.mean) @ self.components.T).astype(np.float32)

    def flow(self, coefficients: np.ndarray) -> np.ndarray:
        """``(N, 256)`` float32: the flow the coefficients stand for."""
        return (np.asarray(coefficients, np.float32) @ self.components + self.mean).astype(np.float32)


def agent_attributes(dets: Detections) -> np.ndarray:
    """Encoder input ``(N, AGENT_IN)`` of detections (zero offset: the box centre is the reference point)."""
    n = len(dets)
    a = np.zeros((n, AGENT_IN), np.float32)
    a[:, SIZE] = np.log(np.maximum(dets.boxes[:, 3:6], 1e-3))
    a[:, HEADING] = np.column_stack([np.sin(dets.boxes[:, 6]), np.cos(dets.boxes[:, 6])])
    a[:, VELOCITY] = dets.velocities / VELOCITY_SCALE
    a[:, SCORE] = dets.scores[:, None]
    a[:, RANGE] = np.hypot(dets.boxes[:, 0], dets.boxes[:, 1])[:, None] / RANGE_SCALE
    a[np.arange(n), CLASS.start + dets.classes] = 1.0
    return a


def feature_inputs(dets: Detections) -> np.ndarray:
    """Encoder input ``(N, F + FEATURE_EXTRA)`` of a detector's detections: each one's feature
    (``Detections.features``), its tracked velocity, score and class, zero offset."""
    n = len(dets)
    classes = np.zeros((n, NUM_CLASSES))
    classes[np.arange(n), dets.classes] = 1.0
    return np.column_stack([dets.features, dets.velocities / VELOCITY_SCALE, dets.scores, classes,
                            np.zeros((n, 3))]).astype(np.float32)


def lane_attributes(polylines: np.ndarray, classes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Encoder input ``(M, LANE_IN)`` and reference points ``(M, 2)`` (the centroids)."""
    points = np.asarray(polylines, np.float64).reshape(-1, POLYLINE_POINTS, 2)
    refs = points.mean(axis=1)
    a = np.zeros((len(points), LANE_IN), np.float32)
    a[:, LANE_POINTS] = ((points - refs[:, None]) / LANE_SCALE).reshape(len(points), LANE_POINTS.stop)
    a[np.arange(len(points)), LANE_CLASS.start + np.asarray(classes, np.int64)] = 1.0
    return a, refs.astype(np.float32)


def match_gated(vehicle: Detections, infra: Detections) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian on centre distance (the reference points of unfused queries), same class, inside
    the size gate (see ``GATE_MARGIN_M``); returns the matched vehicle and infrastructure rows."""
    # imported here: scipy.optimize takes most of a second to import, and the infra-node never matches
    from scipy.optimize import linear_sum_assignment

    if len(vehicle) == 0 or len(infra) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    diff = infra.boxes[None, :, :2] - vehicle.boxes[:, None, :2]
    heading = vehicle.boxes[:, None, 6]
    along = diff[..., 0] * np.cos(heading) + diff[..., 1] * np.sin(heading)
    across = -diff[..., 0] * np.sin(heading) + diff[..., 1] * np.cos(heading)
    half_length = GATE_MARGIN_M + 0.25 * (vehicle.boxes[:, None, 3] + infra.boxes[None, :, 3])
    half_width = GATE_MARGIN_M + 0.25 * (vehicle.boxes[:, None, 4] + infra.boxes[None, :, 4])
    inside = (along / half_length) ** 2 + (across / half_width) ** 2 <= 1.0
    inside &= vehicle.classes[:, None] == infra.classes[None, :]
    cost = np.where(inside, np.linalg.norm(diff, axis=2), 1e6)
    rows, cols = linear_sum_assignment(cost)
    ok = cost[rows, cols] < 1e6
    return rows[ok], cols[ok]


def fused_ref_points(vehicle_ref: np.ndarray, vehicle_score: np.ndarray, infra_ref: np.ndarray,
                     infra_score: np.ndarray, spread_m: float | None = None) -> np.ndarray:
    """Score-weighted mean of a pair's reference points; the fused query's offset corrects it.
    With ``spread_m``, the infrastructure's weight also falls with how far apart the two lie on
    the ground, ``d``, by ``spread_m^2 / (spread_m^2 + d^2)`` (a Cauchy weight, robust fusion's
    usual one): a row of the unit's that a pose error or its age moved off its object pulls the
    vehicle's fresh detection less, the further off it is."""
    w = infra_score / np.maximum(vehicle_score + infra_score, 1e-6)
    if spread_m is not None:
        d2 = np.sum((np.asarray(infra_ref)[:, :2] - np.asarray(vehicle_ref)[:, :2]) ** 2, axis=1)
        w = w * spread_m ** 2 / (spread_m ** 2 + d2)
    w = np.asarray(w)[:, None]
    return ((1.0 - w) * vehicle_ref + w * infra_ref).astype(np.float32)


def previous_by_track(track_ids: np.ndarray, queries: np.ndarray, last_track_ids: np.ndarray,
                      last_queries: np.ndarray) -> np.ndarray:
    """Each query's track's query in the previous frame, or the query itself for a new track
    (QueryFlowNet's input pairing)."""
    previous = np.array(queries, np.float32, copy=True)
    row_of = {int(t): r for r, t in enumerate(np.asarray(last_track_ids).tolist())}
    for r, t in enumerate(np.asarray(track_ids).tolist()):
        if int(t) in row_of:
            previous[r] = last_queries[row_of[int(t)]]
    return previous


def _queries(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, np.float32).reshape(-1, QUERY_DIM)


def _rows(x: np.ndarray, width: int) -> np.ndarray:
    return np.ascontiguousarray(x, np.float32).reshape(-1, width)


def _rotation(R: np.ndarray) -> np.ndarray:
    return _rows(np.asarray(R, np.float64).reshape(3, 3), 9)


class FusedQueries(NamedTuple):
    queries: np.ndarray       # (K, 256) float32, vehicle frame
    ref_points: np.ndarray    # (K, 3) float32
    track_ids: np.ndarray     # (K,) int64
    from_infra: np.ndarray    # (K,) bool: appended infrastructure queries the vehicle had no match for
    infra_ids: np.ndarray     # (K,) int64: the infrastructure track in the row (-1 for the vehicle's alone)
    detections: Detections    # the rows decoded, under ``track_ids``


class QueryModules:
    """All learned query modules; every method takes and returns numpy arrays. ``params`` the
    modules' parameters by name (``MODULES``): read from a weights file, or numpy views of torch
    modules in training (``trainable.query_modules``)."""

    def __init__(self, params: dict[str, Params], meta: dict | None = None, flow_basis: FlowBasis | None = None,
                 path: Path | None = None):
        self.params = params
        self.meta = meta or {}
        self.flow_basis = flow_basis
        self.path = path or Path(f"{WEIGHTS_GROUP}.npz")   # what an error names
        width = agent_input_width(params)
        # None: the agent queries are made of boxes (AGENT_IN attributes); else of features this wide
        self.feature_dim = None if width == AGENT_IN else width - FEATURE_EXTRA

    @functools.cached_property
    def fingerprint(self) -> str:
        """Which modules these are, the SHA-256 of their file (16 hex digits): two nodes exchange
        queries only where theirs are the same (``protocol.spec.ReplaySpec.query_modules``)."""
        return hashlib.sha256(self.path.read_bytes()).hexdigest()[:16] if self.path.is_file() else "unsaved"

    @classmethod
    def load(cls, directory: Path | None = None, with_flow_basis: bool = True) -> "QueryModules":
        """The shipped (or ``directory``'s) weights; ``weights.WeightsError`` naming the file if
        it is missing, corrupt or does not fit."""
        params, meta = weights.read_params(WEIGHTS_GROUP, list(MODULES), _probes, directory)
        basis = None
        if with_flow_basis:
            basis = FlowBasis.of(weights.read_params(FLOW_BASIS_GROUP, ["basis"], _basis_probes, directory)[0]["basis"])
        return cls(params, meta, basis, weights.weights_path(WEIGHTS_GROUP, directory))

    def encode_agents(self, dets: Detections) -> tuple[np.ndarray, np.ndarray]:
        """Queries ``(N, 256)`` float32 and reference points ``(N, 3)`` float32 (the box centres);
        a ``WeightsError`` where the modules read features the detections lack (or not as wide)."""
        if self.feature_dim is None:
            inputs = _rows(agent_attributes(dets), AGENT_IN)
        elif dets.features is None or dets.features.shape[1] != self.feature_dim:
            got = "none" if dets.features is None else f"{dets.features.shape[1]} channels"
            raise weights.WeightsError(self.path, f"the agent encoder reads a detector's {self.feature_dim}-channel "
                                       f"features, and the detections have {got}: the weights of another "
                                       "perception stack")
        else:
            inputs = _rows(feature_inputs(dets), self.feature_dim + FEATURE_EXTRA)
        queries = encode(NUMPY, self.params["agent_encoder"], inputs)
        return queries, np.asarray(dets.boxes[:, :3], np.float32).reshape(-1, 3)

    def decode_agents(self, queries: np.ndarray, ref_points: np.ndarray, track_ids: np.ndarray) -> Detections:
        """Box centre = reference point + decoded offset."""
        raw = decode(NUMPY, self.params["agent_decoder"], _rows(queries, QUERY_DIM)).astype(np.float64)
        centres = np.asarray(ref_points, np.float64).reshape(-1, 3) + raw[:, OFFSET] * OFFSET_SCALE
        heading = np.arctan2(raw[:, HEADING.start], raw[:, HEADING.start + 1])
        boxes = np.column_stack([centres, np.exp(raw[:, SIZE]), heading]).reshape(-1, 7)
        return Detections(boxes, raw[:, VELOCITY] * VELOCITY_SCALE, 1.0 / (1.0 + np.exp(-raw[:, SCORE.start])),
                          raw[:, CLASS].argmax(axis=1).astype(np.int64), np.asarray(track_ids, np.int64).reshape(-1))

    def _decoded(self, queries: np.ndarray, ref_points: np.ndarray) -> Detections:
        return self.decode_agents(queries, ref_points, np.zeros(len(queries), np.int64))

    def rotate_agents(self, queries: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Queries of one frame rotated by ``R`` (the rotation of ``T_inf_veh``): their decoded
        heading, velocity and offset become those of the target frame."""
        return rotate(NUMPY, self.params["agent_rotation"], _rows(queries, QUERY_DIM), _rotation(R))

    def agent_flow(self, queries: np.ndarray, previous_queries: np.ndarray) -> np.ndarray:
        """Query flow per second: ``Q(t_v) = Q(t_i) + (t_v - t_i) * flow``. ``previous_queries``
        row by row the same track one frame (0.1 s) earlier, the query itself for a new track
        (``previous_by_track``)."""
        return query_flow(NUMPY, self.params["query_flow"], _rows(queries, QUERY_DIM),
                          _rows(previous_queries, QUERY_DIM))

    def moved_ref_points(self, ref_points: np.ndarray, queries: np.ndarray, dt_s: float) -> np.ndarray:
        """Reference points moved ``dt_s`` along the ground velocity decoded from ``queries``
        (pass the flow-compensated queries at ``t_v``: the tracker's velocity lags the truth by
        about the compensation interval, so the later velocity moves the points best)."""
        moved = np.array(ref_points, np.float32, copy=True).reshape(-1, 3)
        moved[:, :2] += dt_s * self._decoded(queries, moved).velocities
        return moved

    def fuse_agent_queries(self, vehicle_q: np.ndarray, vehicle_ref: np.ndarray, vehicle_ids: np.ndarray,
                           infra_q: np.ndarray, infra_ref: np.ndarray, infra_ids: np.ndarray,
                           matched: Callable[[], None] | None = None, learned: bool = True) -> FusedQueries:
        """Infrastructure queries already synchronised into the vehicle frame at ``t_v`` (flow,
        rotation, reference points through ``T_inf_veh``, ego removed) fused with the vehicle's.

        Matched pairs (``match_gated`` on both sides' decoded queries) become one query at the
        score-weighted mean reference point, keeping the vehicle's track id and at least its
        score; unmatched
        infrastructure queries are appended with ``INFRA_TRACK_OFFSET`` added to their ids; then
        every row whose decoded score is below ``MIN_FUSED_SCORE`` is dropped. ``matched`` is
        called once the pairs are known (the pipeline times matching and fusion apart by it).
        ``learned``, the fusion MLP fuses each pair's queries and scores it. Not (the nodes'
        default), a matched pair keeps the vehicle's query, decoded at the mean reference point
        with the infrastructure's weight falling with the pair's distance (``fused_ref_points``'
        ``spread_m``, ``SAME_OBJECT_M``), and the larger of the two scores."""
        vehicle_q, infra_q = _queries(vehicle_q), _queries(infra_q)
        vehicle_ref = np.asarray(vehicle_ref, np.float32).reshape(-1, 3)
        infra_ref = np.asarray(infra_ref, np.float32).reshape(-1, 3)
        dv, di = self._decoded(vehicle_q, vehicle_ref), self._decoded(infra_q, infra_ref)
        rows, cols = match_gated(dv, di)
        if matched is not None:
            matched()
        queries, refs, decoded = vehicle_q.copy(), vehicle_ref.copy(), dv
        if len(rows):
            if learned:
                queries[rows] = self.fuse_pairs(vehicle_q[rows], infra_q[cols],
                                                di.boxes[cols, :3] - dv.boxes[rows, :3])
            # the fusion MLP learnt its offsets from the plain score-weighted mean
            refs[rows] = fused_ref_points(dv.boxes[rows, :3], dv.scores[rows], di.boxes[cols, :3], di.scores[cols],
                                          None if learned else SAME_OBJECT_M)
            fused = self._decoded(queries[rows], refs[rows])
            # a match never makes the vehicle less sure of what it saw itself: the MLP learnt its
            # scores from the training's pairs, and a class they hold no true pair of (the unit's
            # labels have no traffic cones) it would drop, having seen only that class's false ones
            scores = np.maximum(fused.scores if learned else di.scores[cols], dv.scores[rows])
            decoded = dv.with_rows(rows, replace(fused, scores=scores))
        extra = np.setdiff1d(np.arange(len(infra_q)), cols)
        queries = np.concatenate([queries, infra_q[extra]])
        refs = np.concatenate([refs, infra_ref[extra]])
        ids = np.concatenate([np.asarray(vehicle_ids, np.int64).reshape(-1),
                              np.asarray(infra_ids, np.int64).reshape(-1)[extra] + INFRA_TRACK_OFFSET])
        decoded = Detections.concatenate([decoded, di.subset(extra)])
        decoded = Detections(decoded.boxes, decoded.velocities, decoded.scores, decoded.classes, ids)
        from_infra = np.arange(len(queries)) >= len(vehicle_q)
        partners = np.full(len(queries), -1, np.int64)
        infra_ids = np.asarray(infra_ids, np.int64).reshape(-1)
        partners[rows], partners[len(vehicle_q):] = infra_ids[cols], infra_ids[extra]
        keep = decoded.scores >= MIN_FUSED_SCORE
        return FusedQueries(queries[keep], refs[keep], ids[keep], from_infra[keep], partners[keep],
                            decoded.subset(keep))

    def fuse_pairs(self, vehicle_q: np.ndarray, infra_q: np.ndarray, centre_diff: np.ndarray) -> np.ndarray:
        """The fusion MLP on matched rows; ``centre_diff`` (K, 3) the infrastructure's decoded
        centre minus the vehicle's, metres."""
        return fuse(NUMPY, self.params["agent_fusion"], _rows(vehicle_q, QUERY_DIM), _rows(infra_q, QUERY_DIM),
                    _rows(centre_diff, 3))

    def encode_lanes(self, polylines: np.ndarray, classes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lane queries ``(M, 256)`` float32 and reference points ``(M, 2)`` float32 (centroids) of
        polylines ``(M, 20, 2)`` in the sensor frame, class 0 (lane) or 1 (crosswalk)."""
        attributes, refs = lane_attributes(polylines, classes)
        return encode(NUMPY, self.params["lane_encoder"], _rows(attributes, LANE_IN)), refs

    def decode_lanes(self, queries: np.ndarray, ref_points: np.ndarray) -> MapElements:
        raw = decode(NUMPY, self.params["lane_decoder"], _rows(queries, QUERY_DIM))
        points = raw[:, LANE_POINTS].reshape(-1, POLYLINE_POINTS, 2) * LANE_SCALE
        polylines = points + np.asarray(ref_points, np.float32).reshape(-1, 1, 2)
        return MapElements(polylines.astype(np.float32), raw[:, LANE_CLASS].argmax(axis=1).astype(np.uint8))

    def rotate_lanes(self, queries: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Lane queries rotated by ``R``: the decoded polyline about its reference point turns
        with the ground-plane part of ``R``, as ``models.fusion.transform_map`` moves points."""
        return rotate(NUMPY, self.params["lane_rotation"], _rows(queries, QUERY_DIM), _rotation(R))

"""The query modules' figures on held-out traces: the agent codec and its rotation, the query
flow, the fusion, and the lane codec."""
from __future__ import annotations

import numpy as np
import torch

from evaluation.detection import bev_iou
from models.detections import Detections
from models.fusion import fuse_agents
from models.learned.queries import LANE_CLASS, LANE_POINTS, LANE_SCALE, QueryModules, match_gated
from models.mapping import POLYLINE_POINTS
from scenarios.geometry import transform_boxes, wrap_angle
from training.samples import SceneTrace

from .labels import TrackLabels, infra_label_velocity, same_object
from .samples import PAIR_KINDS, infra_queries, pair_label, synced_frames, truth_velocity

EVAL_FLOW_FRAMES = 5              # 0.5 s
# the ages (infrastructure frames, 0.1 s each) the flow's errors are measured at: beyond the 0.5 s
# the fusion trains on, to the 3 s a unit's frame reaches at 2 s of link latency and more
AGE_FRAMES = (1, 2, 3, 5, 7, 10, 15, 20, 25, 30)
DETECTED_IOU = 0.5                # BEV IoU: what the car AP counts a detection at (evaluation.detection)
FLOW_WAYS = ("no_sync", "interim_velocity", "learned_flow", "learned_flow_midpoint_velocity")
CONFIDENT_SCORE = 0.5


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
    """Infrastructure agents at t_i moved to t_i + ~0.5 s, against the labels of that later frame;
    and ``by_age``: for each way of moving them, over ages of ``AGE_FRAMES`` frames, the share of
    rows that still count as a detection of their object (``detected``: BEV IoU at least the car
    AP's ``DETECTED_IOU`` with its label) and the centre error's p95. The vehicle's trust in a
    unit's frame of an age is computed from ``detected`` (``models.fusion_modes.trust``)."""
    latent = {"uncompensated": [], "compensated": []}
    prepared = [(trace, lab, *infra_queries(qm, trace)) for trace, lab in zip(traces, labels)]
    err = _flow_errors(qm, prepared, EVAL_FLOW_FRAMES, latent)
    by_age = {"age_s": [], "detected": {w: [] for w in FLOW_WAYS}, "centre_p95_m": {w: [] for w in FLOW_WAYS}}
    for frames in AGE_FRAMES:
        ages: list[float] = []
        errors = _flow_errors(qm, prepared, frames, ages=ages)
        if not ages:
            break
        by_age["age_s"].append(round(float(np.mean(ages)), 3))
        for w, e in errors.items():
            by_age["detected"][w].append(round(float(np.mean(np.asarray(e["bev_iou"]) >= DETECTED_IOU)), 4))
            by_age["centre_p95_m"][w].append(round(float(np.percentile(e["centre_m"], 95)), 3))
    return {"horizon_frames": EVAL_FLOW_FRAMES,
            **{w: {k: _stats(v) for k, v in e.items() if k != "bev_iou"} for w, e in err.items()},
            "query_distance_to_later": {k: _stats(v) for k, v in latent.items()},
            "by_age": by_age}


def _flow_errors(qm: QueryModules, prepared: list, frames: int, latent: dict | None = None,
                 ages: list | None = None) -> dict:
    """Per way of moving them (``FLOW_WAYS``), the errors of the infrastructure's agents moved
    ``frames`` frames ahead against that frame's labels; the distances of their queries to the
    later ones into ``latent``, and the ages moved over into ``ages``, where given."""
    err = {w: {"centre_m": [], "heading_deg": [], "velocity_mps": [], "bev_iou": []} for w in FLOW_WAYS}
    for trace, lab, queries, refs, previous in prepared:
        for j in range(len(queries) - frames):
            later = j + frames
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
            rows, targets = [], []   # of this frame, for the IoUs at once
            for r, truth in enumerate(trace.infra.truth_of[j]):
                if truth < 0 or lab.infra[j][truth] not in lab.infra[later]:
                    continue
                track = lab.infra[j][truth]
                target = trace.infra.truth_boxes[later][lab.infra[later].index(track)]
                v_true = infra_label_velocity(trace, lab, later, track)
                rows.append(r)
                targets.append(target)
                for w in FLOW_WAYS:
                    err[w]["centre_m"].append(float(np.linalg.norm(boxes[w][r, :2] - target[:2])))
                    err[w]["heading_deg"].append(float(heading_error_deg(boxes[w][r, 6], target[6])))
                    if v_true is not None:
                        err[w]["velocity_mps"].append(float(np.linalg.norm(velocity[w][r] - v_true)))
                if latent is not None and int(dets.track_ids[r]) in later_rows:
                    q_later = queries[later][later_rows[int(dets.track_ids[r])]]
                    latent["uncompensated"].append(float(np.linalg.norm(queries[j][r] - q_later)))
                    latent["compensated"].append(float(np.linalg.norm(compensated[r] - q_later)))
            if ages is not None and rows:
                ages.extend([dt] * len(rows))
                for w in FLOW_WAYS:
                    err[w]["bev_iou"].extend(np.diag(bev_iou(boxes[w][rows], np.array(targets))).tolist())
    return err


def evaluate_fusion(qm: QueryModules, traces: list[SceneTrace], labels: list[TrackLabels]) -> dict:
    """Per vehicle detection of an object the infrastructure frame also detected: the box after
    fusion (learned, interim score-weighted mean) and the vehicle's own, against its label at t_v;
    per infrastructure detection of an object the vehicle did not detect: the synchronised box
    (learned, interim) against the infrastructure's label at t_v through ``T_inf_veh``.
    Velocities against the infrastructure's labels (central differences). Per kind of matched
    pair (``pair_label``): the share the learned fusion scores ``CONFIDENT_SCORE`` or more, and
    the median fused score (0 where the row was dropped)."""
    fused = {"vehicle_only": [], "interim_mean": [], "learned": []}
    pair_scores = {kind: [] for kind in PAIR_KINDS}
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
            interim, _ = fuse_agents(own, frame.interim, merge_matched=True)
            infra_learned = qm.decode_agents(frame.queries, frame.ref_points, infra.track_ids)
            matches = set(zip(*(r.tolist() for r in match_gated(qm.decode_agents(qv, rv, own.track_ids),
                                                                 infra_learned))))
            for v, i in matches:
                r = row_of.get(int(own.track_ids[v]))
                score = 0.0 if r is None else float(learned.scores[r])
                pair_scores[pair_label(trace, lab, frame, j_now, v, i).kind].append(score)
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
    scored = {kind: {"pairs": len(v), "confident": round(float(np.mean(np.asarray(v) >= CONFIDENT_SCORE)), 4),
                     "score_p50": round(float(np.median(v)), 3)} if v else {"pairs": 0}
              for kind, v in pair_scores.items()}
    return {"counts": counts, "matched_pairs": scored, "fused_pairs": {k: error_summary(v) for k, v in fused.items()},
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

"""Interim fixed (not learned) encodings of detections and lanes as query vectors.

An agent query holds, in its sensor's frame, what UniV2X keeps inside the feature:
size, heading and velocity (plus score and class); the reference point (x, y, z)
travels beside it. The learned codec replaces these behind the same two functions.

    agent query: [log l, log w, log h, sin yaw, cos yaw, vx, vy, score, class one-hot(4), 0 ...]
    lane query:  [class one-hot(2), polyline length / 100, 0 ...] with the polyline beside it
"""
from __future__ import annotations

import numpy as np

from scenarios.classes import CLASSES

from .detections import Detections

QUERY_DIM = 256
_AGENT_FIELDS = 8 + len(CLASSES)


def encode_agents(dets: Detections, dim: int = QUERY_DIM) -> tuple[np.ndarray, np.ndarray]:
    """Queries ``(N, dim)`` float32 and reference points ``(N, 3)`` float32."""
    n = len(dets)
    q = np.zeros((n, dim), np.float32)
    q[:, 0:3] = np.log(np.maximum(dets.boxes[:, 3:6], 1e-3))
    q[:, 3], q[:, 4] = np.sin(dets.boxes[:, 6]), np.cos(dets.boxes[:, 6])
    q[:, 5:7] = dets.velocities
    q[:, 7] = dets.scores
    q[np.arange(n), 8 + dets.classes] = 1.0
    return q, dets.boxes[:, :3].astype(np.float32)


def decode_agents(queries: np.ndarray, ref_points: np.ndarray, track_ids: np.ndarray) -> Detections:
    q = np.asarray(queries, dtype=np.float64)
    if q.shape[1] < _AGENT_FIELDS:
        raise ValueError(f"agent queries of dimension {q.shape[1]} < {_AGENT_FIELDS}")
    boxes = np.column_stack([ref_points, np.exp(q[:, 0:3]), np.arctan2(q[:, 3], q[:, 4])])
    return Detections(boxes, q[:, 5:7].copy(), np.clip(q[:, 7], 0.0, 1.0),
                      np.argmax(q[:, 8:_AGENT_FIELDS], axis=1).astype(np.int64), np.asarray(track_ids, np.int64))


def encode_lanes(polylines: np.ndarray, classes: np.ndarray, dim: int = QUERY_DIM) -> np.ndarray:
    """Lane queries ``(M, dim)`` float32 for polylines ``(M, P, 2)`` of class 0 (lane) or 1 (crosswalk)."""
    m = len(polylines)
    q = np.zeros((m, dim), np.float32)
    q[np.arange(m), classes.astype(int)] = 1.0
    if m:
        q[:, 2] = np.linalg.norm(np.diff(polylines, axis=1), axis=2).sum(axis=1) / 100.0
    return q

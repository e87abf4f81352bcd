"""The flow basis (``python -m training --group flow_basis``): the principal components of
the infrastructure's query flow over the training traces, from the query modules just trained.

A track's flow is how its query changes per second: a few degrees of freedom of motion (speed,
turning, an object entering or leaving view), spread over 256 numbers. Under a byte budget it
travels as its FLOW_BASIS_DIM coefficients in this basis, an eighth of the bytes. The highest
seed of each scene is held out (``held_out_split``) for the figures: the flow's relative error once projected.
"""
from __future__ import annotations

import numpy as np
import torch

from models.learned import trainable
from models.learned.queries import FLOW_BASIS_DIM, FLOW_BASIS_GROUP, FlowBasis, QueryModules
from training.queries.samples import infra_queries
from training.samples import SceneTrace, held_out_split

GROUP = FLOW_BASIS_GROUP


def trace_flows(qm: QueryModules, trace: SceneTrace) -> np.ndarray:
    """Every infrastructure detection's query flow over the trace, (N, 256)."""
    queries, _, previous = infra_queries(qm, trace)
    return np.concatenate([qm.agent_flow(q, p) for q, p in zip(queries, previous) if len(q)])


def relative_error(basis: FlowBasis, flows: np.ndarray) -> np.ndarray:
    projected = basis.flow(basis.coefficients(flows))
    return np.linalg.norm(projected - flows, axis=1) / np.maximum(np.linalg.norm(flows, axis=1), 1e-9)


def train(traces: list[SceneTrace], budget_s: float, seed: int) -> tuple[dict[str, torch.nn.Module], dict]:
    qm = QueryModules.load(with_flow_basis=False)
    fitting, held = held_out_split(traces)
    fitted = np.concatenate([trace_flows(qm, t) for t in fitting]).astype(np.float64)
    mean = fitted.mean(axis=0)
    _, singular, components = np.linalg.svd(fitted - mean, full_matrices=False)
    buffers = trainable.FlowBasis()
    buffers.mean.copy_(torch.from_numpy(mean.astype(np.float32)))
    buffers.components.copy_(torch.from_numpy(components[:FLOW_BASIS_DIM].astype(np.float32)))
    basis = FlowBasis.of(trainable.params_of(buffers))
    energy = singular ** 2
    report = {"flows": len(fitted), "dim": FLOW_BASIS_DIM,
              "variance_kept": float(energy[:FLOW_BASIS_DIM].sum() / energy.sum())}
    if held:
        error = relative_error(basis, np.concatenate([trace_flows(qm, t) for t in held]))
        report["heldout"] = {"seeds": sorted({t.seed for t in held}), "flows": len(error),
                             "relative_error": {"median": float(np.median(error)),
                                                "p90": float(np.percentile(error, 90))}}
    return {"basis": buffers}, report

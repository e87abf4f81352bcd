"""The learned networks' forward passes on numpy (what the nodes run) against the same passes on
torch (what training runs), on the shipped weights: equal to float32's resolution."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.special
import torch

from models.learned import trainable, weights
from models.learned.nets import NUMPY, Params, erf
from models.learned.occupancy import CELL_FEATURES, HEADS, LearnedOccupancy, occupancy
from models.learned.planner import (AGENT_FEATURES, CORRIDOR_FEATURES, EGO_FEATURES, ELEMENT_FEATURES, MAX_AGENTS,
                                    MAX_ELEMENTS, LearnedPlanner, plan_along)
from models.learned.queries import AGENT_IN, LANE_IN, QUERY_DIM, QueryModules, decode, encode, fuse, query_flow, rotate
from scenarios.geometry import VEHICLE_GRID

RNG = np.random.default_rng(7)


def _close(numpy_out: np.ndarray, torch_out: torch.Tensor) -> None:
    assert numpy_out.dtype == np.float32
    np.testing.assert_allclose(numpy_out, torch_out.detach().numpy(), rtol=1e-4, atol=2e-5)


def _rows(n: int, width: int) -> np.ndarray:
    return RNG.normal(size=(n, width)).astype(np.float32)


def test_erf_is_scipy_s_to_two_parts_in_ten_million():
    x = np.linspace(-6.0, 6.0, 100_001)
    assert np.abs(erf(x) - scipy.special.erf(x)).max() < 2e-7
    assert erf(np.zeros(1))[0] == 0.0


def test_params_read_a_state_dict_as_a_tree():
    p = Params({"linear.weight": np.ones((2, 3)), "net.0.bias": np.zeros(4), "net.2.bias": np.ones(1)})
    assert p.linear.weight.shape == (2, 3) and p.net[2].bias[0] == 1.0
    with pytest.raises(AttributeError, match="'norm'"):
        p.norm


def test_query_networks_agree():
    modules = trainable.build_query_modules()
    trainable.load_into("queries", modules)
    params = QueryModules.load().params
    q, previous, R, diff = _rows(30, QUERY_DIM), _rows(30, QUERY_DIM), _rows(1, 9), _rows(30, 3)
    t = torch.from_numpy
    with torch.no_grad():
        for side, width in (("agent", AGENT_IN), ("lane", LANE_IN)):
            a = _rows(30, width)
            _close(encode(NUMPY, params[f"{side}_encoder"], a), modules[f"{side}_encoder"](t(a)))
            _close(decode(NUMPY, params[f"{side}_decoder"], q), modules[f"{side}_decoder"](t(q)))
            _close(rotate(NUMPY, params[f"{side}_rotation"], q, R), modules[f"{side}_rotation"](t(q), t(R)))
        _close(query_flow(NUMPY, params["query_flow"], q, previous), modules["query_flow"](t(q), t(previous)))
        _close(fuse(NUMPY, params["agent_fusion"], q, previous, diff),
               modules["agent_fusion"](t(q), t(previous), t(diff)))


def test_occupancy_heads_agree():
    heads = {side: trainable.OccupancyHead() for side in HEADS}
    trainable.load_into("occupancy", heads)
    shipped = LearnedOccupancy.load()
    x = _rows(400, CELL_FEATURES)
    with torch.no_grad():
        for side in HEADS:
            for numpy_out, torch_out in zip(occupancy(NUMPY, shipped.heads[side], x), heads[side](torch.from_numpy(x))):
                _close(numpy_out, torch_out)


def test_planner_networks_agree():
    net = trainable.PlannerNet()
    trainable.load_into("planner", {"net": net})
    shipped = LearnedPlanner.load(None, VEHICLE_GRID)
    inputs = {"ego": _rows(4, EGO_FEATURES), "corridor": _rows(4, CORRIDOR_FEATURES),
              "agents": _rows(4 * MAX_AGENTS, AGENT_FEATURES).reshape(4, MAX_AGENTS, -1),
              "elements": _rows(4 * MAX_ELEMENTS, ELEMENT_FEATURES).reshape(4, MAX_ELEMENTS, -1),
              "agent_mask": (RNG.uniform(size=(4, MAX_AGENTS)) < 0.5).astype(np.float32),
              "element_mask": (RNG.uniform(size=(4, MAX_ELEMENTS)) < 0.5).astype(np.float32),
              "speed": RNG.uniform(0.0, 12.0, 4).astype(np.float32)}
    with torch.no_grad():
        _close(plan_along(NUMPY, shipped.net, **inputs), net(**{k: torch.from_numpy(v) for k, v in inputs.items()}))


def test_weights_that_do_not_fit_the_networks_are_named_at_load(tmp_path):
    modules = trainable.build_query_modules()
    modules["query_flow"] = trainable.RotationAware()   # another network's shapes under the name
    weights.save("queries", modules, {}, tmp_path)
    with pytest.raises(weights.WeightsError, match="queries.npz.*query_flow"):
        QueryModules.load(tmp_path, with_flow_basis=False)

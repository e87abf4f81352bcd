"""The learned networks as torch modules, for training: the parameters of ``nets``' forward
passes under the names the weights files store, and those passes run on torch. Only training
(and what tests it) imports this module; the nodes run the same passes on numpy.
"""
from __future__ import annotations

import torch
from torch import nn

from ..planner import STEPS
from . import occupancy, planner, queries, weights
from .nets import Params


class TorchOps:
    """``nets.NumpyOps``' operations on torch tensors, with gradients."""

    @staticmethod
    def array(x) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.float32)

    @staticmethod
    def linear(p, x: torch.Tensor) -> torch.Tensor:
        return nn.functional.linear(x, p.weight, p.bias)

    @staticmethod
    def cat(xs: list[torch.Tensor]) -> torch.Tensor:
        return torch.cat(xs, dim=1)

    relu, tanh, sigmoid = staticmethod(torch.relu), staticmethod(torch.tanh), staticmethod(torch.sigmoid)
    gelu = staticmethod(nn.functional.gelu)

    @staticmethod
    def layer_norm(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
        return nn.functional.layer_norm(x, x.shape[-1:], eps=eps)

    @staticmethod
    def max_over(x: torch.Tensor, axis: int) -> torch.Tensor:
        return x.max(dim=axis).values

    @staticmethod
    def cummax(x: torch.Tensor, axis: int) -> torch.Tensor:
        return torch.cummax(x, dim=axis).values

    @staticmethod
    def rows(x: torch.Tensor, n: int) -> torch.Tensor:
        return x.expand(n, x.shape[1])

    @staticmethod
    def stop_gradient(x: torch.Tensor) -> torch.Tensor:
        return x.detach()


TORCH = TorchOps()


def _mlp(*sizes: int, activation: type[nn.Module]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for n_in, n_out in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(n_in, n_out), activation()]
    return nn.Sequential(*layers[:-1])


class QueryEncoder(nn.Module):
    def __init__(self, n_in: int):
        super().__init__()
        self.linear = nn.Linear(n_in, queries.QUERY_DIM)
        self.net = _mlp(n_in, queries.HIDDEN, queries.QUERY_DIM, activation=nn.GELU)

    def forward(self, attributes: torch.Tensor) -> torch.Tensor:
        return queries.encode(TORCH, self, attributes)


class QueryDecoder(nn.Module):
    def __init__(self, n_out: int):
        super().__init__()
        self.linear = nn.Linear(queries.QUERY_DIM, n_out)
        self.net = _mlp(queries.QUERY_DIM, queries.HIDDEN, n_out, activation=nn.GELU)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return queries.decode(TORCH, self, q)


class RotationAware(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = _mlp(queries.QUERY_DIM + 9, queries.HIDDEN, queries.HIDDEN, queries.QUERY_DIM, activation=nn.GELU)

    def forward(self, q: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
        return queries.rotate(TORCH, self, q, rotations)


class QueryFlowNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = _mlp(2 * queries.QUERY_DIM, queries.HIDDEN, queries.HIDDEN, queries.QUERY_DIM, activation=nn.GELU)

    def forward(self, q: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
        return queries.query_flow(TORCH, self, q, previous)


class AgentFusionNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = _mlp(2 * queries.QUERY_DIM + 3, queries.HIDDEN, queries.HIDDEN, queries.QUERY_DIM,
                        activation=nn.GELU)

    def forward(self, vehicle: torch.Tensor, infra: torch.Tensor, centre_diff: torch.Tensor) -> torch.Tensor:
        return queries.fuse(TORCH, self, vehicle, infra, centre_diff)


class FlowBasis(nn.Module):
    """Buffers only: the basis is fitted (``training.flow_basis``), not trained."""

    def __init__(self, dim: int = queries.FLOW_BASIS_DIM):
        super().__init__()
        self.register_buffer("mean", torch.zeros(queries.QUERY_DIM))
        self.register_buffer("components", torch.zeros(dim, queries.QUERY_DIM))


def build_query_modules(feature_dim: int | None = None) -> dict[str, nn.Module]:
    """Freshly initialised query modules under the names their weights are stored by; the agent
    encoder reads a detector's features ``feature_dim`` wide, or boxes where it is None."""
    agent_in = queries.AGENT_IN if feature_dim is None else feature_dim + queries.FEATURE_EXTRA
    modules = {"agent_encoder": QueryEncoder(agent_in), "agent_decoder": QueryDecoder(queries.AGENT_OUT),
               "agent_rotation": RotationAware(), "query_flow": QueryFlowNet(), "agent_fusion": AgentFusionNet(),
               "lane_encoder": QueryEncoder(queries.LANE_IN), "lane_decoder": QueryDecoder(queries.LANE_OUT),
               "lane_rotation": RotationAware()}
    assert tuple(modules) == queries.MODULES
    return modules


class OccupancyHead(nn.Module):
    """A side's occupancy nets: P0's, unless the stack's detector gives P0 (``makes_p0`` false), and
    the flow's."""

    def __init__(self, makes_p0: bool = True):
        super().__init__()
        width = occupancy.HIDDEN
        if makes_p0:
            self.p0_net = _mlp(occupancy.CELL_FEATURES, width, width, 1, activation=nn.ReLU)
        self.flow_net = _mlp(occupancy.CELL_FEATURES + 1, width, width, 1, activation=nn.ReLU)

    def p0_logit(self, x: torch.Tensor) -> torch.Tensor:
        return occupancy.p0_logit(TORCH, self, x)

    def flow(self, x: torch.Tensor, p0: torch.Tensor) -> torch.Tensor:
        return occupancy.flow(TORCH, self, x, p0)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return occupancy.occupancy(TORCH, self, x)


class PlannerNet(nn.Module):
    def __init__(self, hidden: int = 128):
        super().__init__()
        self.agents = _mlp(planner.AGENT_FEATURES, 64, 64, activation=nn.ReLU)
        self.elements = _mlp(planner.ELEMENT_FEATURES, 32, 32, activation=nn.ReLU)
        self.corridor = _mlp(planner.CORRIDOR_FEATURES, 64, activation=nn.ReLU)
        self.head = _mlp(planner.EGO_FEATURES + 64 + 32 + 64, hidden, hidden, STEPS, activation=nn.ReLU)

    def forward(self, **inputs: torch.Tensor) -> torch.Tensor:
        return planner.plan_along(TORCH, self, **inputs)


def params_of(module: nn.Module) -> Params:
    """The module's parameters as numpy arrays that share its tensors' memory, so a numpy forward
    pass sees every optimiser step (the optimisers update in place)."""
    return Params({key: value.detach().numpy() for key, value in module.state_dict().items()})


def query_modules(modules: dict[str, nn.Module]) -> queries.QueryModules:
    return queries.QueryModules({name: params_of(module) for name, module in modules.items()})


def torch_batch(inputs: list[planner.PlannerInputs]) -> dict[str, torch.Tensor]:
    return {name: torch.from_numpy(array) for name, array in planner.batch(inputs).items()}


def load_into(group: str, modules: dict[str, nn.Module], directory=None) -> dict:
    """Fill torch ``modules`` from the group's weights file (``weights.read``); returns its meta."""
    state, meta = weights.read(group, list(modules), directory)
    for name, module in modules.items():
        try:
            module.load_state_dict({key: torch.from_numpy(value) for key, value in state[name].items()})
        except (RuntimeError, TypeError, ValueError) as e:
            raise weights.WeightsError(weights.weights_path(group, directory),
                                       f"weights of {name!r} do not fit the module: {e}") from None
    return meta


"""The queries' training schedule: each stage's share of the budget and its planned steps, and
the fit of one stage on the loop every group shares (``training.loop.descend``)."""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from training.loop import descend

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


@dataclass
class Schedule:
    budget_s: float
    deadline: float               # time.monotonic() past which every stage stops (after MIN_STAGE_STEPS)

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
    started = time.monotonic()
    for module in modules:
        module.train()
    curve = descend(loss_of_step, opt, decay, planned, schedule.deadline, CURVE_EVERY, min_steps=MIN_STAGE_STEPS)
    for module in modules:
        module.eval()
    steps = decay.last_epoch  # the decay counts the steps taken
    curves[stage] = {"loss": curve, "steps_per_point": CURVE_EVERY, "steps": steps, "planned_steps": planned,
                     "cut_by_deadline": steps < planned, "seconds": round(time.monotonic() - started, 1)}


def frozen(*modules: nn.Module) -> None:
    for module in modules:
        module.requires_grad_(False)


def batch_of(pool: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    return pool[torch.randint(len(pool), (BATCH,), generator=gen)]

"""The gradient-descent loop the occupancy and planner trainers share."""
from __future__ import annotations

import time
from typing import Callable

import numpy as np
import torch


def descend(loss_of: Callable[[], torch.Tensor], optimiser: torch.optim.Optimizer, schedule, steps: int,
            deadline: float, curve_every: int) -> list[float]:
    """Up to ``steps`` optimiser (and schedule) steps on ``loss_of()``, stopping at ``deadline``
    (``time.monotonic``); the loss curve as the mean of every ``curve_every`` steps."""
    curve, running = [], []
    for _ in range(steps):
        if time.monotonic() > deadline:
            break
        loss = loss_of()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        running.append(float(loss.detach()))
        if len(running) == curve_every:
            curve.append(float(np.mean(running)))
            running = []
    if running:
        curve.append(float(np.mean(running)))
    return curve

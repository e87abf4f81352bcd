"""The gradient-descent loop every group's trainer shares."""
from __future__ import annotations

import time
from typing import Callable

import numpy as np
import torch


def descend(loss_of: Callable[[], torch.Tensor], optimiser: torch.optim.Optimizer, schedule, steps: int,
            deadline: float, curve_every: int, min_steps: int = 0) -> list[float]:
    """Up to ``steps`` optimiser (and schedule) steps on ``loss_of()``, stopping at ``deadline``
    (``time.monotonic``) once ``min_steps`` are done; the loss curve as the mean of every
    ``curve_every`` steps."""
    curve, running = [], []
    for step in range(steps):
        if step >= min_steps and time.monotonic() > deadline:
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

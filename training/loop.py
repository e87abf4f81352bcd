"""The gradient-descent loop every group's trainer shares."""
from __future__ import annotations

import sys
import time
from typing import Callable

import numpy as np
import torch


def descend(loss_of: Callable[[], torch.Tensor], optimiser: torch.optim.Optimizer, schedule, steps: int,
            deadline: float, curve_every: int, min_steps: int = 0) -> list[float]:
    """Up to ``steps`` optimiser (and schedule) steps on ``loss_of()``, stopping at ``deadline``
    (``time.monotonic``) once ``min_steps`` are done; the loss curve as the mean of every
    ``curve_every`` steps. A stage cut short by its deadline says so on stderr: the weights it
    leaves are trained less than planned, which nothing else would show but its shorter curve."""
    curve, running = [], []
    for step in range(steps):
        if step >= min_steps and time.monotonic() > deadline:
            print(f"training: a stage stopped at its deadline after {step} of {steps} steps; on a busy machine "
                  "give it more time (--budget-s)", file=sys.stderr, flush=True)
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

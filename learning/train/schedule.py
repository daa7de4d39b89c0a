"""The learning-rate schedule: linear warm-up, then a cosine decay to a floor.

A pure function of the step, so resuming needs only the step (LambdaLR's state holds it) and tests can
check the curve without an optimizer.
"""

from __future__ import annotations

import math

import torch
from torch.optim.lr_scheduler import LambdaLR

from polyumi.learning.errors import ConfigError


def warmup_cosine(step: int, *, warmup_steps: int, total_steps: int, min_ratio: float = 0.0) -> float:
    """The factor on the base learning rate at `step` (0-based: the factor for the update about to be made).

    Rises linearly from 1/(warmup+1) to 1 over `warmup_steps`, then follows half a cosine from 1 down to
    `min_ratio` at `total_steps`; stays at `min_ratio` after that (a run extended by resume does not restart).
    """
    if total_steps <= 0:
        raise ConfigError(f"total_steps: expected > 0, got {total_steps}")
    if step < warmup_steps:
        return (step + 1) / (warmup_steps + 1)
    span = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def make_scheduler(optimizer: torch.optim.Optimizer, *, warmup_steps: int, total_steps: int,
                   min_ratio: float = 0.0) -> LambdaLR:
    """A LambdaLR applying `warmup_cosine` to every parameter group (each keeps its own base LR)."""

    def factor(step: int) -> float:
        return warmup_cosine(step, warmup_steps=warmup_steps, total_steps=total_steps, min_ratio=min_ratio)

    return LambdaLR(optimizer, factor)

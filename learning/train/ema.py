"""An exponential moving average of the model's weights, used for validation, checkpoints' eval and predict.

Kept as a full copy of the module (not only a dict) so it can run forward passes directly; buffers are
copied, not averaged (GroupNorm/LayerNorm models have none that matter, BatchNorm statistics follow the
live model). The decay warms up as min(decay, (1 + n) / (10 + n)) over the n updates so far: with a
fixed 0.999 the average of a short run would still be mostly the random initialization.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import nn

from polyumi.learning.errors import ConfigError


class EMA:
    """Holds `module`'s averaged copy; call `update(model)` after every optimizer step."""

    def __init__(self, model: nn.Module, decay: float) -> None:
        if not 0.0 <= decay < 1.0:
            raise ConfigError(f"ema_decay: expected 0 <= decay < 1, got {decay}")
        self.decay = decay
        self.updates = 0
        self.module = copy.deepcopy(model).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)
        self._ema_params: list[torch.Tensor] = list(self.module.parameters())
        self._ema_buffers = list(self.module.buffers())

    def current_decay(self) -> float:
        """The decay the next update will use (warmed up: 0.1 on the first, then rising to `decay`)."""
        return min(self.decay, (1 + self.updates) / (10 + self.updates))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """ema = d * ema + (1 - d) * model for parameters (one fused call); buffers copied.

        `model` is the module the EMA was made from (same parameter order).
        """
        d = self.current_decay()
        self.updates += 1
        params = list(model.parameters())
        if len(params) != len(self._ema_params):
            raise ValueError(f"EMA of {len(self._ema_params)} parameters updated from {len(params)}")
        if params:
            torch._foreach_lerp_(self._ema_params, [p.detach() for p in params], 1.0 - d)
        for e, b in zip(self._ema_buffers, model.buffers(), strict=True):
            e.copy_(b)

    def state_dict(self) -> dict[str, Any]:
        return {"decay": self.decay, "updates": self.updates, "module": self.module.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.decay = float(state["decay"])
        self.updates = int(state["updates"])
        self.module.load_state_dict(state["module"])

"""The interface every policy model implements, so one training loop and one `load_policy` serve them all.

A policy maps an observation dict (the tensors `EpisodeDataset` yields, batched) to a normalized action chunk
(B, 16, 10). Training calls `loss(batch)`; deployment calls `sample(obs)`. `param_groups()` splits parameters
into the pretrained-style encoders and the rest, so the optimizer can give them separate learning rates.
Also here: the helpers every model's `loss`/`sample` share (input checks, masking, seeded noise, eval mode).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import torch
from torch import nn

from polyumi.learning.data.features import MODALITIES
from polyumi.learning.errors import ConfigError

logger = logging.getLogger(__name__)

__all__ = [
    "MODALITIES",
    "PolicyModel",
    "check_action",
    "check_groups",
    "check_obs",
    "count_parameters",
    "evaluating",
    "mask_inputs",
    "randn",
]
# MODALITIES (the observation keys a policy may read; `masked_modalities` names a subset) is defined once, in
# polyumi.learning.data.features, next to the features that produce them.


class PolicyModel(nn.Module):
    """Base class: an `nn.Module` with a training loss, a sampler and two parameter groups.

    Subclasses set `config` (their dataclass config; it must have `masked_modalities`).
    """

    config: Any

    def loss(self, batch: dict[str, torch.Tensor], *, generator: torch.Generator | None = None) -> torch.Tensor:
        """Scalar training loss for a batch as `EpisodeDataset` gives it (needs "action": (B, 16, 10)).

        `generator` (optional) draws the noise and times, for reproducible loss values in tests.
        """
        raise NotImplementedError

    def sample(
        self,
        obs: dict[str, torch.Tensor],
        *,
        steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Normalized action chunk (B, horizon, action_dim) for a batch of observations (no "action" key needed).

        `steps` overrides the config's number of integration / denoising steps; `generator` seeds the initial
        noise (same generator state -> same output). Implementations run in eval mode without gradients
        (`evaluating`), whatever mode the caller left the model in, and restore that mode afterwards.
        """
        raise NotImplementedError

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """{"encoder": CNN stems / encoders, "head": everything else}; together they hold every parameter once."""
        raise NotImplementedError

    @property
    def device(self) -> torch.device:
        """The device of the model's parameters (CPU for a model without any)."""
        for p in self.parameters():
            return p.device
        return torch.device("cpu")


@contextmanager
def evaluating(model: nn.Module) -> Iterator[None]:
    """Eval mode and no autograd for the block; every submodule's own mode is restored afterwards.

    Sampling must not depend on (or change) the caller's mode: in train mode BatchNorm would normalize with the
    batch's statistics and update its running ones, and dropout would perturb the action.
    """
    modes = [(m, m.training) for m in model.modules()]
    model.eval()
    try:
        with torch.no_grad():
            yield
    finally:
        for m, mode in modes:
            m.training = mode


def mask_inputs(obs: Mapping[str, torch.Tensor], masked: Iterable[str]) -> dict[str, torch.Tensor]:
    """A shallow copy of `obs` with each masked modality replaced by zeros of the same shape, dtype and device.

    Done before any encoder runs, so nothing about a masked input can reach the action. uint8 images become uint8
    zeros, which the image encoders read as 0.0, exactly like float zeros.
    """
    out = dict(obs)
    for key in masked:
        if key in out:
            out[key] = torch.zeros_like(out[key])
    return out


def randn(
    shape: tuple[int, ...], *, generator: torch.Generator | None, device: torch.device, dtype: torch.dtype
) -> torch.Tensor:
    """Standard normal noise drawn on the generator's device (so a CPU generator also seeds CUDA sampling)."""
    if generator is None:
        return torch.randn(shape, device=device, dtype=dtype)
    return torch.randn(shape, generator=generator, device=generator.device, dtype=dtype).to(device)


def check_obs(obs: Mapping[str, torch.Tensor], expected: Mapping[str, tuple[int, ...]]) -> int:
    """Batch size of `obs` after checking each expected key's trailing shape; ConfigError says expected vs got."""
    batch: int | None = None
    for key, shape in expected.items():
        if key not in obs:
            raise ConfigError(f"obs: expected key {key!r} with shape (B, {', '.join(map(str, shape))}), missing")
        got = tuple(obs[key].shape)
        if got[1:] != shape or (batch is not None and got[0] != batch):
            want = f"({batch if batch is not None else 'B'}, {', '.join(map(str, shape))})"
            raise ConfigError(f"obs[{key!r}]: expected shape {want}, got {got}")
        batch = got[0]
    if batch is None:
        raise ConfigError("obs: expected at least one input")
    return batch


def check_action(batch: Mapping[str, torch.Tensor], horizon: int, action_dim: int) -> torch.Tensor:
    """The batch's "action" (B, horizon, action_dim), or a ConfigError saying what was expected."""
    if "action" not in batch:
        raise ConfigError("batch: expected key 'action' with shape (B, horizon, action_dim), missing")
    x0 = batch["action"]
    if tuple(x0.shape[1:]) != (horizon, action_dim):
        raise ConfigError(f"batch['action']: expected (B, {horizon}, {action_dim}), got {tuple(x0.shape)}")
    return x0


def count_parameters(model: nn.Module, *, trainable_only: bool = False) -> int:
    """Number of scalar parameters (all, or only those with requires_grad)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def check_groups(model: nn.Module, groups: Mapping[str, list[nn.Parameter]]) -> None:
    """Raise ValueError unless `groups` partition `model.parameters()` exactly (each parameter in one group)."""
    seen: dict[int, str] = {}
    for name, params in groups.items():
        for p in params:
            if id(p) in seen:
                raise ValueError(f"parameter in both groups {seen[id(p)]!r} and {name!r}")
            seen[id(p)] = name
    missing = [n for n, p in model.named_parameters() if id(p) not in seen]
    if missing:
        raise ValueError(f"parameters in no group: {missing[:5]}")

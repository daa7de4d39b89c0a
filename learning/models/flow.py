"""Conditional flow matching (Lipman et al. 2023) in the convention of pi0's reference code (openpi).

Path: x_tau = tau * eps + (1 - tau) * x0, eps ~ N(0, I), so tau = 0 is the data (the action chunk) and tau = 1 is
pure noise. The velocity target is the path's derivative, u = d x_tau / d tau = eps - x0, regressed with MSE.
Training times: "beta" (default) draws s ~ Beta(1.5, 1) (density 1.5 sqrt(s), more weight on the noisy end, where
the chunk's coarse shape is decided) and uses tau = 0.001 + 0.999 s, so tau never hits 0 exactly; "uniform" uses
s ~ U(0, 1) in the same affine map. Sampling integrates from tau = 1 (noise) to tau = 0 with `steps` Euler steps
of size dt = -1/steps: x <- x + dt * v(x, tau).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import torch

from polyumi.learning.errors import ConfigError

logger = logging.getLogger(__name__)

TAU_MIN = 0.001
VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def sample_time(
    n: int,
    distribution: str = "beta",
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """(n,) flow times in [0.001, 1]; "beta": Beta(1.5, 1) by its inverse CDF (s = u^(2/3)), "uniform": U(0, 1)."""
    u = torch.rand(n, generator=generator, device=device)
    if distribution == "beta":
        s = u.pow(2.0 / 3.0)  # CDF of Beta(1.5, 1) is s^1.5
    elif distribution == "uniform":
        s = u
    else:
        raise ConfigError(f"time_distribution: expected 'beta' or 'uniform', got {distribution!r}")
    return TAU_MIN + (1.0 - TAU_MIN) * s


def interpolate(x0: torch.Tensor, noise: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """x_tau = tau * noise + (1 - tau) * x0, with tau (B,) broadcast over the trailing dims of x0."""
    t = tau.view(-1, *([1] * (x0.dim() - 1))).to(x0.dtype)
    return t * noise + (1.0 - t) * x0


def target_velocity(x0: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """The conditional velocity d x_tau / d tau = noise - x0 (independent of tau on the straight path)."""
    return noise - x0


def euler_integrate(velocity: VelocityFn, x1: torch.Tensor, steps: int) -> torch.Tensor:
    """Integrate dx/dtau = velocity(x, tau) from tau = 1 (x1, noise) down to tau = 0 in `steps` Euler steps."""
    if steps <= 0:
        raise ConfigError(f"steps: expected a positive int, got {steps}")
    x = x1
    dt = -1.0 / steps
    b = x1.shape[0]
    for i in range(steps):
        tau = torch.full((b,), 1.0 - i / steps, device=x1.device, dtype=x1.dtype)
        x = x + dt * velocity(x, tau)
    return x

"""DDPM noise schedule with DDPM (ancestral) and DDIM (deterministic, eta = 0) steps; own code, no diffusers.

Conventions follow Ho et al. 2020 / Song et al. 2021 and diffusers' defaults that Diffusion Policy uses:
`squaredcos_cap_v2` betas (Nichol & Dhariwal 2021: alpha_bar(t) = cos^2(((t/T) + 0.008)/1.008 * pi/2), betas
capped at 0.999), forward process x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps for t in {0, ..., T-1}, DDIM with
abar_{-1} = 1 ("set_alpha_to_one"), optional clipping of the predicted x0 to [-1, 1] (the action space is
normalized to it). DDIM timesteps are spaced "trailing" (t_k = T - 1 - k * T / steps, so the first step is the
last training step, t = T - 1, whose marginal is the pure noise sampling starts from; Lin et al. 2024) or
"leading" (t_k = k * T // steps, diffusers' DDIMScheduler default, which starts at t = 90 of 100 for 10 steps
although sampling starts from pure noise). As in diffusers (`use_clipped_model_output=False`, the default that
Diffusion Policy's code uses), a DDIM step moves along the network's own epsilon even when x0 is clipped;
`use_clipped_model_output=True` recomputes epsilon from the clipped x0 instead.
"""

from __future__ import annotations

import logging
import math

import torch

from polyumi.learning.errors import ConfigError

logger = logging.getLogger(__name__)

SPACINGS = ("trailing", "leading")


def make_betas(steps: int, schedule: str = "squaredcos_cap_v2") -> torch.Tensor:
    """(steps,) float64 betas."""
    if steps <= 0:
        raise ConfigError(f"diffusion_steps: expected a positive int, got {steps}")
    if schedule == "squaredcos_cap_v2":

        def abar(t: float) -> float:
            return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = [min(1.0 - abar((i + 1) / steps) / abar(i / steps), 0.999) for i in range(steps)]
        return torch.tensor(betas, dtype=torch.float64)
    if schedule == "linear":
        return torch.linspace(1e-4, 0.02, steps, dtype=torch.float64)
    raise ConfigError(f"beta_schedule: expected 'squaredcos_cap_v2' or 'linear', got {schedule!r}")


class DDPMSchedule:
    """The schedule's tensors (float64, on the CPU; indexed then cast to the sample's device and dtype)."""

    def __init__(
        self,
        steps: int = 100,
        schedule: str = "squaredcos_cap_v2",
        *,
        clip_sample: bool = True,
        timestep_spacing: str = "trailing",
        use_clipped_model_output: bool = False,
    ) -> None:
        if timestep_spacing not in SPACINGS:
            raise ConfigError(f"timestep_spacing: expected one of {SPACINGS}, got {timestep_spacing!r}")
        self.steps = steps
        self.clip_sample = clip_sample
        self.timestep_spacing = timestep_spacing
        self.use_clipped_model_output = use_clipped_model_output
        self.betas = make_betas(steps, schedule)
        self.alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)

    def _abar(self, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        a = self.alphas_cumprod.to(like.device)[t.to(like.device)]
        return a.to(like.dtype).view(-1, *([1] * (like.dim() - 1)))

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Forward process q(x_t | x0) at integer timesteps t (B,)."""
        a = self._abar(t, x0)
        return a.sqrt() * x0 + (1.0 - a).sqrt() * noise

    def _x0_eps(
        self, x_t: torch.Tensor, model_out: torch.Tensor, t: torch.Tensor, prediction: str
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(x0, eps) implied by the network output, before any clipping."""
        a = self._abar(t, x_t)
        if prediction == "sample":
            return model_out, (x_t - a.sqrt() * model_out) / (1.0 - a).sqrt()
        if prediction == "epsilon":
            return (x_t - (1.0 - a).sqrt() * model_out) / a.sqrt(), model_out
        raise ConfigError(f"prediction: expected 'epsilon' or 'sample', got {prediction!r}")

    def predict_x0(self, x_t: torch.Tensor, model_out: torch.Tensor, t: torch.Tensor, prediction: str) -> torch.Tensor:
        """x0 implied by the network output ("epsilon": predicted noise, "sample": x0 itself), clipped if set."""
        x0, _ = self._x0_eps(x_t, model_out, t, prediction)
        return x0.clamp(-1.0, 1.0) if self.clip_sample else x0

    def ddim_timesteps(self, steps: int) -> list[int]:
        """Descending timesteps for `steps` DDIM steps.

        "trailing": round(T - k * T / steps) - 1 for k = 0 .. steps-1 (T = 100, 10 steps: 99, 89, ..., 9);
        "leading": k * (T // steps) descending (90, 80, ..., 0). Both as diffusers' DDIMScheduler computes them.
        """
        if not isinstance(steps, int) or isinstance(steps, bool) or not 0 < steps <= self.steps:
            raise ConfigError(f"inference steps: expected 1..{self.steps}, got {steps!r}")
        if self.timestep_spacing == "trailing":
            ratio = self.steps / steps
            return [round(self.steps - k * ratio) - 1 for k in range(steps)]
        ratio_int = self.steps // steps
        return [k * ratio_int for k in reversed(range(steps))]

    def ddim_step(
        self, x_t: torch.Tensor, model_out: torch.Tensor, t: int, t_prev: int, prediction: str = "epsilon"
    ) -> torch.Tensor:
        """One deterministic DDIM step (eta = 0) from timestep t to t_prev (t_prev < 0: to the clean sample)."""
        b = x_t.shape[0]
        tt = torch.full((b,), t, dtype=torch.long)
        x0, eps = self._x0_eps(x_t, model_out, tt, prediction)
        if self.clip_sample:
            x0 = x0.clamp(-1.0, 1.0)
            if self.use_clipped_model_output:
                a_t = self._abar(tt, x_t)
                eps = (x_t - a_t.sqrt() * x0) / (1.0 - a_t).sqrt()
        if t_prev < 0:
            return x0
        a_prev = self._abar(torch.full((b,), t_prev, dtype=torch.long), x_t)
        return a_prev.sqrt() * x0 + (1.0 - a_prev).sqrt() * eps

    def ddpm_step(
        self,
        x_t: torch.Tensor,
        model_out: torch.Tensor,
        t: int,
        prediction: str = "epsilon",
        *,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """One ancestral DDPM step t -> t-1: the posterior q(x_{t-1} | x_t, x0) mean plus its (beta-tilde) noise."""
        b = x_t.shape[0]
        tt = torch.full((b,), t, dtype=torch.long)
        x0 = self.predict_x0(x_t, model_out, tt, prediction)
        abar_t = float(self.alphas_cumprod[t])
        abar_prev = float(self.alphas_cumprod[t - 1]) if t > 0 else 1.0
        beta_t = float(self.betas[t])
        coef_x0 = math.sqrt(abar_prev) * beta_t / (1.0 - abar_t)
        coef_xt = math.sqrt(1.0 - beta_t) * (1.0 - abar_prev) / (1.0 - abar_t)
        mean = coef_x0 * x0 + coef_xt * x_t
        if t == 0:
            return mean
        var = beta_t * (1.0 - abar_prev) / (1.0 - abar_t)
        noise = torch.randn(x_t.shape, generator=generator, device=x_t.device, dtype=x_t.dtype)
        return mean + math.sqrt(max(var, 1e-20)) * noise

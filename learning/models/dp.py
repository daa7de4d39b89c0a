"""Diffusion Policy baseline (Chi et al. 2023): ResNet-18 per camera + state as global conditioning of a 1D
conditional U-Net with FiLM, DDPM training (epsilon prediction), DDIM inference. See docs/diffusion-policy.md.
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from polyumi.learning.errors import ConfigError
from polyumi.learning.models.base import (
    MODALITIES,
    PolicyModel,
    check_action,
    check_obs,
    evaluating,
    mask_inputs,
    randn,
)
from polyumi.learning.models.diffusion import SPACINGS, DDPMSchedule
from polyumi.learning.models.encoders import ResNet18, SpatialSoftmax
from polyumi.learning.models.layers import sinusoidal_embedding

logger = logging.getLogger(__name__)

CAMERAS = ("wrist", "tactile")


@dataclass
class DPConfig:
    """Diffusion Policy hyper-parameters; defaults follow Chi et al. 2023 (CNN-based) with the paper's cameras."""

    cameras: tuple[str, ...] = ("wrist",)
    resnet_width: int = 64
    resnet_norm: str = "group"
    pool: str = "spatial_softmax"
    keypoints: int = 32
    image_feature_dim: int = 64
    use_state: bool = True
    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 256
    diffusion_steps: int = 100
    inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    prediction: str = "epsilon"
    clip_sample: bool = True
    timestep_spacing: str = "trailing"
    use_clipped_model_output: bool = False
    image_size: int = 224
    history: int = 2
    action_horizon: int = 16
    action_dim: int = 10
    state_dim: int = 16
    masked_modalities: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        self.down_dims = tuple(int(d) for d in self.down_dims)
        self.masked_modalities = tuple(self.masked_modalities)
        if not self.cameras or any(c not in CAMERAS for c in self.cameras) or len(set(self.cameras)) != len(
            self.cameras
        ):
            raise ConfigError(f"model.cameras: expected distinct names from {CAMERAS}, got {self.cameras}")
        for name in ("resnet_width", "keypoints", "image_feature_dim", "kernel_size", "n_groups", "step_embed_dim",
                     "diffusion_steps", "inference_steps", "image_size", "history", "action_horizon", "action_dim",
                     "state_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ConfigError(f"model.{name}: expected a positive int, got {value!r}")
        if self.resnet_width % 8:
            raise ConfigError(f"model.resnet_width: expected a positive multiple of 8, got {self.resnet_width}")
        if self.resnet_norm not in ("group", "batch"):
            raise ConfigError(f"model.resnet_norm: expected 'group' or 'batch', got {self.resnet_norm!r}")
        if self.pool not in ("spatial_softmax", "avg"):
            raise ConfigError(f"model.pool: expected 'spatial_softmax' or 'avg', got {self.pool!r}")
        if not self.down_dims or any(d <= 0 or d % self.n_groups for d in self.down_dims):
            raise ConfigError(
                f"model.down_dims: expected positive multiples of n_groups ({self.n_groups}), got {self.down_dims}"
            )
        if self.kernel_size % 2 == 0:
            raise ConfigError(f"model.kernel_size: expected an odd int, got {self.kernel_size}")
        if self.step_embed_dim % 2:
            raise ConfigError(f"model.step_embed_dim: expected an even int, got {self.step_embed_dim}")
        factor = 2 ** (len(self.down_dims) - 1)
        if self.action_horizon % factor:
            raise ConfigError(
                f"model.action_horizon: expected a multiple of {factor} ({len(self.down_dims)} U-Net levels), "
                f"got {self.action_horizon}"
            )
        if self.inference_steps > self.diffusion_steps:
            raise ConfigError(
                f"model.inference_steps: expected <= diffusion_steps ({self.diffusion_steps}), "
                f"got {self.inference_steps}"
            )
        if self.beta_schedule not in ("squaredcos_cap_v2", "linear"):
            raise ConfigError(
                f"model.beta_schedule: expected 'squaredcos_cap_v2' or 'linear', got {self.beta_schedule!r}"
            )
        if self.timestep_spacing not in SPACINGS:
            raise ConfigError(f"model.timestep_spacing: expected one of {SPACINGS}, got {self.timestep_spacing!r}")
        for flag in ("use_state", "clip_sample", "use_clipped_model_output"):
            if not isinstance(getattr(self, flag), bool):
                raise ConfigError(f"model.{flag}: expected true or false, got {getattr(self, flag)!r}")
        if self.prediction not in ("epsilon", "sample"):
            raise ConfigError(f"model.prediction: expected 'epsilon' or 'sample', got {self.prediction!r}")
        bad = [m for m in self.masked_modalities if m not in MODALITIES]
        if bad:
            raise ConfigError(f"model.masked_modalities: expected names from {MODALITIES}, got {bad}")

    @classmethod
    def tiny(cls, **overrides: object) -> DPConfig:
        """A small U-Net and narrow ResNet that train in seconds on a CPU."""
        base: dict[str, object] = {
            "resnet_width": 16, "keypoints": 8, "image_feature_dim": 32, "down_dims": (32, 64), "kernel_size": 3,
            "n_groups": 4, "step_embed_dim": 32, "image_size": 64,
        }
        base.update(overrides)
        return cls(**base)  # type: ignore[arg-type]


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish (Chi et al.'s basic U-Net unit)."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int, n_groups: int) -> None:
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(in_ch, out_ch, kernel, padding=kernel // 2), nn.GroupNorm(n_groups, out_ch), nn.Mish()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)  # type: ignore[no-any-return]


class ConditionalResidualBlock1D(nn.Module):
    """Two Conv1dBlocks with FiLM between them: out = scale(cond) * h + bias(cond), plus a residual."""

    def __init__(self, in_ch: int, out_ch: int, cond_dim: int, kernel: int, n_groups: int) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(in_ch, out_ch, kernel, n_groups)
        self.block2 = Conv1dBlock(out_ch, out_ch, kernel, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_ch))
        self.residual: nn.Module = nn.Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()
        self.out_ch = out_ch

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = scale * h + bias
        return self.block2(h) + self.residual(x)  # type: ignore[no-any-return]


class UnetLevel(nn.Module):
    """One U-Net resolution: two conditional residual blocks, then a resampling layer (or none)."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, n_groups: int, resample: nn.Module) -> None:
        super().__init__()
        self.res1 = ConditionalResidualBlock1D(c_in, c_out, cond_dim, kernel, n_groups)
        self.res2 = ConditionalResidualBlock1D(c_out, c_out, cond_dim, kernel, n_groups)
        self.resample = resample

    def blocks(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.res2(self.res1(x, cond), cond)
        return out


class ConditionalUnet1D(nn.Module):
    """Chi et al. 2023's 1D temporal U-Net over the action chunk, FiLM-conditioned on [step embedding, obs].

    Input and output (B, T, action_dim); each level = 2 residual blocks, then a stride-2 conv down (none at the
    deepest level); 2 middle blocks; a mirrored up path (one level fewer) with skip connections and
    transposed-conv up-sampling.
    """

    def __init__(
        self,
        action_dim: int,
        global_cond_dim: int,
        step_embed_dim: int = 256,
        down_dims: tuple[int, ...] = (256, 512, 1024),
        kernel: int = 5,
        n_groups: int = 8,
    ) -> None:
        super().__init__()
        self.step_embed_dim = step_embed_dim
        self.step_mlp = nn.Sequential(
            nn.Linear(step_embed_dim, 4 * step_embed_dim), nn.Mish(), nn.Linear(4 * step_embed_dim, step_embed_dim)
        )
        cond_dim = step_embed_dim + global_cond_dim
        dims = (action_dim, *down_dims)
        pairs = list(itertools.pairwise(dims))
        self.down = nn.ModuleList(
            UnetLevel(
                c_in, c_out, cond_dim, kernel, n_groups,
                nn.Conv1d(c_out, c_out, 3, stride=2, padding=1) if i < len(pairs) - 1 else nn.Identity(),
            )
            for i, (c_in, c_out) in enumerate(pairs)
        )
        mid = down_dims[-1]
        self.mid = nn.ModuleList(
            [ConditionalResidualBlock1D(mid, mid, cond_dim, kernel, n_groups) for _ in range(2)]
        )
        self.up = nn.ModuleList(  # every up level restores one down-sampling
            UnetLevel(
                2 * c_out, c_in, cond_dim, kernel, n_groups, nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1)
            )
            for c_in, c_out in reversed(pairs[1:])
        )
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel, n_groups), nn.Conv1d(down_dims[0], action_dim, 1)
        )

    def forward(self, x: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """x (B, T, action_dim), timestep (B,) integer diffusion steps, global_cond (B, global_cond_dim)."""
        cond = torch.cat((self.step_mlp(sinusoidal_embedding(timestep, self.step_embed_dim)), global_cond), dim=-1)
        h = x.transpose(1, 2)
        skips: list[torch.Tensor] = []
        levels: list[UnetLevel] = list(self.down)  # type: ignore[arg-type]
        for level in levels:
            h = level.blocks(h, cond)
            skips.append(h)
            h = level.resample(h)
        for res in self.mid:
            h = res(h, cond)
        ups: list[UnetLevel] = list(self.up)  # type: ignore[arg-type]
        for level in ups:
            h = level.blocks(torch.cat((h, skips.pop()), dim=1), cond)
            h = level.resample(h)
        out: torch.Tensor = self.final(h).transpose(1, 2)
        return out


class ImageEncoder(nn.Module):
    """One camera: ResNet-18 trunk, then spatial-softmax keypoints (or average pooling) and a linear projection."""

    def __init__(self, config: DPConfig) -> None:
        super().__init__()
        self.trunk = ResNet18(3, config.resnet_width, config.resnet_norm)
        ch = self.trunk.out_channels
        if config.pool == "spatial_softmax":
            self.pool: nn.Module = SpatialSoftmax(ch, config.keypoints)
            pooled = 2 * config.keypoints
        else:
            self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten(1))
            pooled = ch
        self.proj = nn.Linear(pooled, config.image_feature_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.pool(self.trunk(x)))  # type: ignore[no-any-return]


class DiffusionPolicy(PolicyModel):
    """ResNet-18 per camera -> global conditioning -> 1D conditional U-Net denoiser over the action chunk.

    Camera images may be uint8 (B, H, 3, S, S) or float in [0, 1]; the ResNets convert on the model's device.

    Global conditioning = for each history step h (oldest first): [camera features in `cameras` order, state_h];
    flattened over the H steps. Cameras not in `cameras` are never read.
    """

    config: DPConfig

    def __init__(self, config: DPConfig) -> None:
        super().__init__()
        if not isinstance(config, DPConfig):
            raise ConfigError(f"DiffusionPolicy: expected a DPConfig, got {type(config).__name__}")
        self.config = c = config
        self.encoders = nn.ModuleDict({cam: ImageEncoder(c) for cam in c.cameras})
        per_step = len(c.cameras) * c.image_feature_dim + (c.state_dim if c.use_state else 0)
        self.cond_dim = c.history * per_step
        self.unet = ConditionalUnet1D(
            c.action_dim, self.cond_dim, c.step_embed_dim, c.down_dims, c.kernel_size, c.n_groups
        )
        self.schedule = DDPMSchedule(
            c.diffusion_steps,
            c.beta_schedule,
            clip_sample=c.clip_sample,
            timestep_spacing=c.timestep_spacing,
            use_clipped_model_output=c.use_clipped_model_output,
        )

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """"encoder": the per-camera ResNets with their pooling heads; "head": the U-Net."""
        return {"encoder": list(self.encoders.parameters()), "head": list(self.unet.parameters())}

    def _expected(self) -> dict[str, tuple[int, ...]]:
        c = self.config
        out: dict[str, tuple[int, ...]] = {
            cam: (c.history, 3, c.image_size, c.image_size) for cam in c.cameras
        }
        if c.use_state:
            out["state"] = (c.history, c.state_dim)
        return out

    def global_cond(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, cond_dim): image features of every camera at every history step, then the H states."""
        c = self.config
        b = check_obs(obs, self._expected())
        obs = mask_inputs(obs, c.masked_modalities)
        feats = []
        for cam in c.cameras:
            img = obs[cam]
            feats.append(self.encoders[cam](img.flatten(0, 1)).view(b, c.history, -1))
        if c.use_state:
            feats.append(obs["state"])
        return torch.cat(feats, dim=-1).flatten(1)

    def loss(self, batch: dict[str, torch.Tensor], *, generator: torch.Generator | None = None) -> torch.Tensor:
        """DDPM: noise the chunk at a uniform random step t and regress the noise (or x0) with MSE."""
        c = self.config
        x0 = check_action(batch, c.action_horizon, c.action_dim)
        cond = self.global_cond(batch)
        b = x0.shape[0]
        noise = randn(tuple(x0.shape), generator=generator, device=x0.device, dtype=x0.dtype)
        gen_device = generator.device if generator is not None else torch.device("cpu")
        t = torch.randint(0, c.diffusion_steps, (b,), generator=generator, device=gen_device).to(x0.device)
        x_t = self.schedule.add_noise(x0, noise, t)
        pred = self.unet(x_t, t, cond)
        target = noise if c.prediction == "epsilon" else x0
        return F.mse_loss(pred.float(), target.float())

    def sample(
        self,
        obs: dict[str, torch.Tensor],
        *,
        steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """DDIM (eta = 0) from Gaussian noise in `steps` (default inference_steps) denoising steps.

        Runs in eval mode without gradients and restores the caller's mode.
        """
        c = self.config
        n = c.inference_steps if steps is None else steps
        timesteps = self.schedule.ddim_timesteps(n)  # validates n
        with evaluating(self):
            cond = self.global_cond(obs)
            b = cond.shape[0]
            x = randn((b, c.action_horizon, c.action_dim), generator=generator, device=cond.device,
                      dtype=torch.float32)
            for i, t in enumerate(timesteps):
                t_prev = timesteps[i + 1] if i + 1 < len(timesteps) else -1
                out = self.unet(x, torch.full((b,), t, device=cond.device, dtype=torch.long), cond)
                x = self.schedule.ddim_step(x, out, t, t_prev, c.prediction)
            return x

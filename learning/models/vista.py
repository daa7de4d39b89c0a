"""VisTA (paper Section III-C): token-level fusion of vision, touch, audio and state, and a flow-matching DiT head.

Full size: see docs/vista.md for every number and which tokens get which embedding.
"""

from __future__ import annotations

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
from polyumi.learning.models.encoders import AUDIO_STRIDES, AudioCNN, ResNet18, StateMLP
from polyumi.learning.models.flow import interpolate, sample_time, target_velocity
from polyumi.learning.models.layers import KV, DiTBlock, FinalLayer, TimeEmbedding, TransformerBlock, init_linears

logger = logging.getLogger(__name__)

TIME_DISTRIBUTIONS = ("beta", "uniform")


@dataclass
class VistaConfig:
    """VisTA hyper-parameters; the defaults are the paper's full-size model (N = 294 tokens, D = 624)."""

    d_model: int = 624
    fusion_layers: int = 8
    fusion_heads: int = 8
    dit_layers: int = 18
    dit_heads: int = 8
    mlp_ratio: float = 4.0
    image_size: int = 224
    history: int = 2
    action_horizon: int = 16
    action_dim: int = 10
    state_dim: int = 16
    stem_width: int = 64
    stem_norm: str = "group"
    audio_width: int = 64
    audio_grid: tuple[int, int] = (16, 6)
    audio_stride: int = 1  # of the audio stem's first conv: 2 makes it ~4x cheaper (the tiny CPU preset)
    flow_steps: int = 10
    time_distribution: str = "beta"
    dropout: float = 0.0
    masked_modalities: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        self.audio_grid = tuple(int(v) for v in self.audio_grid)  # type: ignore[assignment]
        self.masked_modalities = tuple(self.masked_modalities)
        for name in ("d_model", "fusion_layers", "fusion_heads", "dit_layers", "dit_heads", "image_size",
                     "history", "action_horizon", "action_dim", "state_dim", "flow_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ConfigError(f"model.{name}: expected a positive int, got {value!r}")
        for heads_name in ("fusion_heads", "dit_heads"):
            heads = getattr(self, heads_name)
            if self.d_model % heads:
                raise ConfigError(
                    f"model.d_model: expected a positive multiple of {heads_name} ({heads}), got {self.d_model}"
                )
        if self.image_size % 32:
            raise ConfigError(f"model.image_size: expected a multiple of 32 (the stem stride), got {self.image_size}")
        for name in ("stem_width", "audio_width"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0 or value % 8:
                raise ConfigError(f"model.{name}: expected a positive multiple of 8, got {value!r}")
        # AudioCNN's rule, checked on load rather than only at build.
        if isinstance(self.audio_stride, bool) or self.audio_stride not in AUDIO_STRIDES:
            raise ConfigError(f"model.audio_stride: expected {' or '.join(map(str, AUDIO_STRIDES))}, "
                              f"got {self.audio_stride!r}")
        if self.stem_norm not in ("group", "batch"):
            raise ConfigError(f"model.stem_norm: expected 'group' or 'batch', got {self.stem_norm!r}")
        if len(self.audio_grid) != 2 or min(self.audio_grid) <= 0:
            raise ConfigError(f"model.audio_grid: expected two positive ints (freq, time), got {self.audio_grid}")
        for name in ("mlp_ratio", "dropout"):
            if isinstance(getattr(self, name), bool) or not isinstance(getattr(self, name), int | float):
                raise ConfigError(f"model.{name}: expected a number, got {getattr(self, name)!r}")
        if not self.mlp_ratio > 0:
            raise ConfigError(f"model.mlp_ratio: expected > 0, got {self.mlp_ratio}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"model.dropout: expected 0 <= dropout < 1, got {self.dropout}")
        if self.time_distribution not in TIME_DISTRIBUTIONS:
            raise ConfigError(
                f"model.time_distribution: expected one of {TIME_DISTRIBUTIONS}, got {self.time_distribution!r}"
            )
        bad = [m for m in self.masked_modalities if m not in MODALITIES]
        if bad:
            raise ConfigError(f"model.masked_modalities: expected names from {MODALITIES}, got {bad}")

    @classmethod
    def tiny(cls, **overrides: object) -> VistaConfig:
        """A few-hundred-thousand-parameter VisTA that trains in seconds on a CPU (tests, synthetic tasks)."""
        base: dict[str, object] = {
            "d_model": 64, "fusion_layers": 2, "fusion_heads": 4, "dit_layers": 2, "dit_heads": 4,
            "mlp_ratio": 2.0, "image_size": 64, "stem_width": 16, "audio_width": 16, "audio_grid": (8, 3),
            "audio_stride": 2,
        }
        base.update(overrides)
        return cls(**base)  # type: ignore[arg-type]

    # Token bookkeeping (the numbers the paper gives for the full-size model).
    @property
    def tokens_per_frame(self) -> int:
        return (self.image_size // 32) ** 2

    @property
    def audio_tokens(self) -> int:
        return self.audio_grid[0] * self.audio_grid[1]

    @property
    def num_tokens(self) -> int:
        """N: wrist + tactile (history x tokens_per_frame each) + audio + one state token per history step."""
        return 2 * self.history * self.tokens_per_frame + self.audio_tokens + self.history


class Vista(PolicyModel):
    """VisTA: per-modality CNN stems -> N fused tokens (8-layer transformer) -> 18-layer DiT velocity field.

    Images may be uint8 (B, H, 3, S, S) or float in [0, 1]; the stems convert on the model's device.
    Token order in Z_0 (and in `tokens()`): wrist [h=0 patches, h=1 patches], tactile [same], audio [freq-major
    grid], state [h=0, h=1]. Every token gets its modality's spatial embedding (wrist: one per patch position,
    tactile: its own per patch position, audio: one per (freq, time) cell, state: one shared vector) plus the
    shared temporal embedding of its history step (audio, observed only at the newest step, gets step H-1's).
    """

    config: VistaConfig

    def __init__(self, config: VistaConfig) -> None:
        super().__init__()
        if not isinstance(config, VistaConfig):
            raise ConfigError(f"Vista: expected a VistaConfig, got {type(config).__name__}")
        self.config = c = config
        d = c.d_model
        # Encoders (the "encoder" parameter group).
        self.wrist_stem = ResNet18(3, c.stem_width, c.stem_norm)
        self.tactile_stem = ResNet18(3, c.stem_width, c.stem_norm)
        self.audio_stem = AudioCNN(3, c.audio_width, c.audio_grid, c.stem_norm, stride=c.audio_stride)
        self.state_mlp = StateMLP(c.state_dim, d)
        # Token projections and embeddings.
        self.wrist_proj = nn.Linear(self.wrist_stem.out_channels, d)
        self.tactile_proj = nn.Linear(self.tactile_stem.out_channels, d)
        self.audio_proj = nn.Linear(self.audio_stem.out_channels, d)
        p = c.tokens_per_frame
        self.wrist_pos = nn.Parameter(torch.zeros(p, d))
        self.tactile_pos = nn.Parameter(torch.zeros(p, d))
        self.audio_pos = nn.Parameter(torch.zeros(c.audio_tokens, d))
        self.state_pos = nn.Parameter(torch.zeros(1, d))
        self.time_pos = nn.Parameter(torch.zeros(c.history, d))
        self.token_drop = nn.Dropout(c.dropout)
        # Fusion transformer f_fusion.
        self.fusion = nn.ModuleList(
            TransformerBlock(d, c.fusion_heads, c.mlp_ratio, c.dropout) for _ in range(c.fusion_layers)
        )
        self.fusion_norm = nn.LayerNorm(d)
        # DiT action head.
        self.action_in = nn.Linear(c.action_dim, d)
        self.action_pos = nn.Parameter(torch.zeros(c.action_horizon, d))
        self.time_embed = TimeEmbedding(d)
        self.dit = nn.ModuleList(DiTBlock(d, c.dit_heads, c.mlp_ratio, c.dropout) for _ in range(c.dit_layers))
        self.final = FinalLayer(d, c.action_dim)
        self._init_weights()

    def _init_weights(self) -> None:
        head = [m for name, m in self.named_children() if name not in _ENCODERS]
        for m in head:
            init_linears(m)
        for param in (self.wrist_pos, self.tactile_pos, self.audio_pos, self.state_pos, self.time_pos,
                      self.action_pos):
            nn.init.normal_(param, std=0.02)
        for blk in self.dit:
            blk.zero_init()  # type: ignore[operator]
        self.final.zero_init()

    def _expected(self) -> dict[str, tuple[int, ...]]:
        c = self.config
        img = (c.history, 3, c.image_size, c.image_size)
        return {"wrist": img, "tactile": img, "audio": (3, 128, 48), "state": (c.history, c.state_dim)}

    def _image_tokens(self, x: torch.Tensor, stem: ResNet18, proj: nn.Linear, pos: torch.Tensor) -> torch.Tensor:
        b, h = x.shape[:2]
        fmap = stem(x.flatten(0, 1))  # (B*H, C, S/32, S/32): all history frames in one pass
        tok = proj(fmap.flatten(2).transpose(1, 2))  # (B*H, P, D), patches row-major
        tok = tok.view(b, h, tok.shape[1], -1) + pos + self.time_pos.view(1, h, 1, -1)
        out: torch.Tensor = tok.flatten(1, 2)
        return out  # (B, H*P, D): history step major

    def tokens(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The fused conditioning tokens C = f_fusion(Z_0): (B, N, D); masked modalities are zeroed first."""
        c = self.config
        b = check_obs(obs, self._expected())
        obs = mask_inputs(obs, c.masked_modalities)
        h = c.history
        wrist = self._image_tokens(obs["wrist"], self.wrist_stem, self.wrist_proj, self.wrist_pos)
        tactile = self._image_tokens(obs["tactile"], self.tactile_stem, self.tactile_proj, self.tactile_pos)
        audio = self.audio_proj(self.audio_stem(obs["audio"]).flatten(2).transpose(1, 2))  # (B, A, D)
        audio = audio + self.audio_pos + self.time_pos[h - 1]
        state = self.state_mlp(obs["state"]) + self.state_pos + self.time_pos  # (B, H, D)
        z = self.token_drop(torch.cat((wrist, tactile, audio, state), dim=1))
        for blk in self.fusion:
            z = blk(z)
        out: torch.Tensor = self.fusion_norm(z)
        if out.shape[1] != c.num_tokens or out.shape[0] != b:
            raise ConfigError(f"fused tokens: expected ({b}, {c.num_tokens}, {c.d_model}), got {tuple(out.shape)}")
        return out

    def cross_kv(self, cond: torch.Tensor) -> list[KV]:
        """Each DiT block's cross-attention keys/values of the fused tokens: computed once per sample() call."""
        return [blk.cross.kv(cond) for blk in self.dit]  # type: ignore[operator, union-attr]

    def modulations(self, tau: torch.Tensor) -> list[torch.Tensor]:
        """AdaLN-Zero vectors of every DiT block (and the final layer, last) for flow times tau (B,)."""
        temb = self.time_embed(tau)
        mods = [blk.modulation(temb) for blk in self.dit]  # type: ignore[operator]
        return [*mods, self.final.modulation(temb)]

    def velocity(
        self,
        x: torch.Tensor,
        tau: torch.Tensor,
        cond: torch.Tensor,
        kv: list[KV] | None = None,
        mods: list[torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """v_theta(x_tau, tau, C): (B, T_a, d_a) for actions x, flow times tau (B,), fused tokens cond (B, N, D).

        `kv` (from `cross_kv(cond)`) skips re-projecting the fused tokens when the same C is used repeatedly;
        `mods` (from `modulations(tau)`, rows may be 1 to broadcast over the batch) skips the AdaLN projections.
        """
        kvs = kv if kv is not None else self.cross_kv(cond)
        mod = mods if mods is not None else self.modulations(tau)
        hidden = self.action_in(x) + self.action_pos
        for blk, blk_kv, blk_mod in zip(self.dit, kvs, mod[:-1], strict=True):
            hidden = blk(hidden, blk_mod, blk_kv)
        return self.final(hidden, mod[-1])  # type: ignore[no-any-return]

    def loss(self, batch: dict[str, torch.Tensor], *, generator: torch.Generator | None = None) -> torch.Tensor:
        """Conditional flow matching: MSE between v_theta(x_tau, tau, C) and eps - x0 (see `flow`)."""
        c = self.config
        x0 = check_action(batch, c.action_horizon, c.action_dim)
        cond = self.tokens(batch)
        b = x0.shape[0]
        noise = randn(tuple(x0.shape), generator=generator, device=x0.device, dtype=x0.dtype)
        tau = sample_time(b, c.time_distribution, generator=generator, device=generator.device if generator else "cpu")
        tau = tau.to(x0.device)
        x_tau = interpolate(x0, noise, tau)
        v = self.velocity(x_tau, tau, cond)
        return F.mse_loss(v.float(), target_velocity(x0, noise).float())

    def sample(
        self,
        obs: dict[str, torch.Tensor],
        *,
        steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Euler-integrate the velocity field from noise (tau = 1) to an action chunk (tau = 0).

        The fusion encoder and the cross-attention keys/values run once; only the DiT runs `steps` times.
        The chunk is integrated in float32 even under bf16 autocast. Runs in eval mode without gradients and
        restores the caller's mode.
        """
        c = self.config
        n = c.flow_steps if steps is None else steps
        if not isinstance(n, int) or isinstance(n, bool) or n <= 0:
            raise ConfigError(f"steps: expected a positive int, got {n!r}")
        with evaluating(self):
            return self._euler(obs, n, generator)

    def _euler(self, obs: dict[str, torch.Tensor], n: int, generator: torch.Generator | None) -> torch.Tensor:
        c = self.config
        cond = self.tokens(obs)
        kvs = self.cross_kv(cond)
        # The Euler grid tau_i = 1 - i/n is known ahead: all steps' AdaLN vectors in one batched projection.
        taus = 1.0 - torch.arange(n, device=cond.device, dtype=torch.float32) / n
        all_mods = self.modulations(taus)  # each (n, k*D)
        x = randn((cond.shape[0], c.action_horizon, c.action_dim), generator=generator, device=cond.device,
                  dtype=torch.float32)
        dt = -1.0 / n
        for i in range(n):
            step_mods = [m[i : i + 1] for m in all_mods]
            x = x + dt * self.velocity(x, taus[i].expand(x.shape[0]), cond, kvs, step_mods)
        return x

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """"encoder": the wrist, tactile and audio CNNs and the state MLP; "head": projections, embeddings,
        the fusion transformer and the DiT."""
        enc = [p for name in _ENCODERS for p in getattr(self, name).parameters()]
        ids = {id(p) for p in enc}
        return {"encoder": enc, "head": [p for p in self.parameters() if id(p) not in ids]}


_ENCODERS = ("wrist_stem", "tactile_stem", "audio_stem", "state_mlp")

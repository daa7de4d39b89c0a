"""Transformer building blocks shared by the fusion encoder and the DiT action head.

All attention goes through `torch.nn.functional.scaled_dot_product_attention` (fused kernels on CUDA, a single
batched matmul path on CPU); nothing loops over tokens. Cross-attention exposes `kv(context)` so a caller can
project the conditioning tokens once and reuse the keys/values across flow-integration steps.
"""

from __future__ import annotations

import logging
import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

logger = logging.getLogger(__name__)

KV = tuple[torch.Tensor, torch.Tensor]


def _split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    b, n, d = x.shape
    return x.view(b, n, heads, d // heads).transpose(1, 2)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    b, h, n, hd = x.shape
    return x.transpose(1, 2).reshape(b, n, h * hd)


class SelfAttention(nn.Module):
    """Bidirectional multi-head self-attention (no mask: every token sees every token)."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        q, k, v = (_split_heads(t, self.heads) for t in (q, k, v))
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.out(_merge_heads(y))  # type: ignore[no-any-return]


class CrossAttention(nn.Module):
    """Queries from x, keys/values from a context; `kv(context)` can be computed once and passed to forward."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.q = nn.Linear(dim, dim)
        self.kv_proj = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def kv(self, context: torch.Tensor) -> KV:
        """Per-head keys and values (B, heads, N, dim/heads) of the context tokens."""
        k, v = self.kv_proj(context).chunk(2, dim=-1)
        return _split_heads(k, self.heads), _split_heads(v, self.heads)

    def forward(self, x: torch.Tensor, kv: KV) -> torch.Tensor:
        q = _split_heads(self.q(x), self.heads)
        k, v = kv
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.out(_merge_heads(y))  # type: ignore[no-any-return]


class MLP(nn.Module):
    """Linear -> GELU (tanh) -> Linear."""

    def __init__(self, dim: int, ratio: float, dropout: float = 0.0) -> None:
        super().__init__()
        hidden = round(dim * ratio)
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.drop(F.gelu(self.fc1(x), approximate="tanh")))  # type: ignore[no-any-return]


class TransformerBlock(nn.Module):
    """Pre-norm encoder block: x + SA(LN(x)), then x + MLP(LN(x))."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = SelfAttention(dim, heads, dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, mlp_ratio, dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.drop(self.attn(self.norm1(x)))
        out: torch.Tensor = x + self.drop(self.mlp(self.norm2(x)))
        return out


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """AdaLN: x * (1 + scale) + shift, with (B, D) shift/scale broadcast over the tokens of x (B, L, D)."""
    return x * (1.0 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class DiTBlock(nn.Module):
    """DiT block with cross-attention and AdaLN-Zero on the conditioning vector c (the flow-time embedding).

    Three sub-blocks (self-attention over the action tokens, cross-attention to the fused observation tokens, MLP),
    each pre-normed by a non-affine LayerNorm modulated with (shift, scale) from c and gated by a per-channel gate
    from c. `adaLN` is zero-initialised, so every gate starts at 0 and the block starts as the identity.
    """

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = SelfAttention(dim, heads, dropout)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.cross = CrossAttention(dim, heads, dropout)
        self.norm3 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = MLP(dim, mlp_ratio, dropout)
        self.adaLN = nn.Linear(dim, 9 * dim)  # applied to SiLU(c)
        self.zero_init()

    def zero_init(self) -> None:
        """AdaLN-Zero: modulation weights and biases at zero, so shift = scale = gate = 0 at initialisation."""
        nn.init.zeros_(self.adaLN.weight)
        nn.init.zeros_(self.adaLN.bias)

    def modulation(self, c: torch.Tensor) -> torch.Tensor:
        """(B, 9D) shift/scale/gate vectors from the conditioning c (B, D); precomputable when c is known ahead."""
        out: torch.Tensor = self.adaLN(F.silu(c))
        return out

    def forward(self, x: torch.Tensor, mod: torch.Tensor, kv: KV) -> torch.Tensor:
        """x (B, L, D) action tokens, mod = self.modulation(c) (B or 1, 9D), kv = self.cross.kv(fused tokens)."""
        s1, b1, g1, s2, b2, g2, s3, b3, g3 = mod.chunk(9, dim=-1)
        x = x + g1.unsqueeze(1) * self.attn(modulate(self.norm1(x), b1, s1))
        x = x + g2.unsqueeze(1) * self.cross(modulate(self.norm2(x), b2, s2), kv)
        out: torch.Tensor = x + g3.unsqueeze(1) * self.mlp(modulate(self.norm3(x), b3, s3))
        return out


class FinalLayer(nn.Module):
    """AdaLN-modulated LayerNorm and a linear read-out, both zero-initialised (the DiT's zero-init final layer)."""

    def __init__(self, dim: int, out_dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.adaLN = nn.Linear(dim, 2 * dim)  # applied to SiLU(c)
        self.linear = nn.Linear(dim, out_dim)
        self.zero_init()

    def zero_init(self) -> None:
        """Zero modulation and read-out: the head predicts exactly 0 at initialisation."""
        for layer in (self.adaLN, self.linear):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def modulation(self, c: torch.Tensor) -> torch.Tensor:
        """(B, 2D) scale/shift from the conditioning c (B, D)."""
        out: torch.Tensor = self.adaLN(F.silu(c))
        return out

    def forward(self, x: torch.Tensor, mod: torch.Tensor) -> torch.Tensor:
        scale, shift = mod.chunk(2, dim=-1)
        return self.linear(modulate(self.norm(x), shift, scale))  # type: ignore[no-any-return]


def sinusoidal_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """(B,) real-valued times -> (B, dim) [cos, sin] features over log-spaced frequencies (dim even)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float().unsqueeze(-1) * freqs
    return torch.cat((torch.cos(args), torch.sin(args)), dim=-1)


class TimeEmbedding(nn.Module):
    """Flow time tau in [0, 1] -> (B, D): sinusoidal features of 1000 * tau, then a two-layer SiLU MLP."""

    def __init__(self, dim: int, freq_dim: int = 256, scale: float = 1000.0) -> None:
        super().__init__()
        self.freq_dim = freq_dim
        self.scale = scale
        self.mlp = nn.Sequential(nn.Linear(freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(sinusoidal_embedding(t * self.scale, self.freq_dim))  # type: ignore[no-any-return]


def _xavier_fused(linear: nn.Linear, parts: int) -> None:
    """Xavier-uniform on each (D, D) block of a fused projection (q|k|v or k|v), as if they were separate layers.

    One Xavier draw over the fused (parts*D, D) weight would use fan_out = parts*D and so give every projection a
    smaller scale than a separate (D, D) layer gets.
    """
    with torch.no_grad():
        for block in linear.weight.chunk(parts, dim=0):
            nn.init.xavier_uniform_(block)


def init_linears(module: nn.Module) -> None:
    """Xavier-uniform weights and zero biases for every nn.Linear (the ViT/DiT default), before zero-inits.

    Fused attention projections get Xavier per query/key/value block (`_xavier_fused`).
    """
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
    for m in module.modules():
        if isinstance(m, SelfAttention):
            _xavier_fused(m.qkv, 3)
        elif isinstance(m, CrossAttention):
            _xavier_fused(m.kv_proj, 2)

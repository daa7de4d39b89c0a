"""CNN encoders shared by every policy (VisTA, Diffusion Policy, the classifier): written here, no torchvision.

- `ResNet18`: He et al. 2016 BasicBlock [2, 2, 2, 2], overall stride 32 (224 -> 7x7 = 49 tokens), GroupNorm by
  default because policies train at small per-GPU batches where BatchNorm statistics are noisy.
  Takes RGB images as uint8 in [0, 255] (what the Dataset yields: a quarter of the bytes through the loader) or
  float in [0, 1], converts on the model's device and applies the ImageNet mean/std itself.
- `AudioCNN`: a small conv net for the (3, 128, 48) log-mel + deltas input (already normalized by the dataset),
  stride 8 in both axes -> a (16, 6) grid = 96 tokens (frequency x time).
- `StateMLP`: one token per proprioceptive state vector.
"""

from __future__ import annotations

import itertools
import logging

import torch
from torch import nn

from polyumi.learning.errors import ConfigError

logger = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
NORMS = ("group", "batch")
MAX_GROUPS = 32
MIN_GROUP_CHANNELS = 2
AUDIO_STRIDES = (1, 2)  # what AudioCNN's first conv may take (VistaConfig checks it on load)


def group_count(channels: int) -> int:
    """GroupNorm groups for `channels`: the largest power of two <= 32 that divides `channels` and leaves every
    group at least 2 channels (1 group when none does).

    32 groups is the usual choice (Wu & He 2018) and what every full-width layer (64+ channels) gets. At the
    narrow widths of the tiny configs it is capped (16 channels: 8 groups of 2; 32 channels: 16 groups): a group
    of one channel would be instance norm, which removes each channel's mean over the image, i.e. its overall
    level (brightness, a tint, the loudness of a band).
    """
    groups = MAX_GROUPS
    while groups > 1 and (channels % groups or channels // groups < MIN_GROUP_CHANNELS):
        groups //= 2
    return groups


def norm2d(kind: str, channels: int) -> nn.GroupNorm | nn.BatchNorm2d:
    """GroupNorm with `group_count(channels)` groups, or BatchNorm2d."""
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        return nn.GroupNorm(group_count(channels), channels)
    raise ConfigError(f"norm: expected one of {NORMS}, got {kind!r}")


def images_to_unit(x: torch.Tensor, device: torch.device) -> torch.Tensor:
    """Images on `device` as float in [0, 1]: uint8 is moved first (4x fewer bytes to copy), then divided by 255;
    floating point input is taken as already in [0, 1] and left as it is (dtype included)."""
    x = x.to(device, non_blocking=True)
    if x.dtype == torch.uint8:
        return x.float().div_(255.0)
    if not x.is_floating_point():
        raise ConfigError(f"images: expected uint8 in [0, 255] or float in [0, 1], got dtype {x.dtype}")
    return x


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual; the last norm's scale starts at zero so each block starts as identity."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, norm: str) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.norm1 = norm2d(norm, out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1, bias=False)
        self.norm2 = norm2d(norm, out_ch)
        self.act = nn.ReLU(inplace=True)
        self.down: nn.Module = nn.Identity()
        if stride != 1 or in_ch != out_ch:
            self.down = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), norm2d(norm, out_ch))
        nn.init.zeros_(self.norm2.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.act(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        out: torch.Tensor = self.act(y + self.down(x))
        return out


class ResNet18(nn.Module):
    """ResNet-18 trunk without the classifier: (B, 3, S, S) uint8 or float in [0, 1] -> (B, 8*width, S/32, S/32)."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, in_ch: int = 3, width: int = 64, norm: str = "group") -> None:
        super().__init__()
        if width <= 0 or width % 8:
            raise ConfigError(f"resnet width: expected a positive multiple of 8, got {width}")
        if in_ch <= 0:
            raise ConfigError(f"resnet in_ch: expected a positive channel count, got {in_ch}")
        norm2d(norm, width)  # validates `norm`
        self.in_ch = in_ch
        self.stem = nn.Sequential(
            nn.Conv2d(in_ch, width, 7, stride=2, padding=3, bias=False),
            norm2d(norm, width),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        layers: list[nn.Module] = []
        ch = width
        for i, mult in enumerate((1, 2, 4, 8)):
            out = width * mult
            stride = 1 if i == 0 else 2
            layers.append(nn.Sequential(BasicBlock(ch, out, stride, norm), BasicBlock(out, out, 1, norm)))
            ch = out
        self.layer1, self.layer2, self.layer3, self.layer4 = layers
        self.out_channels = ch
        self.stride = 32
        mean = torch.tensor(IMAGENET_MEAN if in_ch == 3 else (0.5,) * in_ch).view(1, in_ch, 1, 1)
        std = torch.tensor(IMAGENET_STD if in_ch == 3 else (0.25,) * in_ch).view(1, in_ch, 1, 1)
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The layer4 feature map; input images are uint8 (converted here, on the model's device) or float in [0, 1]."""
        x = (images_to_unit(x, self.mean.device) - self.mean) / self.std
        x = self.stem(x)
        out: torch.Tensor = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return out


class AudioCNN(nn.Module):
    """(B, 3, 128, 48) normalized log-mel + deltas -> (B, 4*width, *grid); the default grid (16, 6) = 96 tokens.

    Three stride-2 stages give stride 8 (128x48 -> 16x6); an adaptive average pool then makes any other grid.
    `stride` 2 on the first conv halves the resolution before any stage: on a CPU the full-resolution first
    layers are most of the cost, and a coarse grid (the tiny preset's 8x3) does not need them.
    """

    def __init__(self, in_ch: int = 3, width: int = 64, grid: tuple[int, int] = (16, 6), norm: str = "group",
                 stride: int = 1) -> None:
        super().__init__()
        if stride not in AUDIO_STRIDES:
            raise ConfigError(f"audio stride: expected {' or '.join(map(str, AUDIO_STRIDES))}, got {stride}")
        if width <= 0 or width % 8:
            raise ConfigError(f"audio width: expected a positive multiple of 8, got {width}")
        if len(grid) != 2 or min(grid) <= 0:
            raise ConfigError(f"audio grid: expected two positive ints (freq, time), got {grid}")
        self.grid = (int(grid[0]), int(grid[1]))
        chans = (width, width, 2 * width, 4 * width)
        blocks: list[nn.Module] = [
            nn.Conv2d(in_ch, chans[0], 3, stride=stride, padding=1, bias=False),
            norm2d(norm, chans[0]),
            nn.GELU(),
        ]
        for c_in, c_out in itertools.pairwise(chans):
            blocks += [
                nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=False),
                norm2d(norm, c_out),
                nn.GELU(),
                nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
                norm2d(norm, c_out),
                nn.GELU(),
            ]
        self.net = nn.Sequential(*blocks)
        self.pool = nn.AdaptiveAvgPool2d(self.grid)
        self.out_channels = chans[-1]
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    @property
    def num_tokens(self) -> int:
        return self.grid[0] * self.grid[1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y: torch.Tensor = self.net(x)
        if tuple(y.shape[-2:]) != self.grid:
            y = self.pool(y)
        return y


class StateMLP(nn.Module):
    """(..., in_dim) -> (..., out_dim): a two-layer MLP applied to each state vector independently."""

    def __init__(self, in_dim: int = 16, out_dim: int = 624, hidden: int | None = None) -> None:
        super().__init__()
        if in_dim <= 0 or out_dim <= 0:
            raise ConfigError(f"state mlp: expected positive dims, got in={in_dim} out={out_dim}")
        hidden = hidden or out_dim
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)  # type: ignore[no-any-return]


class SpatialSoftmax(nn.Module):
    """Expected 2D keypoint positions per learned channel (Levine et al. 2016), as Diffusion Policy's ResNet uses.

    (B, C, h, w) -> (B, 2 * keypoints), coordinates in [-1, 1].
    """

    def __init__(self, in_ch: int, keypoints: int = 32) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_ch, keypoints, 1)
        self.keypoints = keypoints

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        logits: torch.Tensor = self.proj(x).flatten(2)  # (B, K, h*w)
        attn = logits.softmax(dim=-1)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        grid = torch.stack((gx.reshape(-1), gy.reshape(-1)), dim=-1)  # (h*w, 2)
        return (attn @ grid).reshape(b, 2 * self.keypoints)

"""The state estimator: a U-Net from a sparse collision map to the core's logits (paper §III-B).

The original's "11-layer" U-Net (input block, 5 down, 5 up at 256 px, widths 16 … 256) is
the `paper` shape. The depth follows the resolution so the bottleneck stays 8 pixels wide,
which keeps the receptive field covering the whole block: 64 px uses 3 down and 3 up blocks
(widths 16, 32, 64, 128, ~0.5 M parameters); the quick preset halves the widths
(`presets.estimator`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from ninja_cli.learning.nets.hub import HubMixin
from ninja_cli.learning.nets.layers import conv_bn_relu, double_conv, down, widths


@dataclass(frozen=True)
class UNetConfig:
    resolution: int = 64  # input and output size, pixels
    in_channels: int = 1  # the collision map
    base_width: int = 16
    max_width: int = 256
    bottleneck: int = 8  # pixels across at the lowest level

    @property
    def depth(self) -> int:
        return max(1, round(math.log2(self.resolution / self.bottleneck)))

    def __post_init__(self) -> None:
        if self.resolution % self.bottleneck or self.resolution & (self.resolution - 1):
            raise ValueError(f"U-Net resolution must be a power of two ≥ 16, got {self.resolution}")


class _Up(nn.Module):
    """Upsample ×2 (bilinear), concatenate the skip, two convolutions."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv = double_conv(c_in, c_out, c_in // 2)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=True)
        return self.conv(torch.cat([skip, x], 1))


class UNet(nn.Module, HubMixin):
    """(B, 1, R, R) collision map → (B, 1, R, R) logits of P(core). `UNet.from_pretrained(dir)`
    loads an exported estimator (`nets.hub`)."""

    roboninja_kind = "estimator"
    architecture_name = "unet"

    def __init__(self, config: UNetConfig) -> None:
        super().__init__()
        self.config = config
        w = widths(config.base_width, config.depth, config.max_width)
        self.inc = conv_bn_relu(config.in_channels, w[0])
        self.downs = nn.ModuleList(down(w[i], w[i + 1]) for i in range(config.depth))
        ups, below = [], w[-1]
        for i in range(config.depth, 0, -1):
            out = w[i - 2] if i >= 2 else w[0]
            ups.append(_Up(below + w[i - 1], out))
            below = out
        self.ups = nn.ModuleList(ups)
        self.outc = nn.Conv2d(w[0], 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = [self.inc(x)]
        for block in self.downs:
            skips.append(block(skips[-1]))
        h = skips.pop()
        for block in self.ups:
            h = block(h, skips.pop())
        return self.outc(h)

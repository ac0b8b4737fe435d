"""The adaptive cutting policy: a CNN encoder and an MLP head (paper §III-C, original §7.2).

Input (B, 3, R, R) = [distance image, knife image, tolerance image] (`ninja_cli.images`);
output (B, 2) = (θ_k, θ_v) in radians, the next blade angle and travel direction. The encoder
halves the resolution down to 4 pixels (6 down blocks at 256 px as the original, 4 at 64 px),
then a valid 4×4 convolution makes one 256-vector.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from ninja_cli.nets.layers import conv_bn_relu, down, widths


@dataclass(frozen=True)
class PolicyNetConfig:
    resolution: int = 64
    in_channels: int = 3
    base_width: int = 16
    max_width: int = 256
    hidden: int = 256

    @property
    def depth(self) -> int:
        return round(math.log2(self.resolution / 4))

    def __post_init__(self) -> None:
        if self.resolution < 16 or self.resolution & (self.resolution - 1):
            raise ValueError(f"policy resolution must be a power of two ≥ 16, got {self.resolution}")


class PolicyNet(nn.Module):
    def __init__(self, config: PolicyNetConfig) -> None:
        super().__init__()
        self.config = config
        w = widths(config.base_width, config.depth, config.max_width)
        self.encoder = nn.Sequential(
            conv_bn_relu(config.in_channels, w[0]),
            *(down(w[i], w[i + 1]) for i in range(config.depth)),
            nn.Conv2d(w[-1], config.hidden, 4),
            nn.Flatten(),
            nn.ReLU(True),
        )
        h = config.hidden
        self.head = nn.Sequential(
            nn.Linear(h, h),
            nn.ReLU(True),
            nn.BatchNorm1d(h),
            nn.Linear(h, h),
            nn.ReLU(True),
            nn.BatchNorm1d(h),
            nn.Linear(h, 2),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(x))

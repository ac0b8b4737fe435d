"""The adaptive cutting policy: a CNN encoder and an MLP head (paper §III-C, original §7.2).

Input (B, 3, R, R) = [distance image, knife image, tolerance image] (`ninja_cli.images`);
output (B, 2) = (θ_k, θ_v) in radians, the next blade angle and travel direction. The encoder
halves the resolution down to 4 pixels (6 down blocks at 256 px as the original, 4 at 64 px),
then a valid 4×4 convolution makes one 256-vector for the MLP head.

`state_inputs = 4` also hands the head the pose and τ as numbers ((B, 4), `images.policy_state`),
since a 64 px pixel (1.9 mm) is as large as a knife step. Measured on the quick set it is not
needed once the funnel noise is right (`augment.AugmentConfig`), and it generalizes worse: OOD
collision-free at τ = 0.005 0.7 with it, 1.0 without (docs/benchmarks.md). So the default is
the paper's image-only network; `benchmarks/learning.py --state-ablation` reruns the comparison.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from ninja_cli.learning.nets.hub import HubMixin
from ninja_cli.learning.nets.layers import conv_bn_relu, down, widths


@dataclass(frozen=True)
class PolicyNetConfig:
    resolution: int = 64
    in_channels: int = 3
    base_width: int = 16
    max_width: int = 256
    hidden: int = 256
    state_inputs: int = 0  # 4: also append (x, y, θ, τ) to the image features (an ablation)

    @property
    def depth(self) -> int:
        return round(math.log2(self.resolution / 4))

    def __post_init__(self) -> None:
        if self.resolution < 16 or self.resolution & (self.resolution - 1):
            raise ValueError(f"policy resolution must be a power of two ≥ 16, got {self.resolution}")


class PolicyNet(nn.Module, HubMixin):
    """`PolicyNet.from_pretrained(dir)` loads an exported adaptive or non-adaptive policy (`nets.hub`)."""

    roboninja_kind = "policy"
    architecture_name = "policy_cnn"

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
            nn.Linear(h + config.state_inputs, h),
            nn.ReLU(True),
            nn.BatchNorm1d(h),
            nn.Linear(h, h),
            nn.ReLU(True),
            nn.BatchNorm1d(h),
            nn.Linear(h, 2),
        )

    def forward(self, x: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        features = self.encoder(x)
        if self.config.state_inputs:
            features = torch.cat([features, state.to(features.dtype)], 1)
        return self.head(features)

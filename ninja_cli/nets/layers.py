"""Building blocks shared by the estimator and the policy (original-code-facts §6.3, §7.2)."""

from __future__ import annotations

from torch import nn


def conv_bn_relu(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(True)
    )


def double_conv(c_in: int, c_out: int, c_mid: int | None = None) -> nn.Sequential:
    return nn.Sequential(conv_bn_relu(c_in, c_mid or c_out), conv_bn_relu(c_mid or c_out, c_out))


def down(c_in: int, c_out: int) -> nn.Sequential:
    """Halve the resolution, then two convolutions."""
    return nn.Sequential(nn.MaxPool2d(2), double_conv(c_in, c_out))


def widths(base: int, depth: int, cap: int) -> list[int]:
    """Channel widths of the input block and each of `depth` down blocks: doubling, capped."""
    return [min(base * 2**i, cap) for i in range(depth + 1)]

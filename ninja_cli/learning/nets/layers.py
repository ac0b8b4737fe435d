"""Building blocks shared by the estimator and the policy (original-code-facts §6.3, §7.2)."""

from __future__ import annotations

import copy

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


def folded_for_inference(net: nn.Module) -> nn.Module:
    """A copy of `net` in eval mode with every BatchNorm2d folded into the convolution before it:
    fewer operations per call (measured, batch 1: the 256 px U-Net 48 → 34 ms in float32, 17 →
    16 ms in bf16), outputs equal to float rounding. The original is left as it was."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    net = copy.deepcopy(net).eval()
    for module in net.modules():
        if isinstance(module, nn.Sequential):
            children = list(module)
            for i in range(len(children) - 1):
                conv, bn = children[i], children[i + 1]
                if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                    module[i] = fuse_conv_bn_eval(conv, bn)
                    module[i + 1] = nn.Identity()
    return net

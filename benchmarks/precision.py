"""bf16 autocast against float32 on this machine: the decision `--precision auto` takes, and why.

    python benchmarks/precision.py            # the issue's conv layer, the probe, both quick networks
    python benchmarks/precision.py --quick    # skip the conv layer (30 s where bf16 is emulated)

Prints the CPU (model, torch's capability, bf16 units from the flags), then for each case the
float32 time, the bf16-autocast time and their ratio measured in the same run:
- the conv layer of the issue (batch 32, 64 channels, 64², forward + backward, one thread);
- `nets.precision`'s probe (what `auto` measures on a CPU with bf16 units);
- one training step of the quick U-Net (batch 32) and of the quick policy (batch 128), on
  `--threads` torch threads (default 2).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from ninja_cli.learning.nets.policy import PolicyNet, PolicyNetConfig
from ninja_cli.learning.nets.precision import cpu_info, measure_bf16_speedup, resolve
from ninja_cli.learning.nets.unet import UNet, UNetConfig


def timed(step, repeats: int) -> float:
    step()  # warm-up: oneDNN picks and builds its kernels on the first call
    return min(_once(step) for _ in range(repeats))


def _once(step) -> float:
    t0 = time.perf_counter()
    step()
    return time.perf_counter() - t0


def conv_layer(bf16: bool) -> float:
    torch.set_num_threads(1)
    conv = torch.nn.Conv2d(64, 64, 3, padding=1)
    x = torch.randn(32, 64, 64, 64)

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            y = conv(x)
        y.float().mean().backward()

    return timed(step, 1 if bf16 else 3)


def train_step(name: str, bf16: bool, threads: int) -> float:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    if name == "unet":
        net, x, y = UNet(UNetConfig(resolution=64)), torch.rand(32, 1, 64, 64), torch.rand(32, 1, 64, 64)
    else:
        net, x, y = PolicyNet(PolicyNetConfig(resolution=64)), torch.rand(128, 3, 64, 64), torch.rand(128, 2)
    net = net.to(memory_format=torch.channels_last)
    x = x.contiguous(memory_format=torch.channels_last)
    optim = torch.optim.Adam(net.parameters())

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = net(x)
        loss = torch.nn.functional.mse_loss(out.float(), y)
        optim.zero_grad()
        loss.backward()
        optim.step()

    return timed(step, 2 if bf16 else 4)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="skip the issue's single conv layer")
    parser.add_argument("--threads", type=int, default=2, help="torch threads for the training steps")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    info = cpu_info()
    rows = {}
    print(f"CPU: {info.describe()}; torch {torch.__version__}")
    print(f"probe (nets.precision): fp32/bf16 = {measure_bf16_speedup():.2f}; auto → {resolve('auto').value}")
    cases = [("conv layer 32×64×64², 1 thread", lambda b: conv_layer(b))] if not args.quick else []
    cases += [
        (
            f"U-Net train step, batch 32, {args.threads} threads",
            lambda b: train_step("unet", b, args.threads),
        ),
        (
            f"policy train step, batch 128, {args.threads} threads",
            lambda b: train_step("policy", b, args.threads),
        ),
    ]
    for label, run in cases:
        fp32, bf16 = run(False), run(True)
        rows[label] = {"fp32_ms": 1000 * fp32, "bf16_ms": 1000 * bf16, "bf16_over_fp32": bf16 / fp32}
        print(f"{label}: fp32 {1000 * fp32:.0f} ms, bf16 {1000 * bf16:.0f} ms (bf16/fp32 {bf16 / fp32:.1f}×)")
    if args.json:
        print(json.dumps({"cpu": info.as_params(), "auto": resolve("auto").value, "cases": rows}))


if __name__ == "__main__":
    main()

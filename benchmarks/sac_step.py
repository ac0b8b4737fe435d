"""What one SAC gradient step costs: the RL baseline's budget is mostly these steps.

    python benchmarks/sac_step.py                      # batches 64, 128, 256 at 32 px, one thread
    python benchmarks/sac_step.py --resolution 64 --batches 128 --threads 2

SB3's SAC, our `LeanSAC` (`rl.sac`, the stage's) and `LeanSAC` with SB3's replay buffer instead
of its pixel-major one, all with our networks (`rl.networks`) on random observations of the
training env's shape: the buffer is filled, then `train(gradient_steps=N)` is timed, best of
`--repeats`, the three alternating. Per batch size it prints each and the ratios lean / SB3 and
lean / lean on SB3's buffer; then each batch's lean cost as a ratio to the first batch's, beside
the ratio of the batch sizes (well below the batch ratio: the step is bound by per-call
overhead, not compute).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import gymnasium as gym
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.sac.policies import SACPolicy

from ninja_cli.learning.nets.precision import cpu_info
from ninja_cli.learning.rl.networks import SACNetConfig, action_space, observation_space, policy_kwargs
from ninja_cli.learning.rl.sac import LeanSAC


class RandomImages(gym.Env):
    """Observations of the cutting env's shape and range; no physics, no reward."""

    def __init__(self, resolution: int) -> None:
        self.observation_space = observation_space(resolution)
        self.action_space = action_space()

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def built(cls: type[SAC], resolution: int, batch: int, **kwargs: Any) -> SAC:
    model = cls(
        SACPolicy,
        RandomImages(resolution),
        buffer_size=4 * batch + 1000,
        learning_starts=4 * batch,
        batch_size=batch,
        policy_kwargs=policy_kwargs(SACNetConfig(resolution=resolution)),
        seed=0,
        device="cpu",
        **kwargs,
    )
    model.learn(4 * batch + 10)  # fills the buffer (and warms the kernels up)
    return model


def step_seconds(model: SAC, batch: int, steps: int) -> float:
    t0 = time.perf_counter()
    model.train(gradient_steps=steps, batch_size=batch)
    return (time.perf_counter() - t0) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", type=int, default=32, help="the quick preset's RL image size")
    parser.add_argument("--batches", default="64,128,256", help="the first is the reference")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="the RL stage runs on one")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    batches = [int(b) for b in args.batches.split(",")]
    cpu = cpu_info()
    print(f"CPU: {cpu.model} ({cpu.capability})")
    print(f"SAC gradient step, {args.resolution} px, {args.threads} torch thread(s), {args.steps} steps each")
    reference = None
    for batch in batches:
        models = {
            "sb3": built(SAC, args.resolution, batch),
            "sb3 buffer": built(LeanSAC, args.resolution, batch, replay_buffer_class=ReplayBuffer),
            "lean": built(LeanSAC, args.resolution, batch),
        }
        best = {name: float("inf") for name in models}
        for _ in range(args.repeats):
            for name, model in models.items():
                best[name] = min(best[name], step_seconds(model, batch, args.steps))
        reference = reference or (batch, best["lean"])
        print(
            f"  batch {batch:4d}: SB3 {1000 * best['sb3']:6.1f} ms, lean {1000 * best['lean']:6.1f} ms"
            f" (×{best['lean'] / best['sb3']:.2f}), lean on SB3's buffer {1000 * best['sb3 buffer']:6.1f} ms"
            f" (lean ×{best['lean'] / best['sb3 buffer']:.2f}); lean ×{best['lean'] / reference[1]:.2f} batch"
            f" {reference[0]}'s time for ×{batch / reference[0]:.0f} its samples"
        )


if __name__ == "__main__":
    main()

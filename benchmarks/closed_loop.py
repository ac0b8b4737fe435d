"""Closed-loop speed: seconds per episode of RoboNinja in the geometric and the MPM env, each
against a reference measured in the same run.

    python benchmarks/closed_loop.py --data-dir data      # needs `roboninja train --preset quick` there

- geometric: the executor (estimator, retraction, tolerance, whole-blade collision checks) over
  all eval + OOD cores in one batch, against the bare kinematic rollout of the same policy on
  the ground-truth distance images (no estimator, no collisions): the ratio is the loop's cost.
- mpm (quick grid): one batch of `--mpm-batch` episodes, against `CuttingSim.rollout` of the same
  number of moves with the same batch (pure physics): the ratio is what stepping, policy and
  estimator calls add.
The issue's bars: ≤ 0.1 s per geometric episode, ≤ 5 s per MPM episode (quick grid).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from ninja_cli.config import Preset
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.models import image_of, load_network
from ninja_cli.evaluation import kinematic
from ninja_cli.evaluation.closed_loop import LoopConfig, estimator_fn, run_episodes
from ninja_cli.evaluation.envs.geometric import GeometricEnv
from ninja_cli.evaluation.envs.mpm import MpmEnv
from ninja_cli.evaluation.factory import latest_policy
from ninja_cli.evaluation.methods.learned import PolicyMethod
from ninja_cli.learning.estimation import Estimator
from ninja_cli.learning.policy_learning import CuttingPolicy, distance_images
from ninja_cli.store import Store


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--mpm-batch", type=int, default=4)
    args = parser.parse_args()
    print(f"torch threads: {torch.get_num_threads()} (as `roboninja evaluate --workers 1` runs)")
    store = Store(args.data_dir)
    cores = CoreSet(store.open("cores@latest"))
    scene, image = cores.scene, cores.image
    est_ds, pol_ds = store.open("estimator@latest"), latest_policy(store, "adaptive")
    estimator = Estimator(load_network(est_ds), image_of(est_ds.attrs))
    policy = CuttingPolicy(load_network(pol_ds), image, scene)
    method = PolicyMethod(policy, "roboninja", adaptive=True)
    indices = cores.indices(split="eval") + cores.indices(split="ood")
    contours = [cores.contour(i) for i in indices]
    estimate = estimator_fn(estimator, image)

    run_episodes(method, GeometricEnv(scene), estimate, contours[:2], scene)  # warm-up
    t0 = time.perf_counter()
    episodes = run_episodes(method, GeometricEnv(scene), estimate, contours, scene, LoopConfig())
    geometric = (time.perf_counter() - t0) / len(indices)
    dist = distance_images(cores, indices)
    t0 = time.perf_counter()
    kinematic.rollout(policy.act, dist, torch.zeros(len(indices)), scene, max_steps=60)
    bare = (time.perf_counter() - t0) / len(indices)
    moves = np.mean([len(e.move) for e in episodes])
    print(
        f"geometric: {geometric:.4f} s per episode ({len(indices)} episodes, mean {moves:.0f} moves; bar ≤ 0.1)"
    )
    print(
        f"  bare kinematic rollout (60 steps, no loop): {bare:.4f} s per episode → ratio {geometric / bare:.2f}"
    )

    b = min(args.mpm_batch, len(contours))
    env = MpmEnv.from_preset(scene, Preset.quick, b)
    run_episodes(method, env, estimate, contours[:b], scene, LoopConfig(max_moves=3))  # compile
    t0 = time.perf_counter()
    mpm_eps = run_episodes(method, env, estimate, contours[:b], scene)
    mpm = (time.perf_counter() - t0) / b
    longest = max(len(e.move) for e in mpm_eps)
    n_ref = min(longest, env.sim_config.max_actions)  # a rollout's horizon is bounded; time per move scales
    x, y = scene.knife_start
    straight = np.array([[x, y - scene.step_length * k, 0.0] for k in range(n_ref + 1)])
    t0 = time.perf_counter()
    env.sim.rollout(np.repeat(straight[None], b, 0))
    physics = (time.perf_counter() - t0) / n_ref * longest / b
    outcomes = [e.outcome for e in mpm_eps]
    print(
        f"mpm (quick grid, batch {b}): {mpm:.2f} s per episode (longest {longest} moves, {outcomes}; bar ≤ 5)"
    )
    print(
        f"  CuttingSim.rollout of {longest} moves, same batch: {physics:.2f} s per episode → ratio {mpm / physics:.2f}"
    )


if __name__ == "__main__":
    main()

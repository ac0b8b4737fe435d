"""What `--preset tiny | quick | paper` means for every stage, in one file.

tiny: seconds, for tests. quick: the README's main job on a 2-core laptop (every value below
says what it was measured to cost or give there). paper: the paper's sizes, for a GPU or a
cluster. The stages and the CLI ask here and nowhere else. The config classes are imported where
they are used, so importing this module (the CLI does, on the Raspberry Pi too) loads no torch
or Taichi.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

from ninja_cli.config import CoresConfig, ImageConfig, Preset

if TYPE_CHECKING:
    from ninja_cli.learning.augment import AugmentConfig
    from ninja_cli.learning.settings import EstimatorSettings, PolicySettings, RLSettings
    from ninja_cli.sim.config import SimConfig
    from ninja_cli.trajopt import TrajOptConfig


def cores(preset: Preset) -> CoresConfig:
    """Core counts and image size per preset (paper: 300 train / 50 eval / 50 OOD, 256²)."""
    if preset is Preset.tiny:
        return CoresConfig(
            n_train=4, n_eval=2, n_ood=5, contour_samples=200, image=ImageConfig(resolution=32)
        )
    if preset is Preset.quick:
        return CoresConfig(
            n_train=24, n_eval=50, n_ood=50, contour_samples=500, image=ImageConfig(resolution=64)
        )
    return CoresConfig(
        n_train=300, n_eval=50, n_ood=50, contour_samples=1000, image=ImageConfig(resolution=256)
    )


def simulator(preset: Preset, dim: int = 2) -> SimConfig:
    """The MPM grid. tiny: seconds, for tests; quick: a laptop demo; paper: converged to a few
    percent. docs/benchmarks.md has the convergence table these were chosen from.
    """
    from ninja_cli.sim.config import SimConfig

    if dim == 3:
        dx = {Preset.tiny: 0.01, Preset.quick: 0.00625, Preset.paper: 1.0 / 128}[preset]
        return SimConfig(dim=3, dx=dx, stiffness_scale=1.0 / 16 if preset is Preset.tiny else 1.0 / 8)
    if preset is Preset.tiny:
        return SimConfig(dx=0.01, stiffness_scale=1.0 / 16)
    if preset is Preset.quick:
        return SimConfig(dx=0.005, stiffness_scale=1.0 / 8)
    return SimConfig(dx=0.0025, stiffness_scale=1.0 / 4)


@dataclass(frozen=True)
class OptimizePreset:
    """optimize-demos' settings: the optimizer, the grid it differentiates on, demos per batch,
    and where the final paths' energy and physical cut are measured (None: the same grid)."""

    traj: TrajOptConfig
    sim: SimConfig
    batch: int
    evaluation: SimConfig | None


def optimize(preset: Preset) -> OptimizePreset:
    """quick optimizes on the tiny grid: the energy term steers the path, and its gradient there
    costs a fraction of the quick grid's. The tiny grid's energies are ~40% high
    (docs/benchmarks.md), so quick's demos are re-measured once on the quick grid. quick warms
    up with 240 simulator-free iterations (`trajopt.warm_start`) and samples the blade at 11
    points: on 6 train cores the mean cut went 0.869 → 0.936 at a lower energy term, no
    collisions (without the energy proxy 0.945 but 48% more energy; 5 points let the core
    slip between samples once). After the warm start quick runs 40 simulated iterations: 60
    cut the same (0.935 against 0.934, no collisions either way) at 1.5× the time. paper keeps
    the paper's 300 simulated iterations."""
    from ninja_cli.trajopt import TrajOptConfig

    def grid(p: Preset) -> SimConfig:
        # The tiny grid keeps the whole horizon's frames (~0.7 GB for a batch of 6) so the
        # gradient recomputes nothing: 0.76–0.78 against 1.17 s an iteration (docs/benchmarks.md).
        return dataclasses.replace(simulator(p), max_actions=60, chunk_actions=60 if p is Preset.tiny else 1)

    if preset is Preset.tiny:
        return OptimizePreset(TrajOptConfig(iters=3, warm_iters=5), grid(Preset.tiny), 4, None)
    if preset is Preset.quick:
        traj = TrajOptConfig(iters=40, warm_iters=240, blade_points=11)
        return OptimizePreset(traj, grid(Preset.tiny), 6, grid(Preset.quick))
    return OptimizePreset(TrajOptConfig(iters=300), grid(Preset.paper), 8, None)


def augment(preset: Preset, adaptive: bool) -> AugmentConfig:
    """quick's demos run 60 optimizer iterations, so the original's "last 50" would reach back to
    iteration 10, far from converged; quick samples the last 10, paper the original's 50."""
    from ninja_cli.learning.augment import AugmentConfig

    last = {Preset.tiny: 3, Preset.quick: 10, Preset.paper: 50}[preset]
    return AugmentConfig(last_iterations=last, adaptive=adaptive)


def estimator(preset: Preset) -> EstimatorSettings:
    """Epochs × steps × batch per preset. quick: half the original's width (8 … 64 channels at
    64 px, 0.13 M parameters: a step costs 0.13 against 0.46 s, batch 32, one AVX2 thread) at
    Adam 3e-3 falling to 0 on a cosine, 20 epochs: ~6 minutes on one AVX2-only core in float32."""
    from ninja_cli.learning.nets.training import TrainConfig
    from ninja_cli.learning.settings import EstimatorSettings

    if preset is Preset.tiny:
        return EstimatorSettings(
            TrainConfig(epochs=2, steps_per_epoch=3, batch_size=8, lr_schedule="cosine"),
            extra_cores=4,
            shapes="broad",
            core_weight=2.0,
            contacts="rollout",
        )
    if preset is Preset.quick:
        # broad with core weight 2: OOD IoU@5 0.555 → 0.740, front error 16.5 → 6.7 mm, eval IoU@5
        # 0.933 → 0.934; in closed loop NN completes 0.34 / 0.50 (was 0.10 / 0.10), RL and
        # Non-adaptive more, RoboNinja all cores with fewer collisions but 0.01 less cut. Broad
        # alone under-covered and Greedy collided (docs/benchmarks.md, session 8). Rolled-out
        # contacts: on them eval IoU@5 0.876 → 0.925 and under-cover halved (2.86 → 1.44 mm), so
        # Greedy completes 0.94 / 0.84 → 1.00 / 0.94 (tip rule), Non-adaptive 0.38 → 0.48 in
        # distribution, RoboNinja unchanged; OOD IoU@5 on contour points 0.740 → 0.721 (session 9).
        # Half width at the paper's 1e-4 underfit (eval IoU@5 0.808); at 3e-3 on a cosine, 20
        # epochs: eval 0.933 → 0.941, OOD 0.721 → 0.752, front error 7.8 → 6.4 mm, in 375 s
        # against 806 (session 13)
        return EstimatorSettings(
            TrainConfig(epochs=20, steps_per_epoch=100, batch_size=32, lr=3e-3, lr_schedule="cosine"),
            extra_cores=1000,
            shapes="broad",
            core_weight=2.0,
            contacts="rollout",
            base_width=8,
            max_width=128,
        )
    return EstimatorSettings(TrainConfig(epochs=200, steps_per_epoch=100, batch_size=32), extra_cores=0)


def policy(preset: Preset) -> PolicySettings:
    """quick trains 500 steps of 128 (64 k samples) where the paper ran 1 000 epochs of 18 k
    samples; at the paper's lr 1e-4 that is far from converged (measured: collision-free 0.875 at
    τ = 0.005 on the eval cores, 1.0 at 5e-4), so quick uses 5e-4. quick's encoder is half the
    original's width (8 … 128 channels, 0.95 M parameters against 2.4 M): a training step costs
    a third (0.26 against 0.81 s, batch 128, one AVX2 thread), and RoboNinja's closed loop cuts
    the same (geometric env, tip rule, 50 + 50 cores: 0.829 / 0.828 against 0.821 / 0.827, all
    complete; docs/benchmarks.md, session 11). Twice the steps at that width did not cut more, and
    half of them (5 epochs) cut as much: 0.880 / 0.864 against 0.874 / 0.862 (session 13)."""
    from ninja_cli.learning.nets.training import TrainConfig
    from ninja_cli.learning.settings import PolicySettings

    if preset is Preset.tiny:
        return PolicySettings(TrainConfig(epochs=2, steps_per_epoch=3, batch_size=8))
    if preset is Preset.quick:
        return PolicySettings(
            TrainConfig(epochs=5, steps_per_epoch=100, batch_size=128, lr=5e-4), base_width=8, max_width=128
        )
    return PolicySettings(TrainConfig(epochs=100, steps_per_epoch=1000, batch_size=32))


def rl(preset: Preset) -> RLSettings:
    """tiny: a few hundred steps (tests). quick: 24 000 steps at 32 px, ~15 minutes on the 2-core
    CPU (1 000 s measured while other work shared it). At 8 000 steps SAC had only learned one
    path far from every core (cut 0.28, docs/benchmarks.md); 24 000 reach the paper's RL shape. At
    64 px and batch 128 a step costs ~3× more. Far from the paper's budget (not stated; SAC from
    pixels usually takes 10⁵+ steps). paper: 3 seeds, best kept, 64 px."""
    from ninja_cli.learning.rl.gym_env import EnvConfig
    from ninja_cli.learning.settings import RLSettings

    if preset is Preset.tiny:
        return RLSettings(steps=300, held_out=1, learning_starts=100, buffer_size=300, batch_size=32)
    if preset is Preset.quick:
        return RLSettings(
            steps=24_000,
            learning_starts=1000,
            buffer_size=24_000,
            batch_size=64,
            env=EnvConfig(max_resolution=32),
        )
    return RLSettings(steps=200_000, seeds=3, held_out=30, learning_starts=5000, buffer_size=50_000)


QUICK_MPM_LIMIT = 10  # cores per split: 5 methods × 20 MPM episodes took 206-218 s on 2 AVX2 cores


def evaluation_cores(env: str, preset: Preset) -> int | None:
    """How many cores per split an evaluation takes when the user does not say: the quick preset's
    MPM runs the quick set (the first 10 per split); the geometric env and the other presets, all."""
    return QUICK_MPM_LIMIT if env == "mpm" and preset is Preset.quick else None

"""Tolerance and funnel augmentation of expert demos into policy training tuples (paper §III-C).

For demo step t, each sample takes the path of one of the optimizer's last iterations, draws a
tolerance τ ~ U[0, range] and shifts the current and next poses by τ away from the core (−x).
Funnel noise n_v, n_k ~ N(0, σ) then perturbs the state: the label direction becomes θ_v + n_v
and the current position is recomputed *backwards* from the shifted next position along it,
so the label action takes the perturbed state exactly onto the expert's (shifted) next pose —
the policy learns to steer back onto the expert's path. The current blade angle is the expert's
own current angle plus n_k (the original used the *next* angle plus noise, original §12 #15);
the label blade angle is the expert's.

The noise is larger than the original's 0.04 rad: one step of 0.04 rad moves the state 0.16 mm
off the path, so the policy never saw a state it had to steer back from and, in closed loop,
drifted into the core and ignored τ (measured on the quick set: collision-free 0.75 at τ = 0 and
clearance not ordered by τ; with 0.25, clearance grows with τ — docs/benchmarks.md).

Pure numpy, vectorized over all samples of a demo.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ninja_cli import kinematics


@dataclass(frozen=True)
class AugmentConfig:
    tolerance_range: float = 0.02  # τ ~ U[0, range], scene units
    funnel_std: float = 0.25  # σ of the direction and blade-angle noise, radians (the original: 0.04)
    samples_per_step: int = 32  # K tuples per demo step
    last_iterations: int = 50  # sample paths from the optimizer's last N iterations
    seed: int = 0
    adaptive: bool = True  # False: the non-adaptive baseline's data (τ = 0, the same funnel noise)

    def __post_init__(self) -> None:
        if not 0 <= self.tolerance_range <= 0.05:
            raise ValueError(f"tolerance range must be in [0, 0.05] scene units, got {self.tolerance_range}")
        if not 0 <= self.funnel_std <= 0.5:
            raise ValueError(f"funnel std must be in [0, 0.5] rad, got {self.funnel_std}")
        if not 1 <= self.samples_per_step <= 1024 or self.last_iterations < 1:
            raise ValueError("samples per step must be in [1, 1024] and last iterations ≥ 1")

    @property
    def effective(self) -> AugmentConfig:
        """The config as applied: the non-adaptive data has no tolerance. It keeps the funnel noise:
        the paper's Non-adaptive differs from RoboNinja only in τ ≡ 0, and without the noise it
        never learnt to steer back onto a path (0.375 / 0.50 completion against 0.75 / 0.70 for
        RoboNinja's own network run at τ ≡ 0, issue #16)."""
        if self.adaptive:
            return self
        return AugmentConfig(
            0.0, self.funnel_std, self.samples_per_step, self.last_iterations, self.seed, False
        )


@dataclass
class Tuples:
    """Training tuples of one or more demos, one row each."""

    demo: np.ndarray
    step: np.ndarray
    iteration: np.ndarray
    tolerance: np.ndarray
    pose: np.ndarray  # (N, 3)
    action: np.ndarray  # (N, 2)
    next_pose: np.ndarray  # (N, 3)

    @staticmethod
    def concatenate(parts: list[Tuples]) -> Tuples:
        return Tuples(*(np.concatenate([getattr(p, f) for p in parts]) for f in Tuples.__dataclass_fields__))


def augment_demo(
    demo: int,
    tail_starts: np.ndarray,
    tail_actions: np.ndarray,
    config: AugmentConfig,
    step_length: float = kinematics.STEP_LENGTH,
) -> Tuples:
    """K tuples for every step of one demo, from its last iterations (tail, T, 2) and starts (tail, 3)."""
    cfg = config.effective
    rng = np.random.default_rng([cfg.seed, demo])
    tail, steps = tail_actions.shape[:2]
    use = min(cfg.last_iterations, tail)
    paths = np.stack(
        [kinematics.poses_from_actions(tail_starts[j], tail_actions[j], step_length) for j in range(tail)]
    )
    k = cfg.samples_per_step
    step = np.repeat(np.arange(steps), k)
    iteration = rng.integers(tail - use, tail, len(step))
    tau = rng.uniform(0.0, cfg.tolerance_range, len(step))
    n_v = rng.normal(0.0, cfg.funnel_std, len(step)) if cfg.funnel_std > 0 else np.zeros(len(step))
    n_k = rng.normal(0.0, cfg.funnel_std, len(step)) if cfg.funnel_std > 0 else np.zeros(len(step))
    current = paths[iteration, step].copy()
    nxt = paths[iteration, step + 1].copy()
    label = tail_actions[iteration, step].copy()
    current[:, 0] -= tau
    nxt[:, 0] -= tau
    label[:, 1] += n_v
    current[:, 0] = nxt[:, 0] - step_length * np.sin(label[:, 1])
    current[:, 1] = nxt[:, 1] + step_length * np.cos(label[:, 1])
    current[:, 2] += n_k
    return Tuples(np.full(len(step), demo), step, iteration, tau, current, label, nxt)

"""The learning stages' settings: what a preset or the command line may set, range-checked here
so a bad value is one clear error before any work (`ninja_cli.presets` holds the presets' values)."""

from __future__ import annotations

from dataclasses import dataclass, field

from ninja_cli.learning.nets.training import TrainConfig
from ninja_cli.learning.rl.gym_env import EnvConfig

SHAPE_FAMILIES = ("spline3", "broad")
CONTACT_SOURCES = ("contour", "rollout")


@dataclass(frozen=True)
class EstimatorSettings:
    train: TrainConfig
    extra_cores: int = 0
    shapes: str = "spline3"  # the extra cores' family: SHAPE_FAMILIES
    core_weight: float = 1.0  # BCE weight of core pixels (`estimation.bce_loss`)
    contacts: str = "contour"  # where samples' points come from: CONTACT_SOURCES
    base_width: int = 16  # the U-Net's channels: base, doubling per level up to max_width
    max_width: int = 256  # (16 and 256: the original's network)

    def __post_init__(self) -> None:
        if not 1 <= self.base_width <= self.max_width <= 1024:
            raise ValueError(
                f"estimator widths must be 1 ≤ base ≤ max ≤ 1024, got {self.base_width}, {self.max_width}"
            )
        if not 0.1 <= self.core_weight <= 10.0:
            raise ValueError(f"core weight must be in [0.1, 10], got {self.core_weight}")
        if not 0 <= self.extra_cores <= 100_000:
            raise ValueError(f"extra cores must be in [0, 100000], got {self.extra_cores}")
        if self.contacts not in CONTACT_SOURCES:
            raise ValueError(f"contacts must be one of {', '.join(CONTACT_SOURCES)}, got {self.contacts!r}")
        if self.shapes not in SHAPE_FAMILIES:
            raise ValueError(f"shapes must be one of {', '.join(SHAPE_FAMILIES)}, got {self.shapes!r}")


@dataclass(frozen=True)
class PolicySettings:
    train: TrainConfig
    val_fraction: float = 0.1  # share of demos held out for the validation loss
    base_width: int = 16  # the encoder's channels: base, doubling per down block up to max_width
    max_width: int = 256  # (16 and 256: the original's network)

    def __post_init__(self) -> None:
        if not 0 <= self.val_fraction < 0.5:
            raise ValueError(f"validation fraction must be in [0, 0.5), got {self.val_fraction}")
        if not 1 <= self.base_width <= self.max_width <= 1024:
            raise ValueError(
                f"policy widths must be 1 ≤ base ≤ max ≤ 1024, got {self.base_width}, {self.max_width}"
            )


@dataclass(frozen=True)
class RLSettings:
    """SAC's budget and hyper-parameters (SB3's defaults where not stated) and the seeds."""

    steps: int  # environment steps per seed
    seeds: int = 1  # seeds seed, seed + 1, …; the best on the held-out cores is kept
    seed: int = 0
    held_out: int = 4  # train cores kept out of training, to pick the seed on
    learning_starts: int = 1000  # random actions first, to fill the buffer
    buffer_size: int = 100_000
    batch_size: int = 256
    learning_rate: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    train_freq: int = 1  # environment steps between gradient phases
    gradient_steps: int = 1  # gradient steps per phase: the replay ratio is their quotient
    env: EnvConfig = field(default_factory=EnvConfig)

    def __post_init__(self) -> None:
        if self.steps < 1 or self.seeds < 1 or self.held_out < 0:
            raise ValueError("RL training needs steps ≥ 1, seeds ≥ 1 and held-out cores ≥ 0")
        if self.train_freq < 1 or self.gradient_steps < 1:
            raise ValueError("RL training needs train_freq ≥ 1 and gradient_steps ≥ 1")
        if not 0 <= self.learning_starts < self.steps:
            raise ValueError(f"learning_starts must be in [0, steps), got {self.learning_starts}")

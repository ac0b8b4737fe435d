"""RoboNinja and its non-adaptive variant: a trained cutting policy behind the Method interface."""

from __future__ import annotations

import numpy as np
import torch

from ninja_cli.evaluation.methods.base import Observation
from ninja_cli.learning.policy_learning import CuttingPolicy


class PolicyMethod:
    """A `CuttingPolicy`; `adaptive` says whether the executor feeds it the tolerance schedule
    (RoboNinja) or τ ≡ 0 (the non-adaptive variant, which has a model of its own trained at τ = 0)."""

    def __init__(self, policy: CuttingPolicy, name: str, adaptive: bool) -> None:
        self.policy = policy
        self.name = name
        self.adaptive = adaptive

    def reset(self, n_episodes: int) -> None:
        """The policy is memoryless: nothing to forget."""

    def act(self, obs: Observation) -> np.ndarray:
        poses = torch.as_tensor(obs.poses, dtype=torch.float32)
        tolerance = torch.as_tensor(obs.tolerance, dtype=torch.float32)
        return self.policy.act(obs.distance, poses, tolerance).double().numpy()

"""The paper's RL baseline: a SAC policy trained in `rl.gym_env`, run by the shared executor.

It reads what it was trained on: the distance image of the estimated core, the knife image
and a tolerance image of 0 (it has no tolerance input, so the executor never raises τ for it),
and acts deterministically (the mean of SAC's squashed Gaussian).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from stable_baselines3.sac.policies import SACPolicy

from ninja_cli.config import ImageConfig, SceneConfig
from ninja_cli.errors import NinjaError
from ninja_cli.evaluation.methods.base import Observation
from ninja_cli.learning.rl.networks import ACTION_SCALE, ARCHITECTURE, build_policy, config_from, observe


class RLMethod:
    """A trained `SACPolicy` behind the Method interface; see the module docstring."""

    name = "rl"
    adaptive = False

    def __init__(self, policy: SACPolicy, image: ImageConfig, scene: SceneConfig) -> None:
        self.policy = policy
        self.policy.set_training_mode(False)
        self.image = image
        self.scene = scene
        self.resolution = policy.observation_space.shape[-1]

    @classmethod
    def from_payload(cls, payload: dict[str, Any], image: ImageConfig, scene: SceneConfig) -> RLMethod:
        """Rebuild from `models.network_payload` of a committed `rl` policy version."""
        architecture = payload["architecture"]
        if architecture.get("name") != ARCHITECTURE:
            raise NinjaError(
                f"{payload['ref']} is not an RL policy (architecture {architecture.get('name')!r})"
            )
        policy = build_policy(config_from(architecture))
        loaded = {}
        for key, ref in policy.state_dict().items():
            if key not in payload["state"]:
                raise NinjaError(f"{payload['ref']}: missing weight tensor '{key}'")
            value = torch.as_tensor(np.asarray(payload["state"][key]))
            if value.shape != ref.shape:
                raise NinjaError(
                    f"{payload['ref']}: tensor '{key}' has shape {tuple(value.shape)}, expected {tuple(ref.shape)}"
                )
            loaded[key] = value.to(ref.dtype)
        policy.load_state_dict(loaded)
        return cls(policy, image, scene)

    def reset(self, n_episodes: int) -> None:
        """The policy is memoryless: nothing to forget."""

    @torch.inference_mode()
    def act(self, obs: Observation) -> np.ndarray:
        """(B, 2) radians: the policy's deterministic action for each row, times ACTION_SCALE."""
        x = observe(obs.distance, obs.poses, self.image, self.resolution).to(self.policy.device)
        actions = self.policy.actor(x, deterministic=True)
        return actions.double().cpu().numpy() * ACTION_SCALE

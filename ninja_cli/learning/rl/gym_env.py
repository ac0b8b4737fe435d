"""The RL baseline's environment (paper §V-A, "RL"): one cutting episode at a time in the
geometric scene, on a random train core, under the executor's own collision mechanism.

- Observation: the 3-channel image our policy reads (`images.policy_input`): the distance image
  of the *estimated* core mask (the estimator run on the collision map at reset and after each
  collision, thresholded at S_thr), the knife image, and a tolerance image that is all 0, as the
  RL policy has no tolerance input. Images above `EnvConfig.max_resolution` are average-pooled
  down to it: SB3's replay buffer holds two float32 observations per transition (98 KB at
  64 px, 1.6 MB at the paper's 256), and SAC's CNN cost grows with the pixels.
- Action: (θ_k, θ_v) normalized to [−1, 1]², times `networks.ACTION_SCALE` (π/2).
- A collision puts the contact point on the collision map, and inside the same step the knife
  retracts R_dis moves back along its forward path (every one executed and counted, as in
  `closed_loop.run_episodes`); then the core is estimated again.
- Reward: ΔL_m − η·ΔL_e with η = 0.05 (the paper's). L_m is the cut mass so far
  (`episode_metrics.cut_so_far`: the cuttable flesh left of the forward path and above its end,
  over all cuttable flesh), so a retraction, which takes path back, makes it fall: the paper's
  natural collision penalty. The geometric scene has no energy: L_e is the stand-in of
  `rl.energy`, in units of a straight cut's energy, so that both terms are of order 1. The
  reward is multiplied by `reward_scale`, a hyper-parameter of SAC (the SAC paper tunes it per
  task): it sets the reward against SAC's entropy bonus without changing which path is best. At
  quick, one seed each, 10 raised the held-out cut mass from 0.26 to 0.37 over 1.
- terminated: the tip reached the board, the collision after `max_collisions`, or a move whose
  stand-in energy exceeds the executor's limit (3.0; the stand-in is capped there in the reward):
  the executor's three end causes, so jitter that would fail an MPM evaluation fails here too
  (without this rule, SAC trained to 24 000 steps rotated the blade abruptly and every one of its
  MPM episodes failed on energy); truncated: `max_moves` executed moves (retractions included),
  as the executor counts them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import shapely
import torch

from ninja_cli import images, kinematics
from ninja_cli.config import ImageConfig, SceneConfig, check_core_threshold
from ninja_cli.evaluation.closed_loop import EstimateFn, LoopConfig
from ninja_cli.evaluation.envs.geometric import blade_contacts, start_poses
from ninja_cli.evaluation.episode_metrics import cut_so_far
from ninja_cli.learning.rl.energy import EnergyModel
from ninja_cli.learning.rl.networks import (
    ACTION_SCALE,
    action_space,
    observation_space,
    observe,
    resolution_for,
)
from ninja_cli.objectives import cuttable_region

_LOOP = LoopConfig()


@dataclass(frozen=True)
class EnvConfig:
    """The episode's rules: the executor's (`closed_loop.LoopConfig`) and the reward's weight."""

    threshold: float = _LOOP.threshold  # S_thr
    retract_steps: int = _LOOP.retract_steps  # R_dis
    max_collisions: int = _LOOP.max_collisions
    energy_limit: float = _LOOP.energy_limit
    max_moves: int = 200  # below the executor's 300: straight down takes 48, a demo ~60
    energy_weight: float = 0.05  # η, the paper's grid-search optimum
    max_resolution: int = 64  # observations larger than this are average-pooled down to it
    reward_scale: float = 10.0  # SAC's reward scale (see the module docstring)

    def __post_init__(self) -> None:
        check_core_threshold(self.threshold)
        if self.retract_steps < 0 or self.max_collisions < 0 or self.max_moves < 1:
            raise ValueError("retract_steps and max_collisions must be ≥ 0, max_moves ≥ 1")
        if self.max_resolution < 8:
            raise ValueError(f"max_resolution must be ≥ 8, got {self.max_resolution!r}")
        if self.reward_scale <= 0:
            raise ValueError(f"reward scale must be > 0, got {self.reward_scale!r}")
        if self.energy_weight < 0:
            raise ValueError(f"energy weight must be ≥ 0, got {self.energy_weight!r}")


class CuttingEnv(gym.Env):
    """One episode on one of `contours` (a random one at each reset); see the module docstring.

    `reset(options={"core": i})` picks core i instead. `info` carries the core, the cut mass and
    energy so far, the collisions, the executed moves and, at the end, the outcome (the
    executor's names: complete, collisions, energy, step_cap).
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's class attribute)

    def __init__(
        self,
        contours: Sequence[np.ndarray],
        estimate: EstimateFn,
        image: ImageConfig,
        scene: SceneConfig,
        config: EnvConfig = EnvConfig(),
        energy: EnergyModel | None = None,
    ) -> None:
        if not contours:
            raise ValueError("the RL environment needs at least one core")
        self.contours = [np.asarray(c, np.float64) for c in contours]
        self.cores = np.array([shapely.Polygon(c) for c in self.contours], dtype=object)
        self.regions = [cuttable_region(c, scene) for c in self.contours]  # 0.6 ms a step otherwise
        self.estimate = estimate
        self.image, self.scene, self.config = image, scene, config
        self.energy = energy or EnergyModel()
        self.resolution = resolution_for(image, config.max_resolution)
        self.observation_space = observation_space(self.resolution)
        self.action_space = action_space()
        self._energy_unit = self.energy.straight_cut(scene)
        self._prior: torch.Tensor | None = None  # the estimate without contacts, the same for every core
        self._core = 0
        self._path: list[np.ndarray] = []
        self._contacts: list[np.ndarray] = []
        self._distance = torch.zeros(image.resolution, image.resolution)
        self._collisions = self._moves = 0
        self._cut = self._energy = 0.0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        core = (options or {}).get("core")
        self._core = int(self.np_random.integers(len(self.contours))) if core is None else int(core)
        self._path = [start_poses(self.scene, 1)[0]]
        self._contacts = []
        self._collisions = self._moves = 0
        self._cut = self._energy = 0.0
        if self._prior is None:
            self._prior = self._distance_of([np.zeros((0, 2))])
        self._distance = self._prior
        return self._observation(), self._info("")

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        angles = np.clip(np.asarray(action, np.float64).reshape(2), -1.0, 1.0) * ACTION_SCALE
        pose = self._path[-1]
        target = kinematics.step(pose[None], angles[None], self.scene.step_length)[0]
        hit, contact = blade_contacts(
            pose[None], target[None], self.cores[self._core : self._core + 1], self.scene
        )
        cut_before, energy_before = self._cut, self._energy
        energy = self.energy.uncapped(pose, target, self.scene)
        burnt = energy > self.config.energy_limit
        self._execute(target, min(energy, self.energy.cap))  # `EnergyModel.move`, computed once
        outcome = ""
        if burnt:
            outcome = "energy"
        elif hit[0]:
            self._collisions += 1
            self._contacts.append(contact[0])
            if self._collisions > self.config.max_collisions:
                outcome = "collisions"
            else:
                self._retract()
                self._distance = self._distance_of([np.array(self._contacts)])
        elif target[1] <= self.scene.meat_lower[1]:
            outcome = "complete"
        terminated = bool(outcome)
        truncated = not terminated and self._moves >= self.config.max_moves
        if truncated:
            outcome = "step_cap"
        core = self.contours[self._core]
        self._cut = cut_so_far(np.stack(self._path), core, self.scene, self.regions[self._core])
        reward = (self._cut - cut_before) - self.config.energy_weight * (self._energy - energy_before)
        return (
            self._observation(),
            self.config.reward_scale * reward,
            terminated,
            truncated,
            self._info(outcome),
        )

    def _execute(self, target: np.ndarray, energy: float) -> None:
        """One forward move to `target`: it joins the path and costs `energy` (its `EnergyModel.move`)."""
        self._energy += energy / self._energy_unit
        self._path.append(target)
        self._moves += 1

    def _retract(self) -> None:
        """Back along the forward path, R_dis moves or to the start, stopping at the step cap."""
        for _ in range(min(self.config.retract_steps, len(self._path) - 1)):
            if self._moves >= self.config.max_moves:
                return
            self._energy += self.energy.move(self._path[-1], self._path[-2], self.scene) / self._energy_unit
            self._path.pop()
            self._moves += 1

    def _distance_of(self, contacts: list[np.ndarray]) -> torch.Tensor:
        mask = self.estimate(contacts, self.config.threshold)[0]
        return torch.as_tensor(images.distance_image(mask))

    def _observation(self) -> np.ndarray:
        return observe(self._distance[None], self._path[-1][None], self.image, self.resolution)[0].numpy()

    def _info(self, outcome: str) -> dict[str, Any]:
        return {
            "core": self._core,
            "cut_mass": self._cut,
            "energy": self._energy,
            "collisions": self._collisions,
            "moves": self._moves,
            "outcome": outcome,
        }

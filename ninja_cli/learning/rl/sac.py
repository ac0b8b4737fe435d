"""SB3's SAC with a leaner gradient step: the same losses in the same order, less work per step.

The RL baseline's time is its gradient steps (one per environment step, ~85% of the stage on one
CPU thread), and at batch 64 and 32 px a step is a few dozen small operations. `LeanSAC.train`
computes what `stable_baselines3.SAC.train` computes (squashed Gaussian actor, learned entropy
coefficient, twin critics, Polyak-averaged targets) and skips what it throws away:
- the actor loss reads the updated critic's features under `no_grad`: SB3 runs the critic's CNN
  forward and backward there and discards the critic gradients it made (`zero_grad` clears them
  before the next critic step), so the actor's gradient is the same;
- the actor loss back-propagates only into the actor (`backward(inputs=…)`);
- Polyak averaging is one `torch._foreach_lerp_` over the critic's parameters;
- Adam is the fused CPU kernel and the networks and replay batches are channels-last, the
  replay images stored pixel-major so a batch needs no transpose (`PixelMajorBuffer`);
- the losses reach the logger once per `train` call, not as a float per step;
- the policy's train/eval mode is not switched where no layer depends on it (SB3 walks
  every module twice an environment step to do so).
Measured on one AVX2 thread (`python benchmarks/sac_step.py`, batch 64), a step costs 0.76× SB3's
(docs/benchmarks.md, session 12). The random draws happen in SB3's order, so from the same state
both make the same updates to float rounding (`tests/test_lean_sac.py`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from torch.nn import functional as F

CHANNELS_LAST = torch.channels_last
MODE_DEPENDENT = (torch.nn.modules.batchnorm._NormBase, torch.nn.modules.dropout._DropoutNd)  # train ≠ eval
UPDATE = "lean-1"  # recorded in params: a policy trained by another update is not reused as this one


class LeanSAC(SAC):
    """`SAC` whose `train` is the lean step of the module docstring; everything else is SB3's."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        policy_kwargs = dict(kwargs.pop("policy_kwargs", None) or {})
        policy_kwargs["optimizer_kwargs"] = {"fused": True} | policy_kwargs.get("optimizer_kwargs", {})
        kwargs.setdefault("replay_buffer_class", PixelMajorBuffer)
        super().__init__(*args, policy_kwargs=policy_kwargs, **kwargs)
        lean = not (self.use_sde or self.batch_norm_stats or self.policy.share_features_extractor)
        if not lean or self.ent_coef_optimizer is None:
            raise ValueError(
                "LeanSAC covers SAC without gSDE or BatchNorm, with its own encoders and a learned entropy coefficient"
            )
        if self.tensorboard_log is None:
            # SB3's default logger makes an empty folder, $TMPDIR/SB3-<time>, at every `learn`
            self.set_logger(Logger(folder=None, output_formats=[]))

    def _setup_model(self) -> None:
        super()._setup_model()
        self.policy.to(memory_format=CHANNELS_LAST)
        if not any(isinstance(m, MODE_DEPENDENT) for m in self.policy.modules()):
            # SB3 switches the policy's mode before every action and every `train`: a walk over
            # all its modules (~0.2 ms each time, 48 000 times in the quick preset, ~10 s) that
            # changes nothing when no layer behaves differently in training
            self.policy.set_training_mode = _keep_mode  # type: ignore[method-assign]

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        actor, critic, target = self.actor, self.critic, self.critic_target
        assert self.replay_buffer is not None and self.ent_coef_optimizer is not None
        self._update_learning_rate([actor.optimizer, critic.optimizer, self.ent_coef_optimizer])
        actor_params = list(actor.parameters())
        critic_params, target_params = list(critic.parameters()), list(target.parameters())
        losses: dict[str, list[torch.Tensor]] = {
            "ent_coef": [],
            "ent_coef_loss": [],
            "critic": [],
            "actor": [],
        }
        for gradient_step in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            obs = data.observations.contiguous(memory_format=CHANNELS_LAST)
            next_obs = data.next_observations.contiguous(memory_format=CHANNELS_LAST)
            discounts = data.discounts if data.discounts is not None else self.gamma

            actions_pi, log_prob = actor.action_log_prob(obs)
            log_prob = log_prob.reshape(-1, 1)
            ent_coef = torch.exp(self.log_ent_coef.detach())
            ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
            self.ent_coef_optimizer.zero_grad()
            ent_coef_loss.backward()
            self.ent_coef_optimizer.step()

            with torch.no_grad():
                next_actions, next_log_prob = actor.action_log_prob(next_obs)
                next_q = torch.cat(target(next_obs, next_actions), dim=1).min(dim=1, keepdim=True).values
                next_q = next_q - ent_coef * next_log_prob.reshape(-1, 1)
                target_q = data.rewards + (1 - data.dones) * discounts * next_q

            critic_loss = 0.5 * sum(F.mse_loss(q, target_q) for q in critic(obs, data.actions))
            assert isinstance(critic_loss, torch.Tensor)
            critic.optimizer.zero_grad()
            critic_loss.backward()
            critic.optimizer.step()

            with torch.no_grad():
                features = critic.extract_features(obs, critic.features_extractor)
            q_input = torch.cat([features, actions_pi], dim=1)
            min_q_pi = (
                torch.cat([q(q_input) for q in critic.q_networks], dim=1).min(dim=1, keepdim=True).values
            )
            actor_loss = (ent_coef * log_prob - min_q_pi).mean()
            actor.optimizer.zero_grad()
            actor_loss.backward(inputs=actor_params)
            actor.optimizer.step()

            if gradient_step % self.target_update_interval == 0:
                with torch.no_grad():
                    torch._foreach_lerp_(target_params, critic_params, self.tau)
            for key, value in zip(losses, (ent_coef, ent_coef_loss, critic_loss, actor_loss), strict=True):
                losses[key].append(value.detach().reshape(()))
        self._n_updates += gradient_steps
        means = {key: float(torch.stack(values).mean()) for key, values in losses.items()}
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", means["ent_coef"])
        self.logger.record("train/actor_loss", means["actor"])
        self.logger.record("train/critic_loss", means["critic"])
        self.logger.record("train/ent_coef_loss", means["ent_coef_loss"])


def _keep_mode(mode: bool) -> None:
    """`set_training_mode` of a policy without mode-dependent layers: nothing to switch."""


class PixelMajorBuffer(ReplayBuffer):
    """SB3's replay buffer holding the image observations pixel-major, (N, envs, H, W, C).

    A sampled batch is then already in the networks' channels-last layout (a view), not a
    channel-major copy that `contiguous(channels_last)` transposes again: at 3 channels that
    transpose was most of the copying in a step. `observations` and `next_observations` stay
    SB3's (N, envs, C, H, W) shape as views of the same memory, so `add` and the checkpoints
    read and write them as before; the draws and the values sampled are SB3's."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if self.optimize_memory_usage or len(self.obs_shape) != 3:
            raise ValueError("PixelMajorBuffer holds (C, H, W) images, without optimize_memory_usage")
        c, h, w = self.obs_shape
        self._pixels = [
            np.zeros((self.buffer_size, self.n_envs, h, w, c), self.observations.dtype) for _ in range(2)
        ]
        self.observations, self.next_observations = (p.transpose(0, 1, 4, 2, 3) for p in self._pixels)

    def _get_samples(self, batch_inds: np.ndarray, env: Any = None) -> ReplayBufferSamples:
        if env is not None:  # VecNormalize normalizes channel-major arrays
            return super()._get_samples(batch_inds, env)
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        obs, next_obs = (
            torch.from_numpy(p[batch_inds, env_indices]).permute(0, 3, 1, 2).to(self.device)
            for p in self._pixels
        )
        rest = (
            self.actions[batch_inds, env_indices, :],
            (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(
                -1, 1
            ),
            self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env),
        )
        actions, dones, rewards = map(self.to_torch, rest)
        return ReplayBufferSamples(obs, actions, next_obs, dones, rewards)


def plain_state(policy: torch.nn.Module) -> dict[str, np.ndarray]:
    """The policy's tensors as contiguous float arrays: channels-last weights stored and exported
    in the usual (out, in, h, w) layout."""
    return {name: t.detach().cpu().contiguous().numpy() for name, t in policy.state_dict().items()}

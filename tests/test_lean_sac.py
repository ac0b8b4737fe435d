"""`LeanSAC.train` makes SB3's SAC updates (issue #15's RL lever): from the same state and the
same random draws, both move every network the same way to float rounding, and a lean policy
stores and loads as an SB3 one does."""

from __future__ import annotations

import tempfile

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import Logger
from stable_baselines3.sac.policies import SACPolicy

from ninja_cli.learning.rl.networks import (
    SACNetConfig,
    action_space,
    build_policy,
    observation_space,
    policy_kwargs,
)
from ninja_cli.learning.rl.sac import LeanSAC, PixelMajorBuffer, plain_state

RESOLUTION = 16


class RandomImages(gym.Env):
    """Observations and rewards of the cutting env's shapes, drawn from the env's own RNG."""

    def __init__(self) -> None:
        self.observation_space = observation_space(RESOLUTION)
        self.action_space = action_space()

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        reward = float(self.np_random.normal() - np.abs(action).sum())
        return self.observation_space.sample(), reward, bool(self.np_random.random() < 0.1), False, {}


def _model(cls: type[SAC]) -> SAC:
    env = RandomImages()
    env.observation_space.seed(0)
    return cls(
        SACPolicy,
        env,
        buffer_size=200,
        learning_starts=100,
        batch_size=16,
        policy_kwargs=policy_kwargs(SACNetConfig(resolution=RESOLUTION)),
        seed=0,
        device="cpu",
    )


def _moved(model: SAC, steps: int) -> dict[str, torch.Tensor]:
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    np.random.seed(1)  # the replay buffer's batch indices
    torch.manual_seed(1)  # the actor's Gaussian draws
    model.train(gradient_steps=steps, batch_size=16)
    return {k: v - before[k] for k, v in model.policy.state_dict().items()} | {
        "log_ent_coef": model.log_ent_coef.detach().clone()
    }


def test_lean_updates_equal_sb3s_to_rounding() -> None:
    sb3, lean = _model(SAC), _model(LeanSAC)
    sb3.set_logger(Logger(folder=None, output_formats=[]))  # no SB3-<time> folder in $TMPDIR
    for m in (sb3, lean):
        m.learn(100)  # random actions only: fills the buffer, no update yet
    np.testing.assert_array_equal(sb3.replay_buffer.observations, lean.replay_buffer.observations)
    assert torch.equal(sb3.policy.actor.mu.weight, lean.policy.actor.mu.weight)
    a, b = _moved(sb3, 5), _moved(lean, 5)
    assert a.keys() == b.keys()
    for name in a:
        step = a[name].norm()
        assert step > 0, f"{name} did not move"
        # a target moves by τ·(critic − target): rounding the sum costs more of that small step
        tolerance = 5e-3 if name.startswith("critic_target") else 1e-4
        assert (a[name] - b[name]).norm() <= tolerance * step, name


def test_lean_checks_what_it_covers() -> None:
    with pytest.raises(ValueError, match="learned entropy coefficient"):
        LeanSAC(
            SACPolicy, RandomImages(), ent_coef=0.1, policy_kwargs=policy_kwargs(SACNetConfig(resolution=16))
        )


def test_a_lean_policy_stores_in_the_plain_layout_and_loads_into_sb3s() -> None:
    lean = _model(LeanSAC)
    conv = lean.policy.actor.features_extractor.net[0].weight
    assert conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous()
    arrays = plain_state(lean.policy)
    assert all(a.flags.c_contiguous for a in arrays.values())
    plain = build_policy(SACNetConfig(resolution=RESOLUTION))
    plain.load_state_dict({k: torch.from_numpy(v) for k, v in arrays.items()})
    obs = torch.as_tensor(np.stack([RandomImages().observation_space.sample() for _ in range(4)]))
    with torch.no_grad():
        torch.testing.assert_close(
            plain.actor(obs, deterministic=True), lean.policy.actor(obs, deterministic=True)
        )


def test_the_pixel_major_buffer_samples_sb3s_batches_channels_last() -> None:
    env = RandomImages()
    env.observation_space.seed(0)
    space, actions = env.observation_space, env.action_space
    buffers = [cls(50, space, actions, device="cpu") for cls in (ReplayBuffer, PixelMajorBuffer)]
    rng = np.random.default_rng(0)
    for _ in range(60):  # wraps around
        obs, nxt = space.sample()[None], space.sample()[None]
        act, rew, done = rng.uniform(-1, 1, (1, 2)), rng.normal(size=1), rng.random(1) < 0.2
        for buffer in buffers:
            buffer.add(obs, nxt, act, rew, done, [{}])
    reference, pixel_major = buffers
    np.testing.assert_array_equal(reference.observations, pixel_major.observations)  # checkpoints
    np.random.seed(3)
    a = reference.sample(16)
    np.random.seed(3)
    b = pixel_major.sample(16)
    for name in ("observations", "actions", "next_observations", "dones", "rewards"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert b.observations.is_contiguous(memory_format=torch.channels_last)
    assert b.next_observations.is_contiguous(memory_format=torch.channels_last)


def test_lean_sac_learns_the_same_weights_from_either_buffer() -> None:
    models = []
    for cls in (ReplayBuffer, PixelMajorBuffer):
        env = RandomImages()
        env.observation_space.seed(0)
        model = LeanSAC(
            SACPolicy,
            env,
            buffer_size=200,
            learning_starts=100,
            batch_size=16,
            replay_buffer_class=cls,
            policy_kwargs=policy_kwargs(SACNetConfig(resolution=RESOLUTION)),
            seed=0,
            device="cpu",
        )
        assert type(model.replay_buffer) is cls
        model.learn(130)
        models.append(model.policy.state_dict())
    for name, tensor in models[0].items():
        assert torch.equal(tensor, models[1][name]), name


def test_the_policy_mode_is_not_switched_where_no_layer_depends_on_it() -> None:
    """SB3 walks every module to switch the mode before each action and each `train`; LeanSAC
    skips it for our networks (no BatchNorm or Dropout), and what it learns is unchanged: a
    model that does switch learns the same weights to the bit."""
    learnt = []
    for switch in (False, True):
        model = _model(LeanSAC)  # seeds numpy and torch again
        model.policy.train(True)
        if switch:
            del model.policy.set_training_mode  # back to SB3's method
        model.policy.set_training_mode(False)
        assert model.policy.training is not switch
        model.learn(130)
        learnt.append(model.policy.state_dict())
    for name, value in learnt[0].items():
        assert torch.equal(value, learnt[1][name]), name


def test_learning_leaves_no_log_folder_behind(tmp_path, monkeypatch) -> None:
    """SB3's default logger makes an empty $TMPDIR/SB3-<time> at every `learn` (90 had piled
    up on the development machine); LeanSAC without TensorBoard logs to memory only."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    for cls, leaves in ((SAC, 1), (LeanSAC, 0)):
        for folder in tmp_path.iterdir():
            folder.rmdir()
        _model(cls).learn(110)
        assert len(list(tmp_path.iterdir())) == leaves, cls.__name__

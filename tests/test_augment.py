"""Tolerance and funnel augmentation: geometry and noise statistics (paper §III-C)."""

from __future__ import annotations

import numpy as np
import pytest

from ninja_cli import kinematics
from ninja_cli.learning.augment import AugmentConfig, augment_demo

STEP = kinematics.STEP_LENGTH


def _tail(iterations: int = 5, steps: int = 60, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    actions = np.stack(
        [
            np.stack([rng.uniform(-0.3, 0.3, steps), rng.uniform(-0.6, 0.6, steps)], 1)
            for _ in range(iterations)
        ]
    )
    starts = np.stack([[0.48 + 0.001 * j, 0.215, 0.0] for j in range(iterations)])
    return starts, actions


def test_samples_shift_away_from_the_core_and_land_on_the_shifted_expert_pose() -> None:
    starts, actions = _tail()
    cfg = AugmentConfig(samples_per_step=16, last_iterations=3)
    t = augment_demo(0, starts, actions, cfg)
    paths = np.stack([kinematics.poses_from_actions(starts[j], actions[j]) for j in range(len(starts))])
    expert_next = paths[t.iteration, t.step + 1]
    assert (t.iteration >= 2).all()  # only the last 3 of 5 iterations
    assert (t.tolerance >= 0).all() and (t.tolerance <= cfg.tolerance_range).all()
    # the next pose is the expert's, moved by τ towards −x (away from the core), y and θ kept
    assert np.allclose(t.next_pose[:, 0], expert_next[:, 0] - t.tolerance)
    assert np.allclose(t.next_pose[:, 1:], expert_next[:, 1:])
    # the current pose is recomputed backwards: the label action takes it exactly there
    stepped = t.pose[:, :2] + STEP * np.stack([np.sin(t.action[:, 1]), -np.cos(t.action[:, 1])], 1)
    assert np.allclose(stepped, t.next_pose[:, :2], atol=1e-12)
    # the label blade angle is the expert's; the current blade angle is the expert's current one + noise
    assert np.allclose(t.action[:, 0], actions[t.iteration, t.step, 0])
    assert np.allclose(t.next_pose[:, 2], t.action[:, 0])


def test_funnel_noise_has_the_configured_spread() -> None:
    starts, actions = _tail()
    cfg = AugmentConfig(samples_per_step=400, funnel_std=0.04)
    t = augment_demo(3, starts, actions, cfg)
    paths = np.stack([kinematics.poses_from_actions(starts[j], actions[j]) for j in range(len(starts))])
    n_v = t.action[:, 1] - actions[t.iteration, t.step, 1]
    n_k = t.pose[:, 2] - paths[t.iteration, t.step, 2]
    for noise in (n_v, n_k):
        assert abs(noise.mean()) < 0.002 and noise.std() == pytest.approx(0.04, rel=0.03)
    assert np.corrcoef(n_v, n_k)[0, 1] == pytest.approx(0.0, abs=0.02)
    assert t.tolerance.mean() == pytest.approx(0.01, rel=0.03)  # U[0, 0.02]


def test_non_adaptive_data_has_no_tolerance_and_the_same_noise() -> None:
    """The paper's Non-adaptive differs only in τ ≡ 0: the same funnel noise, the same draws."""
    starts, actions = _tail()
    cfg = AugmentConfig(samples_per_step=400)
    t = augment_demo(0, starts, actions, AugmentConfig(adaptive=False, samples_per_step=400))
    paths = np.stack([kinematics.poses_from_actions(starts[j], actions[j]) for j in range(len(starts))])
    assert (t.tolerance == 0).all()
    n_k = t.pose[:, 2] - paths[t.iteration, t.step, 2]
    assert n_k.std() == pytest.approx(cfg.funnel_std, rel=0.05)
    # with τ = 0 the label action still takes the (noisy) state exactly onto the expert's next pose
    stepped = t.pose[:, :2] + STEP * np.stack([np.sin(t.action[:, 1]), -np.cos(t.action[:, 1])], 1)
    assert np.allclose(stepped, paths[t.iteration, t.step + 1, :2], atol=1e-12)


def test_same_seed_same_tuples_and_demos_draw_independently() -> None:
    starts, actions = _tail()
    cfg = AugmentConfig(samples_per_step=4)
    a, b = augment_demo(1, starts, actions, cfg), augment_demo(1, starts, actions, cfg)
    assert np.array_equal(a.pose, b.pose) and np.array_equal(a.tolerance, b.tolerance)
    assert not np.array_equal(a.tolerance, augment_demo(2, starts, actions, cfg).tolerance)

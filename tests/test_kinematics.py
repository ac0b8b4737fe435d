"""Knife kinematics: exact step length, inverse dynamics, numpy/torch agreement."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ninja_cli import kinematics
from ninja_cli.kinematics import KnifePose


@given(travel_rad=st.floats(-1.5, 1.5), step=st.floats(1e-4, 1e-2))
def test_advance_moves_exactly_one_step(travel_rad: float, step: float) -> None:
    start = KnifePose(x=0.5, y=0.2, blade_rad=0.0)
    end = kinematics.advance(start, travel_rad=travel_rad, step_length=step)
    assert math.hypot(end.x - start.x, end.y - start.y) == pytest.approx(step)


def test_zero_travel_is_straight_down_and_positive_moves_right() -> None:
    start = KnifePose(0.5, 0.2)
    down = kinematics.advance(start, travel_rad=0.0)
    right = kinematics.advance(start, travel_rad=0.3)
    assert (down.x, down.y) == pytest.approx((0.5, 0.2 - kinematics.STEP_LENGTH))
    assert right.x > 0.5 and right.y < 0.2


@settings(deadline=None, max_examples=50)
@given(st.lists(st.tuples(st.floats(-1.2, 1.2), st.floats(-1.5, 1.5)), min_size=1, max_size=30))
def test_inverse_dynamics_recovers_the_actions(actions: list[tuple[float, float]]) -> None:
    a = np.array(actions)
    poses = kinematics.poses_from_actions(np.array([0.48, 0.21, 0.1]), a)
    assert np.allclose(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1), kinematics.STEP_LENGTH)
    assert np.allclose(kinematics.actions_from_poses(poses), a, atol=1e-9)


def test_numpy_and_torch_agree() -> None:
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, (12, 2))
    start = np.array([0.485, 0.215, 0.0])
    p_np = kinematics.poses_from_actions(start, a)
    p_t = kinematics.poses_from_actions(torch.tensor(start), torch.tensor(a))
    assert np.allclose(p_np, p_t.numpy())
    assert np.allclose(kinematics.blade_points(p_np), kinematics.blade_points(p_t).numpy())
    assert np.allclose(kinematics.substep_poses(p_np, 7), kinematics.substep_poses(p_t, 7).numpy())


def test_blade_points_run_from_tip_to_spine() -> None:
    pose = np.array([[0.5, 0.1, 0.0], [0.5, 0.1, math.pi / 2]])
    pts = kinematics.blade_points(pose, n_points=5)
    assert pts.shape == (2, 5, 2)
    assert np.allclose(pts[0, 0], [0.5, 0.1]) and np.allclose(
        pts[0, -1], [0.5, 0.1 + kinematics.BLADE_HEIGHT]
    )
    assert np.allclose(pts[1, -1], [0.5 - kinematics.BLADE_HEIGHT, 0.1])  # θ = 90°: spine to the left


def test_substeps_split_each_action_evenly() -> None:
    poses = kinematics.poses_from_actions(np.array([0.5, 0.2, 0.0]), np.array([[0.4, 0.0], [0.0, 0.5]]))
    sub = kinematics.substep_poses(poses, 4)
    assert sub.shape == (9, 3)
    assert np.allclose(sub[::4], poses)
    assert np.allclose(sub[2], 0.5 * (poses[0] + poses[1]))

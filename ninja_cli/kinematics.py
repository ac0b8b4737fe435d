"""Knife kinematics shared by the simulator, objectives, policies and the robot.

Units: lengths in scene units, angles in radians, one convention everywhere (the original
scaled its actions by 1.57 twice; here an action *is* the angle).

- Pose (x, y, θ): the blade tip at (x, y); θ the blade angle about z. θ = 0 holds the blade
  vertical, spine straight above the tip; the tip-to-spine direction is (−sin θ, cos θ).
- Action (θ_k, θ_v): the new blade angle θ_k and the travel direction θ_v. One action moves
  the tip exactly `step_length`: δp = step·(sin θ_v, −cos θ_v), so θ_v = 0 cuts straight
  down and θ_v > 0 moves towards +x (towards the core's back wall).

Every function takes numpy arrays or torch tensors and returns the same kind, so the
differentiable objectives and the numpy environments use one copy of the maths.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ninja_cli.config import SceneConfig

STEP_LENGTH = 0.004  # scene units per action (= 2 mm at 0.5 m per unit)
BLADE_HEIGHT = 0.042  # tip to spine


def _is_torch(a: Any) -> bool:
    return type(a).__module__.startswith("torch")


def _ops(a: Any) -> Any:
    if _is_torch(a):
        import torch

        return torch
    return np


@dataclass(frozen=True)
class KnifePose:
    """One pose, for code that handles a single knife rather than arrays of them."""

    x: float
    y: float
    blade_rad: float = 0.0


def advance(
    start: KnifePose, *, blade_rad: float = 0.0, travel_rad: float, step_length: float = STEP_LENGTH
) -> KnifePose:
    """The pose after one action from `start`."""
    return KnifePose(
        start.x + step_length * float(np.sin(travel_rad)),
        start.y - step_length * float(np.cos(travel_rad)),
        blade_rad,
    )


def start_pose(scene: SceneConfig) -> np.ndarray:
    """(3,) the pose every cut starts from: the scene's knife start, blade vertical."""
    return np.array([*scene.knife_start, 0.0])


def step(poses: Any, actions: Any, step_length: float = STEP_LENGTH) -> Any:
    """Poses (B, 3) after one action (θ_k, θ_v) each from poses (B, 3): the tip travels exactly
    `step_length`, the blade turns to θ_k."""
    xp = _ops(poses)
    travel = actions[:, 1]
    return xp.stack(
        [
            poses[:, 0] + step_length * xp.sin(travel),
            poses[:, 1] - step_length * xp.cos(travel),
            actions[:, 0],
        ],
        1,
    )


def poses_from_actions(start: Any, actions: Any, step_length: float = STEP_LENGTH) -> Any:
    """Poses (T + 1, 3) visited by actions (T, 2) = (θ_k, θ_v) from start (3,) = (x, y, θ)."""
    xp = _ops(actions)
    travel = actions[:, 1]
    dxy = xp.stack([xp.sin(travel), -xp.cos(travel)], -1) * step_length
    xy = start[None, :2] + xp.cumsum(dxy, 0)
    body = xp.concatenate([xy, actions[:, :1]], -1)
    return xp.concatenate([start[None, :], body], 0)


def actions_from_poses(poses: Any, step_length: float = STEP_LENGTH) -> Any:
    """Inverse dynamics: the actions (T, 2) that move through poses (T + 1, 3).

    Consecutive poses must be `step_length` apart; retraction (moving up) gives |θ_v| > π/2.
    """
    xp = _ops(poses)
    d = poses[1:, :2] - poses[:-1, :2]
    travel = xp.arctan2(d[:, 0], -d[:, 1]) if xp is np else xp.atan2(d[:, 0], -d[:, 1])
    return xp.stack([poses[1:, 2], travel], -1)


def blade_points(poses: Any, n_points: int = 5, blade_height: float = BLADE_HEIGHT) -> Any:
    """Points (…, n_points, 2) spread evenly from tip (k = 0) to spine (k = n − 1) of each pose."""
    xp = _ops(poses)
    if xp is np:
        frac = np.linspace(0.0, 1.0, n_points)
    else:
        frac = xp.linspace(0.0, 1.0, n_points, dtype=poses.dtype, device=poses.device)
    theta = poses[..., 2:3]
    direction = xp.concatenate([-xp.sin(theta), xp.cos(theta)], -1)
    return poses[..., None, :2] + blade_height * frac[:, None] * direction[..., None, :]


def substep_poses(poses: Any, substeps: int) -> Any:
    """Poses at every substep (T·n + 1, 3): each action's motion split evenly over n substeps."""
    xp = _ops(poses)
    if xp is np:
        t = np.arange(substeps) / substeps
    else:
        t = xp.arange(substeps, dtype=poses.dtype, device=poses.device) / substeps
    start, end = poses[:-1], poses[1:]
    inner = start[:, None, :] + t[None, :, None] * (end - start)[:, None, :]
    return xp.concatenate([inner.reshape(-1, 3), poses[-1:]], 0)

"""Kinematic rollouts of a cutting policy against a known core: no physics, no retractions.

Used to validate a trained policy (does it follow the core at each tolerance, and does it stay
out of it?). Collision is judged for the whole blade, not just the tip (the original checked
the tip only, original §12 #12): a move collides when the region the blade sweeps between two
poses (the convex hull of the two blade segments) meets the core.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import shapely
import torch

from ninja_cli import kinematics
from ninja_cli.config import SceneConfig
from ninja_cli.evaluation.envs.geometric import blade_lines, swept_regions

ActFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]  # (dist, poses, τ) → actions


def rollout(
    act: ActFn,
    distance: torch.Tensor,
    tolerance: torch.Tensor,
    scene: SceneConfig,
    max_steps: int = 60,
) -> tuple[np.ndarray, np.ndarray]:
    """Poses (B, max_steps + 1, 3) from the scene's start pose and the steps each scene took.

    A scene stops when its tip reaches the board; its later poses repeat the last one.
    """
    batch = distance.shape[0]
    pose = torch.as_tensor(kinematics.start_pose(scene), dtype=torch.float64).repeat(batch, 1)
    poses = [pose.numpy().copy()]
    steps = np.full(batch, max_steps)
    done = torch.zeros(batch, dtype=torch.bool)
    for t in range(max_steps):
        action = act(distance, pose.float(), tolerance).double()
        moved = kinematics.step(pose, action, scene.step_length)
        pose = torch.where(done[:, None], pose, moved)
        poses.append(pose.numpy().copy())
        finished = ~done & (pose[:, 1] <= scene.meat_lower[1])
        steps[finished.numpy()] = t + 1
        done |= finished
        if bool(done.all()):
            break
    out = np.stack(poses, 1)
    if out.shape[1] < max_steps + 1:
        out = np.concatenate([out, np.repeat(out[:, -1:], max_steps + 1 - out.shape[1], 1)], 1)
    return out, steps


def swept_collisions(poses: np.ndarray, contour: np.ndarray, scene: SceneConfig) -> np.ndarray:
    """(T,) bool: whether the blade meets the core while moving from pose t to pose t + 1."""
    poses = np.asarray(poses)
    return shapely.intersects(swept_regions(poses[:-1], poses[1:], scene), shapely.Polygon(contour))


def clearance(poses: np.ndarray, contour: np.ndarray, scene: SceneConfig) -> float:
    """The smallest distance between any pose's blade and the core (0 when they meet), scene units."""
    return float(shapely.distance(blade_lines(np.asarray(poses), scene), shapely.Polygon(contour)).min())

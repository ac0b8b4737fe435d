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
    pose = torch.tensor([*scene.knife_start, 0.0], dtype=torch.float64).repeat(batch, 1)
    poses = [pose.numpy().copy()]
    steps = np.full(batch, max_steps)
    done = torch.zeros(batch, dtype=torch.bool)
    for t in range(max_steps):
        action = act(distance, pose.float(), tolerance).double()
        travel = action[:, 1]
        moved = torch.stack(
            [
                pose[:, 0] + scene.step_length * torch.sin(travel),
                pose[:, 1] - scene.step_length * torch.cos(travel),
                action[:, 0],
            ],
            1,
        )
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


def blade_segments(poses: np.ndarray, scene: SceneConfig) -> np.ndarray:
    """(T, 2, 2) tip and spine of every pose (T, 3)."""
    ends = kinematics.blade_points(np.asarray(poses), 2, scene.blade_height)
    return ends


def swept_collisions(poses: np.ndarray, contour: np.ndarray, scene: SceneConfig) -> np.ndarray:
    """(T,) bool: whether the blade meets the core while moving from pose t to pose t + 1."""
    seg = blade_segments(poses, scene)
    quads = np.concatenate([seg[:-1], seg[1:, ::-1]], 1)  # tip_t, spine_t, spine_t+1, tip_t+1
    hulls = shapely.convex_hull(shapely.multipoints(quads))
    return shapely.intersects(hulls, shapely.Polygon(contour))


def clearance(poses: np.ndarray, contour: np.ndarray, scene: SceneConfig) -> float:
    """The smallest distance between any pose's blade and the core (0 when they meet), scene units."""
    lines = shapely.linestrings(blade_segments(poses, scene))
    return float(shapely.distance(lines, shapely.Polygon(contour)).min())

"""The geometric environment: rigid geometry only, no material, no energy; fast and vectorized.

Two collision rules (`COLLISION_RULES`):
- `blade` (the default, the realistic one): a move collides when the region the whole blade
  sweeps (the convex hull of its segments at the two poses) meets the core polygon. The contact
  point reported for the collision map is where the blade first meets the contour: the point of
  the contour inside the swept region nearest to the blade's starting position.
- `tip`: the rule of the paper's Table I (the original's `sim_env.py`): a move collides when the
  blade's tip at the end pose is inside the core or on its contour, and the contact is that tip.
  A blade can slide its body through the core unnoticed (original §12 #12); it is kept to
  compare with the paper.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely

from ninja_cli import kinematics
from ninja_cli.config import SceneConfig
from ninja_cli.errors import NinjaError
from ninja_cli.evaluation.envs.base import Moves

COLLISION_RULES = ("blade", "tip")


def start_poses(scene: SceneConfig, n: int) -> np.ndarray:
    """(n, 3) the scene's start pose, blade vertical."""
    return np.tile(kinematics.start_pose(scene), (n, 1))


def blade_lines(poses: np.ndarray, scene: SceneConfig) -> np.ndarray:
    """(B,) shapely tip-to-spine segments of poses (B, 3)."""
    return shapely.linestrings(kinematics.blade_points(np.asarray(poses), 2, scene.blade_height))


def swept_regions(start: np.ndarray, end: np.ndarray, scene: SceneConfig) -> np.ndarray:
    """(B,) the region the blade covers moving from poses `start` to `end` (B, 3)."""
    a = kinematics.blade_points(np.asarray(start), 2, scene.blade_height)
    b = kinematics.blade_points(np.asarray(end), 2, scene.blade_height)
    quads = np.concatenate([a, b[:, ::-1]], 1)  # tip_a, spine_a, spine_b, tip_b
    return shapely.convex_hull(shapely.multipoints(quads))


def blade_contacts(
    start: np.ndarray, end: np.ndarray, cores: np.ndarray, scene: SceneConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(collision (B,) bool, contact (B, 2)) of moves start → end against core polygons (B,)."""
    swept = swept_regions(start, end, scene)
    hit = shapely.intersects(swept, cores)
    contact = np.full((len(hit), 2), np.nan)
    if hit.any():
        idx = np.nonzero(hit)[0]
        boundary = shapely.boundary(cores[idx])
        touched = shapely.intersection(boundary, swept[idx])
        origin = blade_lines(start[idx], scene)
        # a blade already wholly inside a core touches no contour in its sweep: use the nearest one
        touched = np.where(shapely.is_empty(touched), boundary, touched)
        contact[idx] = shapely.get_coordinates(shapely.get_point(shapely.shortest_line(touched, origin), 0))
    return hit, contact


def tip_contacts(end: np.ndarray, cores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(collision (B,) bool, contact (B, 2)) by the paper's rule: the tip at the end pose is in
    or on the core polygon (B,), and the contact is the tip."""
    tips = np.asarray(end, np.float64)[:, :2]
    hit = shapely.intersects_xy(cores, tips[:, 0], tips[:, 1])  # `intersects` without building points
    return hit, np.where(hit[:, None], tips, np.nan)


class GeometricEnv:
    """Cores as polygons, knives as segments; see the module docstring."""

    name = "geometric"
    has_energy = False

    def __init__(self, scene: SceneConfig, collision: str = "blade") -> None:
        if collision not in COLLISION_RULES:
            raise NinjaError(
                f"unknown collision rule {collision!r}; choose from {', '.join(COLLISION_RULES)}"
            )
        self.scene = scene
        self.collision = collision
        self.cores = np.array([], dtype=object)
        self.poses = np.zeros((0, 3))

    def reset(self, contours: Sequence[np.ndarray]) -> np.ndarray:
        self.cores = np.array([shapely.Polygon(c) for c in contours], dtype=object)
        self.poses = start_poses(self.scene, len(contours))
        return self.poses.copy()

    def move(self, targets: np.ndarray, active: np.ndarray, check: np.ndarray) -> Moves:
        targets = np.asarray(targets, dtype=np.float64)
        collision = np.zeros(len(self.poses), bool)
        contact = np.full((len(self.poses), 2), np.nan)
        tested = np.asarray(active) & np.asarray(check)
        if tested.any():
            if self.collision == "tip":
                hit, where = tip_contacts(targets[tested], self.cores[tested])
            else:
                hit, where = blade_contacts(
                    self.poses[tested], targets[tested], self.cores[tested], self.scene
                )
            collision[tested], contact[tested] = hit, where
        self.poses = np.where(np.asarray(active)[:, None], targets, self.poses)
        return Moves(collision, contact, np.full(len(self.poses), np.nan))

    def physical_cut(self, paths: Sequence[np.ndarray]) -> np.ndarray | None:
        return None

"""The paper's NN baseline: replay the expert demo of the train core most like the estimate.

Each step it retrieves the train core whose mask has the highest IoU with the estimated mask
and heads from the knife's position towards the waypoint after the nearest one on that core's
expert path (the original's `cutting_policy_nn.py`, original-code-facts §8.5). It has no
state: a new estimate may switch to another demo at any step.

Fixed defects of the original: past the last waypoint it keeps cutting straight down instead
of indexing beyond the path, and a degenerate move (already at the next waypoint) goes
straight down rather than turning atan2(0, −0) = π into a move upwards.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ninja_cli.config import SceneConfig
from ninja_cli.errors import NinjaError
from ninja_cli.evaluation.methods.base import Observation

if TYPE_CHECKING:  # the datasets pull in the simulator; the method itself needs only arrays
    from ninja_cli.datasets.coreset import CoreSet
    from ninja_cli.datasets.demos import DemoSet


class NNMethod:
    """Nearest-neighbour demo retrieval; see the module docstring."""

    name: str = "nn"
    adaptive: bool = False

    def __init__(self, masks: np.ndarray, paths: list[np.ndarray], scene: SceneConfig) -> None:
        masks = np.asarray(masks, dtype=bool)
        paths = [np.asarray(p, dtype=np.float64) for p in paths]
        if masks.ndim != 3 or masks.shape[1] != masks.shape[2] or len(masks) == 0:
            raise ValueError(f"masks must be a non-empty (N, R, R) stack, got shape {masks.shape}")
        if len(paths) != len(masks):
            raise ValueError(f"{len(masks)} masks but {len(paths)} paths")
        for i, path in enumerate(paths):
            if path.ndim != 2 or path.shape[1] != 3 or len(path) == 0 or not np.isfinite(path).all():
                raise ValueError(
                    f"path {i} must be a finite (T + 1, 3) array of poses, got shape {path.shape}"
                )
        self.scene = scene
        self.resolution = masks.shape[1]
        self._masks = masks.reshape(len(masks), -1).astype(np.float32)  # float32 counts are exact to 2²⁴
        self._areas = self._masks.sum(1)
        self._lengths = np.array([len(p) for p in paths])
        self._paths = np.zeros((len(paths), self._lengths.max(), 3))  # padded; rows past a length unused
        for i, path in enumerate(paths):
            self._paths[i, : len(path)] = path

    @classmethod
    def from_datasets(cls, cores: CoreSet, demos: DemoSet, scene: SceneConfig) -> NNMethod:
        """The database of every demo of a train core, paired with that core's mask."""
        return cls.from_arrays(database_arrays(cores, demos), scene)

    @classmethod
    def from_arrays(cls, arrays: dict[str, Any], scene: SceneConfig) -> NNMethod:
        """From `database_arrays`' output, which travels to workers without the store."""
        return cls(arrays["masks"], arrays["paths"], scene)

    def reset(self, n_episodes: int) -> None:
        """Nothing to forget: retrieval depends only on the current observation."""

    def retrieve(self, masks: np.ndarray) -> np.ndarray:
        """(B,) index of the database mask with the highest IoU with each of masks (B, R, R)."""
        masks = np.asarray(masks, dtype=bool)
        if masks.shape[1:] != (self.resolution,) * 2:
            raise ValueError(f"masks are {masks.shape[1:]}, the database's are {self.resolution}²")
        flat = masks.reshape(len(masks), -1).astype(np.float32)
        inter = flat @ self._masks.T
        union = flat.sum(1)[:, None] + self._areas[None] - inter
        return (inter / np.maximum(union, 1.0)).argmax(1)

    def act(self, obs: Observation) -> np.ndarray:
        """(B, 2) actions towards the next waypoint of each row's retrieved demo."""
        poses = np.asarray(obs.poses, dtype=np.float64)
        best = self.retrieve(obs.mask)
        paths, lengths = self._paths[best], self._lengths[best]
        gap = ((paths[..., :2] - poses[:, None, :2]) ** 2).sum(-1)
        gap[np.arange(paths.shape[1])[None] >= lengths[:, None]] = np.inf
        nearest = gap.argmin(1)
        ended = nearest >= lengths - 1
        waypoint = paths[np.arange(len(poses)), np.minimum(nearest + 1, lengths - 1)]
        dx, dy = (waypoint[:, :2] - poses[:, :2]).T
        moving = ~ended & (np.hypot(dx, dy) > 1e-12)
        travel = np.where(moving, np.arctan2(dx, -dy), 0.0)
        blade = np.where(ended, poses[:, 2], waypoint[:, 2])
        return np.stack([blade, travel], -1)


def database_arrays(cores: CoreSet, demos: DemoSet) -> dict[str, Any]:
    """{"masks": (N, R, R) bool, "paths": N × (T + 1, 3)}: every demo of a train core and its mask."""
    train = set(cores.train_indices())
    picked = [i for i in range(len(demos)) if int(demos.core_index[i]) in train]
    if not picked:
        raise NinjaError(f"{demos.dataset.ref} has no demo of a train core of {cores.dataset.ref}")
    masks = np.stack([cores.core_mask(int(demos.core_index[i])) for i in picked])
    return {"masks": masks, "paths": [demos.poses(i) for i in picked]}

"""The paper's Greedy baseline: hug the estimated core as closely as a distance margin allows.

It cuts as much flesh as it can while keeping the tip `margin` away from the estimated core
and the blade out of it, with no notion of energy (the original's
`cutting_policy_greedy.py`, original-code-facts §8.4). Angles are indices j ∈ [−n, n] on a
grid of n steps up to `max_angle`; j > 0 travels towards +x, the core.

As in the original, the travel direction is the search's pick, unsmoothed, so the path follows
the contour; only the blade angle is rate-limited (±`max_change` a step, except where the blade
check must turn it further). That mismatch is the energy cost the paper reports for Greedy.
The blade check is made at the position the knife actually moves to, blade points off the image
are free on every side (the original bounds-checked only one), and every scan is bounded with a
fallback (the farthest or least-hit candidate), so an action is always finite.
"""

from __future__ import annotations

import numpy as np

from ninja_cli.config import ImageConfig, SceneConfig
from ninja_cli.evaluation.methods.base import Observation
from ninja_cli.images import DISTANCE_CLIP, world_to_pixel
from ninja_cli.kinematics import blade_points


class GreedyMethod:
    """Greedy cutting on the estimated mask; see the module docstring."""

    name: str = "greedy"
    adaptive: bool = False

    def __init__(
        self,
        image: ImageConfig,
        scene: SceneConfig,
        margin: float = 0.02,
        n_angles: int = 30,
        max_angle: float = np.pi / 2.5,
        max_change: int = 4,
        blade_samples: int = 10,
    ) -> None:
        if n_angles < 1 or max_change < 0 or blade_samples < 2:
            raise ValueError("need n_angles ≥ 1, max_change ≥ 0 and blade_samples ≥ 2")
        self.image = image
        self.scene = scene
        self.margin = margin  # image widths, as `Observation.distance`
        self.n_angles = n_angles
        self.max_change = max_change
        self.blade_samples = blade_samples
        self.angles = np.arange(-n_angles, n_angles + 1) * (max_angle / n_angles)  # angle of j at j + n
        self._last: dict[int, int] = {}

    def reset(self, n_episodes: int) -> None:
        """Every episode starts from the straight-down index."""
        self._last = {}

    def _lookup(self, grid: np.ndarray, xy: np.ndarray, outside: float | bool) -> np.ndarray:
        """Per row b, grid[b] at the pixels of xy[b] (M, 2); `outside` for points off the image."""
        b, m = xy.shape[:2]
        r = self.image.resolution
        rc = world_to_pixel(xy.reshape(-1, 2), self.image).reshape(b, m, 2)
        inside = np.all((rc >= 0) & (rc < r), -1)
        rc = np.clip(rc, 0, r - 1)
        values = grid[np.arange(b)[:, None], rc[..., 0], rc[..., 1]]
        return np.where(inside, values, outside)

    def act(self, obs: Observation) -> np.ndarray:
        """(B, 2) actions: the search, then the rate limit, then the blade check (§8.4)."""
        mask = np.asarray(obs.mask, dtype=bool)
        if mask.shape[1:] != (self.image.resolution,) * 2:
            raise ValueError(f"masks are {mask.shape[1:]}, the method's image is {self.image.resolution}²")
        distance = obs.distance.detach().cpu().numpy()
        poses = np.asarray(obs.poses, dtype=np.float64)
        b, n = len(poses), self.n_angles
        rows = np.arange(b)
        step = self.scene.step_length

        # 1. direction search, scanning from the start index away from the core (j decreasing)
        row = world_to_pixel(poses[:, :2], self.image)[:, 0]
        in_rows = (row >= 0) & (row < self.image.resolution)
        beside_core = in_rows & mask[rows, np.clip(row, 0, self.image.resolution - 1)].any(1)
        start = np.where(beside_core, n, 0)
        descending = self.angles[::-1]  # position p holds index j = n − p
        moves = np.stack([np.sin(descending), -np.cos(descending)], -1) * step
        ahead = poses[:, None, :2] + moves[None]  # (B, 2n + 1, 2)
        d = self._lookup(distance, ahead, DISTANCE_CLIP)
        scanned = np.arange(2 * n + 1)[None] >= (n - start)[:, None]
        ok = scanned & (d > self.margin)
        nearest_free = np.where(scanned, d, -np.inf).argmax(1)  # no index clears: the farthest one
        found = np.where(ok.any(1), ok.argmax(1), nearest_free)
        j_search = n - found
        travel, target = descending[found], ahead[rows, found]

        # 2. rate limit on the blade index, the only thing the original smooths
        last = np.array([self._last.get(int(e), 0) for e in obs.episodes], dtype=np.int64)
        j_limited = np.clip(j_search, last - self.max_change, last + self.max_change)

        # 3. blade check where the tip goes: turn core-ward (spine away from it) until the blade is clear
        blades = np.empty((b, 2 * n + 1, 3))
        blades[..., :2] = target[:, None]
        blades[..., 2] = self.angles
        points = blade_points(blades, self.blade_samples, self.scene.blade_height)  # (B, 2n+1, K, 2)
        hits = self._lookup(mask, points.reshape(b, -1, 2), False).reshape(b, 2 * n + 1, -1).sum(-1)
        candidate = np.arange(2 * n + 1)[None] >= (j_limited + n)[:, None]
        clear = candidate & (hits == 0)
        fewest = np.where(candidate, hits, np.iinfo(np.int64).max).argmin(1)
        j_blade = np.where(clear.any(1), clear.argmax(1), fewest) - n

        self._last.update(zip(obs.episodes.tolist(), j_blade.tolist(), strict=True))
        return np.stack([self.angles[j_blade + n], travel], -1)

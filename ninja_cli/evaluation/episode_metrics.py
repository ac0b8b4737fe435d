"""Table I's metrics of one closed-loop episode (paper §V-A), with the original's defects fixed.

- completion: the knife reached the board (never after a failure).
- cut mass: the cuttable flesh left of the *forward* path at the stop, over all cuttable flesh
  (`objectives.cuttable_region`). A failed episode's path ends where it stopped: only flesh above
  that height counts, as the original's per-move trapezoids did; retractions take back what
  they undo (net area). Unlike the trapezoids, the area is exact for paths that turn upwards.
- collision ratio: collisions over counted moves (retractions included, as in the original).
- energy mean / max: over counted moves (NaN for an env without energy). The original dropped the
  last move when no move failed (`[:-1]` with stop = -1, original §9.3); here every counted move
  counts and the failing move, the one whose energy ended the episode, does not.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ninja_cli import kinematics
from ninja_cli.config import ImageConfig, SceneConfig
from ninja_cli.evaluation.closed_loop import FORWARD, Episode
from ninja_cli.geometry.raster import world_to_pixel
from ninja_cli.objectives import CutRegion, cuttable_region, left_of_path

METRIC_NAMES = (
    "completion",
    "cut_mass",
    "collision_ratio",
    "energy_mean",
    "energy_max",
    "cut_physical",
    "collisions",
    "moves",
)


TABLE_KEYS = (*METRIC_NAMES[:6], "episodes")  # a Table I cell block: the means, and the count


def forward_path(start: np.ndarray, poses: np.ndarray, move: np.ndarray) -> np.ndarray:
    """(T + 1, 3) the forward path left after executing moves (retractions pop what they undo)."""
    path = [np.asarray(start, np.float64)]
    for pose, kind in zip(poses, move, strict=True):
        if kind == FORWARD:
            path.append(np.asarray(pose, np.float64))
        elif len(path) > 1:
            path.pop()
    return np.stack(path)


def cut_so_far(
    path: np.ndarray, contour: np.ndarray | None, scene: SceneConfig, region: CutRegion | None = None
) -> float:
    """Fraction of the cuttable flesh left of `path` and above the height where it ends.
    `region`: `cuttable_region(contour, scene)` if the caller keeps it (the RL env, every step)."""
    region = cuttable_region(contour, scene) if region is None else region
    if region.area <= 0:
        return 0.0
    return float(region.polygon.intersection(left_of_path(path, scene, to_board=False)).area / region.area)


def episode_metrics(
    episode: Episode,
    contour: np.ndarray | None,
    scene: SceneConfig,
    physical_cut: float = float("nan"),
) -> dict[str, float]:
    """The metrics of one episode, keyed by METRIC_NAMES."""
    k = episode.stop
    start = kinematics.start_pose(scene)
    path = forward_path(start, episode.poses[:k], episode.move[:k])
    energy = episode.energy[:k]
    has_energy = k > 0 and bool(np.isfinite(energy).all())
    collisions = int(episode.collision[:k].sum())
    return {
        "completion": float(episode.outcome == "complete"),
        "cut_mass": cut_so_far(path, contour, scene),
        "collision_ratio": collisions / k if k else 0.0,
        "energy_mean": float(energy.mean()) if has_energy else float("nan"),
        "energy_max": float(energy.max()) if has_energy else float("nan"),
        "cut_physical": float(physical_cut),
        "collisions": float(collisions),
        "moves": float(k),
    }


class Estimates(Protocol):
    """What `contact_registration` reads: an `Episode`, or an evaluation's stored episode."""

    collision: np.ndarray
    contact: np.ndarray
    masks: np.ndarray
    mask_moves: np.ndarray


def contact_registration(episode: Estimates, image: ImageConfig) -> tuple[int, int]:
    """(registered, contacts): of the collisions followed by a new estimate, how many have their
    contact's pixel inside that estimate's core. The paper's loop relies on it: a contact that
    does not show up in the next estimate cannot steer the policy away from it."""
    after = {int(move): k for k, move in enumerate(episode.mask_moves)}
    hits = [int(j) for j in np.flatnonzero(episode.collision) if int(j) in after]
    if not hits:
        return 0, 0
    rows, cols = world_to_pixel(episode.contact[hits], image).T
    r = image.resolution
    inside = (rows >= 0) & (rows < r) & (cols >= 0) & (cols < r)
    masks = episode.masks[[after[j] for j in hits]]
    registered = inside & masks[np.arange(len(hits)), rows.clip(0, r - 1), cols.clip(0, r - 1)]
    return int(registered.sum()), len(hits)


BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0  # fixed: the same episodes give the same intervals on every machine


def bootstrap_interval(values: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """The percentile bootstrap interval of the mean of `values` (episodes resampled with
    replacement). With 8-10 episodes per cell it is wide, which is the point: it shows which
    differences between methods the episode counts can resolve."""
    values = np.asarray(values, np.float64)
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    means = values[rng.integers(0, len(values), (BOOTSTRAP_RESAMPLES, len(values)))].mean(1)
    tail = (1.0 - level) / 2
    lo, hi = np.quantile(means, [tail, 1.0 - tail])
    return float(lo), float(hi)


def summarize(rows: list[dict[str, float]]) -> dict:
    """Table I's cell block for a set of episodes: the mean of each metric (None where no
    episode has it: energy in the geometric env), its 95% bootstrap interval under "ci", and the
    count."""
    out: dict = {}
    ci: dict[str, list[float] | None] = {}
    for key in TABLE_KEYS[:-1]:
        values = np.array([r[key] for r in rows if np.isfinite(r[key])])
        out[key] = float(values.mean()) if len(values) else None
        ci[key] = list(bootstrap_interval(values)) if len(values) else None
    out["episodes"] = len(rows)
    out["ci"] = ci
    return out

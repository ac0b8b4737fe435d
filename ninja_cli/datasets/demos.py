"""Demos datasets (schema `demos`/1): optimized expert trajectories in the ReplayBuffer layout."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from ninja_cli.config import SceneConfig
from ninja_cli.store.commit import DatasetWriter
from ninja_cli.store.store import Dataset
from ninja_cli.trajopt import TERMS, DemoResult

RESULT_ARRAYS = ("start", "actions", "poses", "energy", "history", "tail_actions", "tail_starts")
RESULT_SCALARS = (
    "core_index",
    "geometric_cut",
    "physical_cut",
    "collisions",
    "lr",
    "failed",
    "initial_geometric_cut",
)


def result_to_part(result: DemoResult) -> tuple[dict[str, np.ndarray], dict]:
    """A DemoResult as (arrays, metadata), for the resumable run area."""
    return (
        {k: np.asarray(getattr(result, k)) for k in RESULT_ARRAYS},
        {k: getattr(result, k) for k in RESULT_SCALARS},
    )


def result_from_part(arrays: dict[str, np.ndarray], meta: dict) -> DemoResult:
    return DemoResult(**{k: arrays[k] for k in RESULT_ARRAYS}, **meta)


def write_demos(
    w: DatasetWriter, results: list[DemoResult], failures: list[dict], scene: SceneConfig
) -> None:
    """Stack demos (ordered by core index) into the ReplayBuffer layout."""
    results = sorted(results, key=lambda r: r.core_index)
    lengths = [len(r.actions) for r in results]
    episode = max(lengths) if lengths else 1
    w.array("data/pose", np.concatenate([r.poses[:-1] for r in results]), chunk_rows=episode * 16)
    w.array("data/action", np.concatenate([r.actions for r in results]), chunk_rows=episode * 16)
    w.array("data/energy", np.concatenate([r.energy for r in results]), chunk_rows=episode * 16)
    w.array("meta/episode_ends", np.cumsum(lengths).astype(np.int64), compress=False)
    w.array("meta/core_index", np.array([r.core_index for r in results], np.int64), compress=False)
    w.array("meta/final_pose", np.stack([r.poses[-1] for r in results]))
    w.array("meta/loss", np.stack([r.history[-1] for r in results]))
    w.array("meta/cut_geometric", np.array([r.geometric_cut for r in results]))
    w.array("meta/cut_physical", np.array([r.physical_cut for r in results]))
    w.array("meta/initial_cut_geometric", np.array([r.initial_geometric_cut for r in results]))
    w.array("meta/collisions", np.array([r.collisions for r in results], np.int64))
    w.array("meta/energy_total", np.array([r.energy.sum() for r in results]))
    w.array("meta/energy_max", np.array([r.energy.max() for r in results]))
    w.array("meta/lr", np.array([r.lr for r in results]))
    w.array("history/loss", np.stack([r.history for r in results]), chunk_rows=1)
    w.array("history/tail_actions", np.stack([r.tail_actions for r in results]), chunk_rows=1)
    w.array("history/tail_starts", np.stack([r.tail_starts for r in results]), chunk_rows=1)
    w.attrs.update(terms=list(TERMS), failures=failures, scene=asdict(scene))


class DemoSet:
    """Read access to a committed demos dataset."""

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset
        g = dataset.group
        self.group = g
        self.ends = g["meta/episode_ends"][:]
        self.core_index = g["meta/core_index"][:]
        self.terms: list[str] = dataset.attrs["terms"]

    def __len__(self) -> int:
        return len(self.ends)

    def _slice(self, i: int) -> slice:
        return slice(int(self.ends[i - 1]) if i else 0, int(self.ends[i]))

    def poses(self, i: int) -> np.ndarray:
        """All T + 1 poses of episode i."""
        return np.vstack([self.group["data/pose"][self._slice(i)], self.group["meta/final_pose"][i][None]])

    def actions(self, i: int) -> np.ndarray:
        return self.group["data/action"][self._slice(i)]

    def energy(self, i: int) -> np.ndarray:
        return self.group["data/energy"][self._slice(i)]

    def history(self, i: int) -> np.ndarray:
        return self.group["history/loss"][i]

    def summary(self) -> dict[str, float]:
        g = self.group
        return {
            "demos": len(self),
            "mean_cut_geometric": float(np.mean(g["meta/cut_geometric"][:])),
            "mean_cut_physical": float(np.mean(g["meta/cut_physical"][:])),
            "mean_initial_cut_geometric": float(np.mean(g["meta/initial_cut_geometric"][:])),
            "total_collisions": int(np.sum(g["meta/collisions"][:])),
            "mean_energy_total": float(np.mean(g["meta/energy_total"][:])),
            "mean_energy_max": float(np.mean(g["meta/energy_max"][:])),
        }

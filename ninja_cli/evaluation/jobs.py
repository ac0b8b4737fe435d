"""The evaluation's jobs: one method on a few cores in one batch, run in a worker, and how
many cores a job takes. Everything a job needs arrives as plain payloads (no store access there)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ninja_cli import kinematics
from ninja_cli.config import SceneConfig
from ninja_cli.datasets.episodes import episode_arrays
from ninja_cli.datasets.models import image_of, network_from_payload
from ninja_cli.evaluation.closed_loop import Episode, LoopConfig, estimator_fn, run_episodes
from ninja_cli.evaluation.episode_metrics import METRIC_NAMES, episode_metrics
from ninja_cli.evaluation.factory import (
    build_env,
    build_method,
    cached,
)
from ninja_cli.learning.nets.precision import Precision
from ninja_cli.sim.config import SimConfig


def default_batch(env: str, episodes: int, workers: int) -> int:
    """Geometric episodes are cheap, so one batch per method; MPM jobs are a few scenes each
    (a finished scene is frozen and costs a copy, `CuttingSim.step`), spread over the workers."""
    if env == "geometric":
        return max(1, episodes)
    return max(1, min(4, math.ceil(episodes / max(1, workers))))


def run_job(
    method: str,
    method_key: str,
    payload: dict[str, Any],
    estimator: dict[str, Any],
    env: str,
    sim: SimConfig | None,
    batch: int,
    core_indices: list[int],
    contours: list[np.ndarray],
    loop: LoopConfig,
    scene: SceneConfig,
    threads: int,
    precision: Precision = Precision.fp32,
    collision: str = "blade",
    progress: Any = None,
) -> list[tuple[dict[str, np.ndarray], dict[str, Any]]]:
    """Run `method` on a few cores in one batch (in a worker); episodes and metrics as parts."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    from ninja_cli.learning.estimation import Estimator

    image = image_of(estimator)
    est = cached(
        ("estimator", estimator["hash"], precision),
        lambda: Estimator(network_from_payload(estimator), image, precision=precision),
    )
    the_method = build_method(method, payload, method_key, image, scene, precision)
    the_env = build_env(env, sim, batch, scene, collision)

    def on_move(moves: int, finished: int) -> None:
        if progress is not None and moves % 10 == 0:
            progress.put((method, core_indices, moves, finished))

    episodes = run_episodes(the_method, the_env, estimator_fn(est, image), contours, scene, loop, on_move)
    paths = [forward_of(ep, scene) for ep in episodes]
    physical = the_env.physical_cut(paths)
    parts = []
    for b, (core, ep) in enumerate(zip(core_indices, episodes, strict=True)):
        cut = float(physical[b]) if physical is not None else float("nan")
        metrics = episode_metrics(ep, contours[b], scene, cut)
        values = np.array([metrics[k] for k in METRIC_NAMES])  # NaN where a metric does not exist
        parts.append((episode_arrays(ep) | {"metrics": values}, {"core_index": core, "method": method}))
    return parts


def forward_of(ep: Episode, scene: SceneConfig) -> np.ndarray:
    from ninja_cli.evaluation.episode_metrics import forward_path

    return forward_path(kinematics.start_pose(scene), ep.poses[: ep.stop], ep.move[: ep.stop])


def metrics_of(arrays: dict[str, np.ndarray]) -> dict[str, float]:
    return dict(zip(METRIC_NAMES, arrays["metrics"].tolist(), strict=True))

"""The executor's episodes as dataset arrays: the rows `evaluation` and `runs` share, and the
per-episode parts a worker sends back."""

from __future__ import annotations

import numpy as np

from ninja_cli import kinematics
from ninja_cli.config import SceneConfig
from ninja_cli.evaluation.closed_loop import OUTCOMES, Episode

EPISODE_ARRAYS = (
    "poses",
    "actions",
    "move",
    "collision",
    "contact",
    "energy",
    "tolerance",
    "masks",
    "mask_moves",
)


def episode_arrays(ep: Episode) -> dict[str, np.ndarray]:
    return {k: getattr(ep, k) for k in EPISODE_ARRAYS} | {
        "outcome": np.array(OUTCOMES.index(ep.outcome)),
        "stop": np.array(ep.stop),
    }


def episode_from(arrays: dict[str, np.ndarray], scene: SceneConfig) -> Episode:
    """An episode from its parts; one saved before parts held actions (an interrupted run resumed
    by a newer roboninja) gets them from its poses: every move is one step from the row before,
    the first from the scene's start."""
    if "actions" not in arrays:
        path = np.concatenate([kinematics.start_pose(scene)[None], arrays["poses"]])
        arrays = arrays | {"actions": kinematics.actions_from_poses(path)}
    return Episode(
        **{k: arrays[k] for k in EPISODE_ARRAYS},
        outcome=OUTCOMES[int(arrays["outcome"])],
        stop=int(arrays["stop"]),
    )


def write_episodes(w, eps: list[Episode], outcomes: tuple[str, ...], resolution: int) -> None:
    """The executor's rows of every episode in the ReplayBuffer layout, and its estimates (shared by
    `evaluation` and `runs`)."""
    w.array("data/pose", np.concatenate([e.poses for e in eps]))
    w.array("data/action", np.concatenate([e.actions for e in eps]))
    w.array("data/move", np.concatenate([e.move for e in eps]))
    w.array("data/collision", np.concatenate([e.collision for e in eps]))
    w.array("data/contact", np.concatenate([e.contact for e in eps]))
    w.array("data/energy", np.concatenate([e.energy for e in eps]))
    w.array("data/tolerance", np.concatenate([e.tolerance for e in eps]))
    w.array("meta/episode_ends", np.cumsum([len(e.move) for e in eps]).astype(np.int64), compress=False)
    w.array("meta/outcome", np.array([outcomes.index(e.outcome) for e in eps], np.int8), compress=False)
    w.array("meta/stop", np.array([e.stop for e in eps], np.int64), compress=False)
    masks = [e.masks for e in eps if len(e.masks)]
    w.array(
        "estimate/mask",
        np.concatenate(masks).astype(bool) if masks else np.zeros((0, resolution, resolution), bool),
        chunk_rows=256,
    )
    w.array(
        "estimate/episode",
        np.concatenate([np.full(len(e.masks), k) for k, e in enumerate(eps)]).astype(np.int64),
    )
    w.array("estimate/move", np.concatenate([e.mask_moves for e in eps]).astype(np.int64))

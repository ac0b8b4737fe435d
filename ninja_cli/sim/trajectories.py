"""Reference knife paths: the straight cut and the paper's collision-free initialization."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ninja_cli import kinematics
from ninja_cli.config import SceneConfig
from ninja_cli.errors import InputFileError


def steps_to_board(scene: SceneConfig, y0: float | None = None) -> int:
    """Actions a straight-down cut takes for the tip to reach the board from y0."""
    y0 = scene.knife_start[1] if y0 is None else y0
    return math.ceil(round((y0 - scene.meat_lower[1]) / scene.step_length, 9))


def straight(scene: SceneConfig) -> tuple[np.ndarray, np.ndarray]:
    """(start, actions): straight down from the knife start until the tip reaches the board."""
    start = kinematics.start_pose(scene)
    return start, np.zeros((steps_to_board(scene), 2))


def initial_design(
    scene: SceneConfig, n_actions: int = 60, away_rad: float = -0.471, away_steps: int = 24
) -> tuple[np.ndarray, np.ndarray]:
    """The pre-designed translational, collision-free path of the paper's optimization.

    Down and away from the core (θ_v = −0.471 rad, the original's −0.3 × 1.57) for 24
    steps, then straight down; the blade stays vertical.
    """
    start = kinematics.start_pose(scene)
    actions = np.zeros((n_actions, 2))
    actions[:away_steps, 1] = away_rad
    return start, actions


def load(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A trajectory file: {"start": [x, y, θ], "actions": [[θ_k, θ_v], ...]} or {"poses": [...]}."""
    try:
        doc = json.loads(path.read_text())
    except OSError as e:
        raise InputFileError(f"{path}: cannot read ({e.strerror})") from None
    except ValueError as e:
        raise InputFileError(f"{path}: not valid JSON ({e})") from None
    try:
        if "poses" in doc:
            poses = np.asarray(doc["poses"], dtype=np.float64)
            if poses.ndim != 2 or poses.shape[1] != 3 or len(poses) < 2:
                raise ValueError
            steps = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
            if not np.allclose(steps, kinematics.STEP_LENGTH, rtol=1e-3):
                raise InputFileError(f"{path}: consecutive poses must be {kinematics.STEP_LENGTH} apart")
            return poses[0], np.asarray(kinematics.actions_from_poses(poses))
        start = np.asarray(doc["start"], dtype=np.float64)
        actions = np.asarray(doc["actions"], dtype=np.float64)
        if start.shape != (3,) or actions.ndim != 2 or actions.shape[1] != 2 or len(actions) == 0:
            raise ValueError
    except (KeyError, TypeError, ValueError):
        raise InputFileError(
            f"{path}: expected {{'start': [x, y, theta], 'actions': [[theta_k, theta_v], ...]}} or {{'poses': [[x, y, theta], ...]}}"
        ) from None
    if not np.all(np.isfinite(actions)) or not np.all(np.isfinite(start)):
        raise InputFileError(f"{path}: non-finite numbers")
    return start, actions

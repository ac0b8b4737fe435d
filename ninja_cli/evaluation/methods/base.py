"""The interface between the closed-loop executor and a cutting method.

The executor owns everything the paper's loop shares between methods (collision map,
estimator, retraction, the tolerance schedule); a method only maps what the knife knows now
to the next action. Every array holds the episodes that move forward this step, in the order
of `Observation.episodes`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch


@dataclass
class Observation:
    episodes: np.ndarray  # (B,) int: which episodes of the batch these rows are
    poses: np.ndarray  # (B, 3) current knife pose (x, y, θ), scene units and radians
    step: np.ndarray  # (B,) int: index of the current pose on the forward path (0 at the start)
    tolerance: np.ndarray  # (B,) τ for this step, scene units (always 0 for non-adaptive methods)
    mask: np.ndarray  # (B, R, R) bool: the estimated core mask (images' window and convention)
    distance: torch.Tensor  # (B, R, R) float32: images.distance_image of `mask`
    contacts: list[np.ndarray]  # per row, (k, 2) the contact points found so far, scene units


class Method(Protocol):
    """A cutting method; see the module docstring."""

    name: str
    adaptive: bool  # whether the executor raises τ after collisions (False: τ ≡ 0)

    def reset(self, n_episodes: int) -> None:
        """Forget every episode's state: a new batch of `n_episodes` starts."""
        ...

    def act(self, obs: Observation) -> np.ndarray:
        """(B, 2) actions (θ_k, θ_v) in radians: the new blade angle and the travel direction
        (kinematics' convention: the tip moves one step_length along (sin θ_v, −cos θ_v))."""
        ...

"""The interface every cutting environment offers the closed-loop executor.

An environment holds a batch of scenes, one knife each. The executor moves every active knife
by one move per call, forward or back along its own path; the environment says, per scene,
whether the blade met the core on the way, where, and what the move cost. It does not decide
what a collision means (retraction, tolerance): that is the executor's job, so every
environment behaves the same under it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class Moves:
    """What one move did, per scene of the batch."""

    collision: np.ndarray  # (B,) bool: the blade met the core while moving
    contact: np.ndarray  # (B, 2) where (a point on the core's contour), NaN where no collision
    energy: np.ndarray  # (B,) the move's energy, in energy units; NaN where the env has none


class Env(Protocol):
    """A batch of cutting scenes; see the module docstring."""

    name: str
    has_energy: bool

    def reset(self, contours: Sequence[np.ndarray]) -> np.ndarray:
        """Load one scene per core contour, every knife at the scene's start; returns poses (B, 3)."""
        ...

    def move(self, targets: np.ndarray, active: np.ndarray, check: np.ndarray) -> Moves:
        """Move each active scene's knife from its current pose to `targets` (B, 3).

        Inactive scenes idle (their knives stay where they are; their results are meaningless).
        `check` (B,) bool: whether a collision counts for this move (False for retractions,
        which travel back through space the blade has already cleared).
        """
        ...

    def physical_cut(self, paths: Sequence[np.ndarray]) -> np.ndarray | None:
        """Per scene, the fraction of the cuttable flesh that ended up left of its forward path
        (poses (T, 3)) and above where that path ends, measured on the material; None where the
        env has no material."""
        ...

"""A stand-in for the knife's energy in the geometric scene, which has no material.

The RL baseline's reward charges energy (paper §V-A: R = ΔL_m − η·ΔL_e), but the geometric
environment only knows rigid geometry. So each move is charged a closed-form energy fitted by
least squares to the MPM energies the expert demos measured (`demos` data/energy against
data/pose and data/action), in the same energy units:

    e = s · (c0 + c1·m² + c2·(Δθ_k)²)

- s: the fraction of the blade inside the block after the move (the energy is ~0 above it),
- m: the angle between the blade and its travel line, wrapped to [−π/2, π/2] (a blade pushed
  broadside displaces more flesh than one slicing along itself),
- Δθ_k: the blade's rotation in the move (a rotating blade sweeps through flesh).

The fit is rough: R² = 0.29 over the 1 203 moves of the 24 quick demos (c0 = 0.315,
c1 = 0.425, c2 = 7.28; the form without s: R² = 0.04); the rest of the variance comes from the
flesh's deformation history, which geometry cannot see. It keeps what the reward needs: moves
in the flesh cost (a demo move averages 0.30), misaligned and rotating ones cost more. The
demos rotate by at most 0.35 rad a move, so larger rotations are extrapolated by the
quadratic; a move is charged at most the executor's per-move energy limit (3.0, reached at
Δθ_k ≈ 0.6 rad), the most the MPM env lets a move cost before it ends the episode, so random
exploration (Δθ_k up to π, 72 units unclipped) does not drown the cut mass.
`benchmarks/rl_energy_fit.py` refits it from a demos version.

The reward measures L_e in units of `straight_cut`, the energy of a straight vertical cut from
the start to the board, so that L_m and L_e are both of order 1 and η = 0.05 means: doubling a
straight cut's energy is worth 5% of the cuttable flesh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ninja_cli.config import SceneConfig
from ninja_cli.evaluation.closed_loop import LoopConfig


def submerged(poses: np.ndarray, scene: SceneConfig) -> np.ndarray:
    """(N,) the fraction of each blade (poses (N, 3)) inside the block's rectangle."""
    p = np.asarray(poses, np.float64).reshape(-1, 3)
    tip = p[:, :2]
    spine = np.stack([-np.sin(p[:, 2]), np.cos(p[:, 2])], 1) * scene.blade_height
    lo, hi = np.zeros(len(p)), np.ones(len(p))
    for axis in (0, 1):  # clip the segment tip + t·spine, t ∈ [0, 1], to the slab of each axis
        a, b = scene.meat_lower[axis], scene.meat_upper[axis]
        q, d = tip[:, axis], spine[:, axis]
        safe = np.where(d == 0, 1.0, d)
        t1, t2 = (a - q) / safe, (b - q) / safe
        inside = (q >= a) & (q <= b)
        lo = np.maximum(lo, np.where(d == 0, np.where(inside, 0.0, 1.0), np.minimum(t1, t2)))
        hi = np.minimum(hi, np.where(d == 0, np.where(inside, 1.0, 0.0), np.maximum(t1, t2)))
    return np.clip(hi - lo, 0.0, 1.0)


def move_terms(start: np.ndarray, end: np.ndarray, scene: SceneConfig) -> tuple[np.ndarray, ...]:
    """(s, m, Δθ_k), each (N,), of moves between poses start → end (N, 3); see the module docstring."""
    a = np.asarray(start, np.float64).reshape(-1, 3)
    b = np.asarray(end, np.float64).reshape(-1, 3)
    d = b[:, :2] - a[:, :2]
    travel = np.arctan2(d[:, 0], -d[:, 1])
    misalignment = (b[:, 2] - travel + np.pi / 2) % np.pi - np.pi / 2
    return submerged(b, scene), misalignment, b[:, 2] - a[:, 2]


def features(start: np.ndarray, end: np.ndarray, scene: SceneConfig) -> np.ndarray:
    """(N, 3) = (s, s·m², s·Δθ_k²): the model's energy is their dot product with (c0, c1, c2)."""
    s, m, rotation = move_terms(start, end, scene)
    return np.stack([s, s * m**2, s * rotation**2], 1)


@dataclass(frozen=True)
class EnergyModel:
    """e = min(s·(c0 + c1·m² + c2·Δθ_k²), cap), energy units; defaults fitted on the quick demos."""

    c0: float = 0.315
    c1: float = 0.425
    c2: float = 7.28
    cap: float = LoopConfig().energy_limit

    def move(self, start: np.ndarray, end: np.ndarray, scene: SceneConfig) -> float:
        """The energy of one move from pose `start` to pose `end` (3,)."""
        return min(self.uncapped(start, end, scene), self.cap)

    def uncapped(self, start: np.ndarray, end: np.ndarray, scene: SceneConfig) -> float:
        """The model's energy before the cap: above the executor's limit, the move fails the episode."""
        return float(features(start, end, scene)[0] @ np.array([self.c0, self.c1, self.c2]))

    def straight_cut(self, scene: SceneConfig) -> float:
        """The energy of cutting straight down from the scene's start until the tip is on the board."""
        x, y = scene.knife_start
        n = int(np.ceil((y - scene.meat_lower[1]) / scene.step_length - 1e-9))
        poses = np.stack([np.full(n + 1, x), y - scene.step_length * np.arange(n + 1), np.zeros(n + 1)], 1)
        return float(self.c0 * submerged(poses[1:], scene).sum())

"""The MPM environment: the geometric env's collisions, plus simulated flesh for energy and the cut.

The simulated knife is kinematic: it is not blocked by the core, so what counts as a collision
and where it touched come from the same rigid geometry as `GeometricEnv`, and every
environment behaves the same under the executor. The simulator adds what geometry cannot
give: the energy of each move and, at the end, where the material actually went.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np

from ninja_cli import presets
from ninja_cli.config import Preset, SceneConfig
from ninja_cli.errors import NinjaError
from ninja_cli.evaluation.envs.base import Moves
from ninja_cli.evaluation.envs.geometric import GeometricEnv
from ninja_cli.objectives import physical_cut_ratio
from ninja_cli.sim.config import SimConfig
from ninja_cli.sim.simulator import CuttingSim


class MpmEnv:
    """A batch of simulated scenes, up to `sim_config.batch`; see the module docstring."""

    name = "mpm"
    has_energy = True

    def __init__(
        self,
        scene: SceneConfig,
        sim_config: SimConfig,
        collision: str = "blade",
        simulator: Callable[[SimConfig], CuttingSim] = CuttingSim,
    ) -> None:
        """`simulator` builds (or hands out) the simulator of a config: the collision rule lives
        in the geometry, so envs of both rules can share one simulator and its compiled kernels."""
        self.scene = scene
        self.sim_config = dataclasses.replace(sim_config, scene=scene)  # simulate the env's scene
        self.geometric = GeometricEnv(scene, collision)
        self.simulator = simulator
        self.sim: CuttingSim | None = None  # built on the first reset: compiling is expensive
        self.contours: list[np.ndarray] = []

    @classmethod
    def from_preset(cls, scene: SceneConfig, preset: Preset, batch: int) -> MpmEnv:
        """The 2D simulator of `preset`, holding `batch` scenes at once."""
        return cls(scene, dataclasses.replace(presets.simulator(preset), batch=batch))

    def reset(self, contours: Sequence[np.ndarray]) -> np.ndarray:
        capacity = self.sim_config.batch
        if not 1 <= len(contours) <= capacity:
            raise NinjaError(f"the MPM environment holds 1..{capacity} scenes, got {len(contours)}")
        if self.sim is None or not self.sim.alive:  # one build per env, unless Taichi was re-initialised
            self.sim = self.simulator(self.sim_config)
        self.contours = list(contours)
        poses = self.geometric.reset(self.contours)
        self.sim.load(self.contours)
        self.sim.reset_state(poses)
        return poses

    def _loaded(self) -> CuttingSim:
        if self.sim is None or not self.contours:
            raise NinjaError("reset the MPM environment before using it")
        return self.sim

    def move(self, targets: np.ndarray, active: np.ndarray, check: np.ndarray) -> Moves:
        sim = self._loaded()
        active = np.asarray(active, dtype=bool)
        idle = np.where(active[:, None], np.asarray(targets, dtype=np.float64), sim.knife_poses)
        energy = sim.step(idle, active).astype(np.float64)  # first: it checks the targets
        moves = self.geometric.move(targets, active, check)
        moves.energy = np.where(active, energy, np.nan)
        return moves

    def physical_cut(self, paths: Sequence[np.ndarray]) -> np.ndarray | None:
        sim = self._loaded()
        if len(paths) != len(self.contours):
            raise NinjaError(
                f"physical_cut needs one path per scene ({len(self.contours)}), got {len(paths)}"
            )
        final = sim.positions()
        return np.array(
            [
                physical_cut_ratio(initial, x, np.asarray(path), contour, self.scene, to_board=False)
                for initial, x, path, contour in zip(sim.initial, final, paths, self.contours, strict=True)
            ]
        )

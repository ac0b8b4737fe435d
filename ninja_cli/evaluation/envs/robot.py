"""The robot environment: the evaluation interface over a UR5 (or its digital twin) and a load cell.

Each move of the executor becomes one robot move (or a few, with the slicing primitive) in the
robot frame, through the calibration transform. A collision is what the force sensor says, not
geometry: the controller stops the arm when the tared, filtered signal crosses the threshold,
and the contact point for the collision map is where the knife's tip was when it stopped — all
a 1-DoF sensor can tell. A stop that is not a collision (the sensor went silent, an operator
stop) raises `RobotStop`; the deploy stage saves the run with its reason.

The robot holds one object, so the batch is one scene. With the twin, an optional `world`
environment (geometric or mpm) follows the executed moves to add what a real load cell cannot
give — the energy of each move and, at the end, where the simulated flesh went — but never
the collision.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ninja_cli import kinematics
from ninja_cli.config import SceneConfig
from ninja_cli.errors import NinjaError
from ninja_cli.evaluation.envs.base import Env, Moves
from ninja_cli.hardware.calibration import DeployConfig, Transform

STATUSES = ("reached", "collision", "stopped")


class RobotStop(NinjaError):
    """The robot stopped for a reason other than a collision; the run ends."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class RobotEnv:
    """One object on the robot's board; see the module docstring."""

    name = "robot"

    def __init__(
        self,
        controller: Any,
        config: DeployConfig,
        scene: SceneConfig,
        angle_deg: float = 0.0,
        world: Env | None = None,
        twin: bool = False,
    ) -> None:
        self.controller, self.config, self.scene = controller, config, scene
        self.angle = angle_deg
        self.transform = Transform(config.transform, angle_deg)
        self.world, self.twin = world, twin
        self.has_energy = world is not None and world.has_energy
        self.pose = kinematics.start_pose(scene)
        self.stroke = 0
        self.rows: dict[str, list] = {k: [] for k in ("t0", "t1", "commanded", "measured", "status")}

    def _go(self, pose6: np.ndarray, duration: float, detect: bool) -> Any:
        result = self.controller.move(pose6, duration, detect)
        if result.status == "stopped":
            raise RobotStop(result.reason or "the controller stopped the robot")
        return result

    def reset(self, contours: Sequence[np.ndarray | None]) -> np.ndarray:
        if len(contours) != 1:
            raise NinjaError(f"the robot holds one object at a time, got {len(contours)} scenes")
        if self.twin:
            self.controller.call("set_core", contours[0], self.angle)
        if self.world is not None:
            self.world.reset(contours)
        self.pose = kinematics.start_pose(self.scene)
        self._go(self.transform.scene_to_robot(self.pose)[0], self.config.robot.reset_duration, False)
        return self.pose[None].copy()

    def _waypoints(self, target: np.ndarray, forward: bool) -> list[np.ndarray]:
        """The robot poses of one move: the target, or with slicing, strokes along the blade on the way."""
        strokes = self.config.slicing.strokes_per_step if self.config.slicing.amplitude > 0 and forward else 0
        if not strokes:
            return [self.transform.scene_to_robot(target)[0]]
        fractions = np.arange(1, strokes + 1) / strokes
        points = self.pose + fractions[:, None] * (target - self.pose)
        out = []
        for p in self.transform.scene_to_robot(points):
            out.append(p + np.concatenate([self.transform.slicing_offset(self.stroke), np.zeros(3)]))
            self.stroke += 1
        return out

    def move(self, targets: np.ndarray, active: np.ndarray, check: np.ndarray) -> Moves:
        nan2 = np.full((1, 2), np.nan)
        if not bool(np.asarray(active)[0]):
            return Moves(np.zeros(1, bool), nan2, np.full(1, np.nan))
        target = np.asarray(targets, np.float64)[0]
        detect = bool(np.asarray(check)[0])
        waypoints = self._waypoints(target, detect)
        t0 = time.time()
        duration = self.config.robot.step_duration / len(waypoints)
        for pose6 in waypoints:
            result = self._go(pose6, duration, detect)
            if result.status == "collision":
                break
        collided = result.status == "collision"
        measured = np.asarray(result.pose, np.float64)
        for key, value in zip(
            self.rows,
            (t0, time.time(), waypoints[-1], measured, STATUSES.index(result.status)),
            strict=True,
        ):
            self.rows[key].append(value)
        self.pose = target
        contact = self.transform.robot_to_scene(measured)[0, None, :2] if collided else nan2
        energy = np.full(1, np.nan)
        if self.world is not None:
            energy = self.world.move(targets, active, check).energy
        return Moves(np.array([collided]), contact, energy)

    def physical_cut(self, paths: Sequence[np.ndarray]) -> np.ndarray | None:
        return None if self.world is None else self.world.physical_cut(paths)

    def drain(self) -> dict[str, np.ndarray]:
        """The moves made since the last drain: times, robot command, measured pose, how each ended."""
        n = len(self.rows["t0"])
        out = {
            "move_t0": np.array(self.rows["t0"], np.float64),
            "move_t1": np.array(self.rows["t1"], np.float64),
            "move_commanded": np.array(self.rows["commanded"], np.float64).reshape(n, 6),
            "move_measured": np.array(self.rows["measured"], np.float64).reshape(n, 6),
            "move_status": np.array(self.rows["status"], np.int8),
        }
        self.rows = {k: [] for k in self.rows}
        return out

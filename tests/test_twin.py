"""The twin's force model and the robot environment over a scripted controller (no processes)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest

from ninja_cli.config import SceneConfig
from ninja_cli.evaluation.envs.robot import RobotEnv, RobotStop
from ninja_cli.hardware.calibration import TwinConfig, load_config
from ninja_cli.hardware.twin import ContactModel

SCENE = SceneConfig()
SQUARE = np.array([[0.5, 0.05], [0.55, 0.05], [0.55, 0.1], [0.5, 0.1]])


def test_force_is_drag_in_flesh_and_a_stiff_spring_in_the_core() -> None:
    world = TwinConfig()
    model = ContactModel(SCENE, world, meters_per_unit=0.5)
    model.set_core(SQUARE)
    assert model.force(np.array([0.45, 0.3, 0.0])) == 0.0  # in the air
    in_flesh = model.force(np.array([0.45, 0.1, 0.0]))  # the whole blade below the top surface
    assert in_flesh == pytest.approx(world.flesh_force_n)
    # the tip 1 mm (0.002 units at 0.5 m/unit) into the core's top face, the blade upright
    pressing = model.force(np.array([0.52, 0.1 - 0.002, 0.0]))
    assert pressing == pytest.approx(world.flesh_force_n + world.core_stiffness_n_per_mm * 1.0, rel=1e-6)


@dataclass
class _Result:
    status: str
    pose: np.ndarray
    commanded: np.ndarray
    t_end: float = 0.0
    reason: str = ""


class _Scripted:
    """A controller that reaches every target, except the statuses it is told to return."""

    def __init__(self, statuses: list[str]) -> None:
        self.statuses, self.moves, self.calls = list(statuses), [], []

    def move(self, pose6, duration=None, detect=True):
        self.moves.append((np.asarray(pose6).copy(), duration, detect))
        status = self.statuses.pop(0) if self.statuses else "reached"
        return _Result(status, np.asarray(pose6).copy(), np.asarray(pose6).copy(), reason="operator stop")

    def call(self, name, *args):
        self.calls.append(name)


def test_robot_env_maps_moves_through_the_calibration_and_reports_the_tip_on_a_collision() -> None:
    config = load_config(None)
    controller = _Scripted(["reached", "reached", "collision"])
    env = RobotEnv(controller, config, SCENE, twin=True)
    start = env.reset([SQUARE])
    assert controller.calls == ["set_core"]
    assert controller.moves[0][2] is False  # the reset move does not detect
    target = start + np.array([[0.0, -0.004, 0.1]])
    moves = env.move(target, np.array([True]), np.array([True]))
    assert not moves.collision[0]
    np.testing.assert_allclose(env.transform.robot_to_scene(controller.moves[-1][0])[0], target[0], atol=1e-9)
    moves = env.move(target - [0.0, 0.004, 0.0], np.array([True]), np.array([True]))
    assert moves.collision[0]
    np.testing.assert_allclose(moves.contact[0], (target[0] - [0.0, 0.004, 0.0])[:2], atol=1e-9)
    log = env.drain()
    assert log["move_commanded"].shape == (2, 6) and list(log["move_status"]) == [0, 1]


def test_a_stop_that_is_not_a_collision_raises() -> None:
    env = RobotEnv(_Scripted(["reached", "stopped"]), load_config(None), SCENE)
    start = env.reset([None])
    with pytest.raises(RobotStop, match="operator stop"):
        env.move(start - [0.0, 0.004, 0.0], np.array([True]), np.array([True]))


def test_slicing_strokes_alternate_along_the_blade() -> None:
    config = load_config(None)
    config = replace(config, slicing=replace(config.slicing, amplitude=0.005, strokes_per_step=2))
    controller = _Scripted([])
    env = RobotEnv(controller, config, SCENE)
    start = env.reset([None])
    env.move(start - [0.0, 0.004, 0.0], np.array([True]), np.array([True]))
    (a, *_), (b, *_) = controller.moves[-2:]
    plain = env.transform.scene_to_robot(start - [0.0, 0.004, 0.0])[0]
    assert np.linalg.norm(a[:3] - b[:3]) > 0.009  # one stroke each way, 2 × 5 mm apart
    np.testing.assert_allclose(b[3:], plain[3:])
    env.move(start, np.array([True]), np.array([False]))  # a retraction does not saw
    np.testing.assert_allclose(controller.moves[-1][0], env.transform.scene_to_robot(start)[0])

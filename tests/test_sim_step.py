"""The stepped (closed-loop) simulator API: same kernels, same bits as a rollout (tiny preset)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ninja_cli import kinematics, presets
from ninja_cli.config import CoresConfig, Preset, SceneConfig
from ninja_cli.errors import NinjaError
from ninja_cli.geometry.generate import generate_core
from ninja_cli.sim.simulator import CuttingSim

SCENE = SceneConfig()
TINY = dataclasses.replace(presets.simulator(Preset.tiny), batch=2, max_actions=8)
CORE = generate_core(CoresConfig(), SCENE, "train", "spline3", 0).contour


def cut_poses(n: int, twist: float = 0.0) -> np.ndarray:
    """A straight cut down into the block, the blade tilting by `twist` per step."""
    start = kinematics.start_pose(SCENE)
    actions = np.zeros((n, 2))
    actions[:, 0] = twist * np.arange(1, n + 1)
    return kinematics.poses_from_actions(start, actions)


@pytest.fixture(scope="module")
def sim() -> CuttingSim:
    return CuttingSim(TINY)


def test_stepping_equals_a_rollout_to_the_bit(sim: CuttingSim) -> None:
    poses = np.stack([cut_poses(8), cut_poses(8, twist=0.05)])
    sim.load([CORE, None])
    rollout = sim.rollout(poses)
    sim.reset_state(poses[:, 0])
    energy = np.stack([sim.step(poses[:, s + 1]) for s in range(8)], axis=1)
    assert np.array_equal(energy, rollout.energy)
    assert rollout.energy[:, -1].min() > 0  # the knife is in the flesh: the test compares real work
    for stepped, rolled in zip(sim.positions(), rollout.positions, strict=True):
        assert np.array_equal(stepped, rolled)
    assert np.array_equal(sim.knife_poses, poses[:, -1])


def test_steps_are_not_bounded_by_max_actions() -> None:
    small = CuttingSim(dataclasses.replace(TINY, max_actions=3))
    small.load([None, CORE])
    poses = cut_poses(5)
    energy = [small.step(np.stack([poses[s + 1]] * 2)) for s in range(5)]
    assert np.all(np.isfinite(energy)) and min(energy[-1]) > 0
    assert [len(x) for x in small.positions()] == [len(x) for x in small.initial]


def test_an_idle_scene_costs_no_energy(sim: CuttingSim) -> None:
    sim.load([None, None])
    poses = cut_poses(7)
    for s in range(7):
        energy = sim.step(np.stack([poses[s + 1], poses[min(s + 1, 5)]]))  # scene 1 stops at step 5
    moving, idle = energy
    assert moving > 0.01
    assert abs(idle) < 1e-3 * moving


def test_a_frozen_scene_keeps_its_state_and_the_others_do_not_change(sim: CuttingSim) -> None:
    poses = np.stack([cut_poses(6), cut_poses(6, twist=0.05)])
    sim.load([CORE, None])
    sim.reset_state(poses[:, 0])
    both = np.stack([sim.step(poses[:, s + 1]) for s in range(6)], axis=1)
    moving_alone = sim.positions()[0]
    sim.reset_state(poses[:, 0])
    frozen = []
    for s in range(6):
        energy = sim.step(poses[:, s + 1], active=np.array([True, s < 3]))
        frozen.append(energy)
        if s == 2:
            at_freeze = sim.positions()[1]
    frozen = np.stack(frozen, axis=1)
    assert np.array_equal(frozen[0], both[0])  # scene 0 cut the same to the bit
    assert np.array_equal(sim.positions()[0], moving_alone)
    assert np.array_equal(frozen[1, :3], both[1, :3]) and np.all(frozen[1, 3:] == 0)
    assert np.array_equal(sim.positions()[1], at_freeze)  # not one substep of settling
    with pytest.raises(NinjaError, match="active"):
        sim.step(poses[:, 1], active=np.array([True]))


def test_stepping_needs_a_fresh_state_after_a_rollout(sim: CuttingSim) -> None:
    sim.load([None])
    sim.rollout(cut_poses(2)[None])
    with pytest.raises(NinjaError, match="reset_state"):
        sim.step(cut_poses(1)[None, 1])
    sim.reset_state()
    with pytest.raises(NinjaError, match="shaped"):
        sim.step(np.zeros((2, 3)))

"""The MPM environment: the geometric env's collisions, the simulator's energy and cut (tiny preset)."""

from __future__ import annotations

import numpy as np
import pytest

from ninja_cli import kinematics
from ninja_cli.config import CoresConfig, Preset, SceneConfig
from ninja_cli.errors import NinjaError
from ninja_cli.evaluation.envs.geometric import GeometricEnv
from ninja_cli.evaluation.envs.mpm import MpmEnv
from ninja_cli.geometry.generate import generate_core

SCENE = SceneConfig()
CORES = [generate_core(CoresConfig(), SCENE, "train", "spline3", seed).contour for seed in (0, 1)]
N_STEPS = 14  # straight down from the start: the blade meets core 0 at step 11


@pytest.fixture(scope="module")
def env() -> MpmEnv:
    return MpmEnv.from_preset(SCENE, Preset.tiny, batch=2)


def test_collisions_energy_and_cut_on_a_path_into_the_core(env: MpmEnv) -> None:
    geometric = GeometricEnv(SCENE)
    start = env.reset(CORES)
    assert np.array_equal(start, geometric.reset(CORES))
    paths = np.stack([kinematics.poses_from_actions(s, np.zeros((N_STEPS, 2))) for s in start])
    collisions, energies = [], []
    for s in range(N_STEPS):
        active = np.array([True, s < 8])  # scene 1 stops early
        check = np.ones(2, bool)
        expected = geometric.move(paths[:, s + 1], active, check)
        got = env.move(paths[:, s + 1], active, check)
        assert np.array_equal(got.collision, expected.collision)
        assert np.array_equal(got.contact, expected.contact, equal_nan=True)
        assert np.isnan(got.energy[~active]).all()
        collisions.append(got.collision[0])
        energies.append(got.energy[0])
    assert any(collisions)
    in_flesh = paths[0, 1:, 1] < SCENE.meat_upper[1] - 0.004
    assert np.all(np.isfinite(energies)) and np.all(np.array(energies)[in_flesh] > 0)
    cut = env.physical_cut([paths[0], paths[1, :9]])
    assert cut.shape == (2,) and np.all((cut >= 0) & (cut <= 1))


def test_the_simulator_is_built_once_and_holds_its_batch(env: MpmEnv) -> None:
    env.reset(CORES[:1])
    sim = env.sim
    env.reset(CORES)
    assert env.sim is sim
    with pytest.raises(NinjaError, match=r"holds 1\.\.2 scenes, got 3"):
        env.reset([*CORES, CORES[0]])


def test_envs_of_both_collision_rules_share_one_simulator() -> None:
    """The rule lives in the geometry: a worker builds (and compiles) one simulator for both,
    and a scene's energies do not depend on which rule's env used the simulator before."""
    import dataclasses

    from ninja_cli import presets
    from ninja_cli.evaluation.factory import build_env

    sim = presets.simulator(Preset.tiny)
    tip, blade = (build_env("mpm", sim, 2, SCENE, rule) for rule in ("tip", "blade"))
    assert tip.geometric.collision == "tip" and blade.geometric.collision == "blade"

    def energies(env: MpmEnv) -> np.ndarray:
        start = env.reset(CORES)
        paths = np.stack([kinematics.poses_from_actions(s, np.zeros((4, 2))) for s in start])
        return np.array(
            [env.move(paths[:, s + 1], np.ones(2, bool), np.ones(2, bool)).energy for s in range(4)]
        )

    first = energies(blade)
    energies(tip)
    assert tip.sim is blade.sim
    assert np.array_equal(energies(blade), first)
    fresh = MpmEnv(SCENE, dataclasses.replace(sim, batch=2))
    assert np.array_equal(energies(fresh), first)

"""The closed-loop executor's state machine on scripted environments, and Table I's metrics on
hand-made trajectories with known areas."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from ninja_cli import kinematics
from ninja_cli.config import SceneConfig
from ninja_cli.datasets.episodes import episode_arrays, episode_from
from ninja_cli.errors import NinjaError
from ninja_cli.evaluation.closed_loop import (
    FORWARD,
    RETRACT,
    Episode,
    LoopConfig,
    run_episodes,
    tolerance_raise,
)
from ninja_cli.evaluation.envs.base import Moves
from ninja_cli.evaluation.envs.geometric import GeometricEnv
from ninja_cli.evaluation.episode_metrics import cut_so_far, episode_metrics, forward_path
from ninja_cli.objectives import cuttable_region

SCENE = SceneConfig()
R = 8


class ScriptedEnv:
    """Collides on the forward moves listed per scene (counted from 1) and charges given energies."""

    name = "scripted"
    has_energy = True

    def __init__(self, hits: list[set[int]], energy: list[dict[int, float]] | None = None) -> None:
        self.hits, self.energy_at = hits, energy or [{} for _ in hits]

    def reset(self, contours):
        self.poses = np.tile([*SCENE.knife_start, 0.0], (len(contours), 1))
        self.forward = np.zeros(len(contours), int)
        self.moves = np.zeros(len(contours), int)
        return self.poses.copy()

    def move(self, targets, active, check):
        n = len(self.poses)
        collision = np.zeros(n, bool)
        energy = np.full(n, 0.5)
        for b in np.nonzero(active)[0]:
            self.moves[b] += 1
            energy[b] = self.energy_at[b].get(int(self.moves[b]), 0.5)
            if check[b]:
                self.forward[b] += 1
                collision[b] = self.forward[b] in self.hits[b]
        self.poses = np.where(active[:, None], targets, self.poses)
        contact = np.where(collision[:, None], self.poses[:, :2] + [0.001, 0.0], np.nan)
        return Moves(collision, contact, energy)

    def physical_cut(self, paths):
        return None


class StraightDown:
    name, adaptive = "down", True

    def __init__(self) -> None:
        self.seen_tolerance: list[tuple[int, float]] = []

    def reset(self, n: int) -> None:
        self.seen_tolerance.clear()

    def act(self, obs):
        self.seen_tolerance += [(int(s), float(t)) for s, t in zip(obs.step, obs.tolerance, strict=True)]
        return np.zeros((len(obs.poses), 2))


def no_estimate(contacts, threshold):
    return np.zeros((len(contacts), R, R), bool)


def test_straight_cut_completes_at_the_board() -> None:
    (ep,) = run_episodes(StraightDown(), ScriptedEnv([set()]), no_estimate, [None], SCENE)
    height = SCENE.knife_start[1] - SCENE.meat_lower[1]
    assert ep.outcome == "complete"
    assert len(ep.move) == int(np.ceil(height / SCENE.step_length - 1e-9)) == ep.stop
    assert (ep.move == FORWARD).all() and ep.poses[-1, 1] <= SCENE.meat_lower[1]
    assert ep.masks.shape == (1, R, R) and ep.mask_moves.tolist() == [-1]


def test_collision_retracts_r_dis_moves_along_the_path_and_raises_tolerance() -> None:
    method = StraightDown()
    (ep,) = run_episodes(method, ScriptedEnv([{20}]), no_estimate, [None], SCENE)
    kinds = ep.move.tolist()
    assert kinds[:20] == [FORWARD] * 20 and kinds[20:28] == [RETRACT] * 8 and kinds[28] == FORWARD
    assert ep.collision.sum() == 1 and ep.collision[19]
    # the retraction walks back through the forward poses, ending 8 moves behind the collision pose
    np.testing.assert_array_equal(ep.poses[20:28], ep.poses[[18, 17, 16, 15, 14, 13, 12, 11]])
    assert np.isnan(ep.tolerance[20:28]).all()
    # the first forward step after retraction is path step 12: τ+ for 8 steps, then 0.004 … 0
    seen = dict(method.seen_tolerance[20:])  # act() is called on forward moves only
    expected = tolerance_raise(LoopConfig())
    assert [seen[12 + j] for j in range(len(expected))] == pytest.approx(expected.tolist())
    assert expected.tolist() == pytest.approx([0.005] * 8 + [0.004, 0.003, 0.002, 0.001, 0.0])
    assert ep.outcome == "complete" and len(ep.masks) == 2 and ep.mask_moves.tolist() == [-1, 19]


def test_repeated_collisions_accumulate_tolerance_up_to_the_cap() -> None:
    method = StraightDown()
    hits = {10, 11, 12, 13, 14, 15}  # forward moves 10.. keep colliding right after each retraction
    run_episodes(method, ScriptedEnv([hits]), no_estimate, [None], SCENE, LoopConfig(retract_steps=1))
    assert max(t for _, t in method.seen_tolerance) == pytest.approx(0.02)


def test_early_collision_retracts_only_to_the_start() -> None:
    (ep,) = run_episodes(StraightDown(), ScriptedEnv([{2}]), no_estimate, [None], SCENE)
    assert ep.move[:4].tolist() == [FORWARD, FORWARD, RETRACT, RETRACT]
    np.testing.assert_allclose(ep.poses[3], [*SCENE.knife_start, 0.0])


class Weaving:
    """Turns the blade and weaves the travel direction, so every action differs from its pose's."""

    name, adaptive = "weave", True

    def reset(self, n: int) -> None:
        self.actions: list[np.ndarray] = []

    def act(self, obs):
        s = obs.step.astype(float)
        self.actions.append(np.stack([0.3 * np.sin(s), 0.4 * np.cos(0.7 * s)], 1))
        return self.actions[-1]


def test_each_row_records_the_action_that_reached_its_pose() -> None:
    method = Weaving()
    (ep,) = run_episodes(method, ScriptedEnv([{6, 30}]), no_estimate, [None], SCENE)
    assert (ep.move == RETRACT).sum() == 6 + 8 and np.isfinite(ep.actions).all()  # to the start, then R_dis
    # forward rows: exactly what the method returned, in order
    np.testing.assert_array_equal(ep.actions[ep.move == FORWARD], np.concatenate(method.actions))
    before = np.concatenate([kinematics.start_pose(SCENE)[None], ep.poses[:-1]])
    np.testing.assert_allclose(kinematics.step(before, ep.actions, SCENE.step_length), ep.poses, atol=1e-12)
    assert (np.abs(ep.actions[ep.move == RETRACT, 1]) > np.pi / 2).all()  # back up the path
    # a part saved before parts held actions gets the same ones from its poses (θ_v up to 2π)
    old = {k: v for k, v in episode_arrays(ep).items() if k != "actions"}
    derived = episode_from(old, SCENE).actions
    np.testing.assert_allclose(derived[:, 0], ep.actions[:, 0], atol=1e-12)
    np.testing.assert_allclose(np.angle(np.exp(1j * (derived[:, 1] - ep.actions[:, 1]))), 0, atol=1e-9)


def test_non_adaptive_methods_never_see_tolerance() -> None:
    method = StraightDown()
    method.adaptive = False
    run_episodes(method, ScriptedEnv([{5, 30}]), no_estimate, [None], SCENE)
    assert all(t == 0.0 for _, t in method.seen_tolerance)


def test_end_causes_and_stop_index() -> None:
    every = set(range(1, 1000))
    energy = [{}, {}, {7: 3.5}, {}]
    env = ScriptedEnv([set(), every, set(), set()], energy)
    config = LoopConfig(max_moves=500)
    done, stuck, burnt, _ = run_episodes(StraightDown(), env, no_estimate, [None] * 4, SCENE, config)
    assert done.outcome == "complete"
    assert stuck.outcome == "collisions" and stuck.collision.sum() == 11 and stuck.stop == len(stuck.move)
    assert burnt.outcome == "energy" and burnt.stop == 6 and len(burnt.move) == 7
    (capped,) = run_episodes(
        StraightDown(),
        ScriptedEnv([every]),
        no_estimate,
        [None],
        SCENE,
        LoopConfig(max_moves=30, max_collisions=100),
    )
    assert capped.outcome == "step_cap" and len(capped.move) == 30


def test_geometric_env_finds_a_core_below_the_knife() -> None:
    x, _ = SCENE.knife_start
    core = np.array([[x - 0.02, 0.05], [0.59, 0.05], [0.59, 0.12], [x - 0.02, 0.12]])
    seen = []

    def estimate(contacts, threshold):
        seen.extend(len(c) for c in contacts)
        return np.zeros((len(contacts), R, R), bool)

    (ep,) = run_episodes(StraightDown(), GeometricEnv(SCENE), estimate, [core], SCENE)
    assert ep.outcome == "collisions" and ep.collision.sum() == 11
    hit = ep.collision.nonzero()[0][0]
    assert ep.poses[hit - 1, 1] > 0.12 >= ep.poses[hit, 1]
    contacts = shapely.points(ep.contact[ep.collision])
    assert shapely.distance(contacts, shapely.Polygon(core).boundary).max() < 1e-9
    assert seen[:3] == [0, 1, 2]


def test_the_tip_rule_ignores_the_blade_body_and_reports_the_tip() -> None:
    """The paper's rule: only the tip at the end pose counts; the blade rule sees the body."""
    core = np.array([[0.47, 0.12], [0.5, 0.12], [0.5, 0.15], [0.47, 0.15]])
    start = np.array([[0.46, 0.16, 0.0]])
    beside = np.array([[0.46, 0.13, 0.0]])  # tip left of the core, the blade's body passing its corner
    rotated = np.array([[0.46, 0.13, -0.6]])  # blade tilted over the core: body inside, tip outside
    into = np.array([[0.48, 0.13, 0.0]])  # tip inside
    for rule, expected in (("blade", [False, True, True]), ("tip", [False, False, True])):
        env = GeometricEnv(SCENE, collision=rule)
        got = []
        for target in (beside, rotated, into):
            env.reset([core])
            env.poses = start.copy()
            moves = env.move(target, np.array([True]), np.array([True]))
            got.append(bool(moves.collision[0]))
            if rule == "tip" and moves.collision[0]:
                assert np.allclose(moves.contact[0], target[0, :2])
        assert got == expected, rule
    with pytest.raises(NinjaError, match="collision rule"):
        GeometricEnv(SCENE, collision="spine")


def _episode(poses, moves, collision=None, energy=None, outcome="complete", stop=None) -> Episode:
    m = len(moves)
    return Episode(
        np.asarray(poses, float),
        np.zeros((m, 2)),
        np.asarray(moves, np.int8),
        np.zeros(m, bool) if collision is None else np.asarray(collision),
        np.full((m, 2), np.nan),
        np.full(m, 0.5) if energy is None else np.asarray(energy, float),
        np.zeros(m),
        outcome,
        m if stop is None else stop,
        np.zeros((1, R, R), bool),
        np.array([-1]),
    )


def test_metrics_on_a_straight_cut_of_a_block_without_core() -> None:
    x, y = SCENE.knife_start
    ys = np.arange(y, SCENE.meat_lower[1] - 0.004, -0.004)[1:]
    poses = [[x, yy, 0.0] for yy in ys]
    m = episode_metrics(_episode(poses, [FORWARD] * len(poses)), None, SCENE)
    assert m["completion"] == 1.0 and m["cut_mass"] == pytest.approx(1.0)
    assert m["collision_ratio"] == 0.0 and m["energy_mean"] == pytest.approx(0.5) and m["moves"] == len(poses)


def test_metrics_of_a_failed_cut_count_only_flesh_above_the_stop() -> None:
    x, _ = SCENE.knife_start
    (x0, y0), (_, y1) = SCENE.meat_lower, SCENE.meat_upper
    half = (y1 + y0) / 2
    poses = [[x, half, 0.0], [x + 0.01, half, 0.0], [x + 0.01, half - 0.01, 0.0]]
    moves = [FORWARD, FORWARD, FORWARD]
    m = episode_metrics(_episode(poses, moves, energy=[0.1, 0.2, 9.0], outcome="energy", stop=2), None, SCENE)
    region = cuttable_region(None, SCENE)
    known = (x - x0) * (y1 - half) + 0.0  # the second move runs along y = half: no area
    assert m["cut_mass"] == pytest.approx(known / region.area)
    assert m["completion"] == 0.0 and m["energy_max"] == pytest.approx(0.2) and m["moves"] == 2


def test_retractions_take_back_what_they_undo() -> None:
    x, y = SCENE.knife_start
    a, b, c = [x, 0.15, 0.0], [x + 0.004, 0.15, 0.0], [x, 0.15, 0.0]
    path = forward_path(np.array([x, y, 0.0]), np.array([a, b, c]), np.array([FORWARD, FORWARD, RETRACT]))
    np.testing.assert_array_equal(path, [[x, y, 0.0], a])
    m = episode_metrics(
        _episode([a, b, c], [FORWARD, FORWARD, RETRACT], collision=[0, 1, 0], outcome="collisions"),
        None,
        SCENE,
    )
    assert m["cut_mass"] == pytest.approx(cut_so_far(path, None, SCENE)) and m[
        "collision_ratio"
    ] == pytest.approx(1 / 3)


def test_metrics_without_energy_are_nan() -> None:
    x, _ = SCENE.knife_start
    m = episode_metrics(
        _episode([[x, 0.1, 0.0]], [FORWARD], energy=[np.nan], outcome="step_cap"), None, SCENE
    )
    assert np.isnan(m["energy_mean"]) and np.isnan(m["energy_max"]) and m["completion"] == 0.0

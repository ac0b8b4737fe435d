"""The Greedy and NN baselines on hand-made cores: direction, blade check, rate limit, retrieval."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ninja_cli import images, kinematics
from ninja_cli.config import CoresConfig, ImageConfig, SceneConfig
from ninja_cli.evaluation.methods.base import Observation
from ninja_cli.evaluation.methods.greedy import GreedyMethod
from ninja_cli.evaluation.methods.nn import NNMethod
from ninja_cli.geometry.generate import generate_core
from ninja_cli.geometry.raster import rasterize

SCENE = SceneConfig()
IMAGE = ImageConfig(resolution=64)
START = kinematics.start_pose(SCENE)


def box(x0: float, y0: float, x1: float, y1: float, image: ImageConfig = IMAGE) -> np.ndarray:
    return rasterize(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]), image)[0].astype(bool)


def observe(poses: np.ndarray, masks: np.ndarray, episodes: np.ndarray | None = None) -> Observation:
    poses = np.atleast_2d(np.asarray(poses, dtype=np.float64))
    masks = np.asarray(masks, dtype=bool).reshape(len(poses), *np.shape(masks)[-2:])
    b = len(poses)
    return Observation(
        episodes=np.arange(b) if episodes is None else np.asarray(episodes),
        poses=poses,
        step=np.zeros(b, np.int64),
        tolerance=np.zeros(b),
        mask=masks,
        distance=torch.from_numpy(np.stack([images.distance_image(m) for m in masks])),
        contacts=[np.zeros((0, 2))] * b,
    )


def moved(pose: np.ndarray, action: np.ndarray) -> np.ndarray:
    nxt = kinematics.advance(
        kinematics.KnifePose(*pose), blade_rad=action[0], travel_rad=action[1], step_length=SCENE.step_length
    )
    return np.array([nxt.x, nxt.y, nxt.blade_rad])


def blade_hits(pose: np.ndarray, mask: np.ndarray, image: ImageConfig = IMAGE) -> int:
    """How many of the 10 blade points of `pose` fall on core pixels of `mask`."""
    rc = images.world_to_pixel(kinematics.blade_points(pose, 10, SCENE.blade_height), image)
    inside = np.all((rc >= 0) & (rc < image.resolution), 1)
    return int(mask[rc[inside, 0], rc[inside, 1]].sum())


def test_greedy_goes_straight_down_over_an_empty_estimate() -> None:
    method = GreedyMethod(IMAGE, SCENE)
    method.reset(1)
    action = method.act(observe(START, np.zeros((64, 64), bool)))
    assert action.shape == (1, 2)
    np.testing.assert_allclose(action, 0.0, atol=1e-12)


def test_greedy_steers_away_from_a_core_right_below() -> None:
    mask = box(0.47, 0.1, 0.55, 0.209)  # core pixels from the second row below the knife's
    obs = observe(START, mask)
    below = moved(START, np.zeros(2))
    rc = images.world_to_pixel(below[None, :2], IMAGE)[0]
    assert obs.distance[0, rc[0], rc[1]] <= 0.02  # straight down would come too close
    method = GreedyMethod(IMAGE, SCENE)
    method.reset(1)
    action = method.act(obs)[0]
    assert action[1] < 0  # away from +x, the core
    assert blade_hits(moved(START, action), mask) == 0


def test_greedy_turns_the_blade_out_of_an_overhang_at_the_moved_position() -> None:
    """A vertical blade would pass through the core above the tip; the check tilts its spine away."""
    pose = np.array([0.47, 0.10, 0.0])
    mask = box(0.46, 0.13, 0.52, 0.16)
    method = GreedyMethod(IMAGE, SCENE)
    method.reset(1)
    blade, travel = method.act(observe(pose, mask))[0]
    assert travel == 0.0 and blade > 0.0
    target = moved(pose, np.array([0.0, travel]))
    assert blade_hits(target, mask) > 0
    assert blade_hits(moved(pose, np.array([blade, travel])), mask) == 0


def test_greedy_rate_limit_holds_per_episode_and_reset_clears_it() -> None:
    """Beside a far core the search heads for it at the steepest angle at once, while the blade
    turns towards that angle 4 grid steps a call, tracked per episode."""
    mask = box(0.50, 0.05, 0.56, 0.2)
    method = GreedyMethod(IMAGE, SCENE)
    limit = 4 * (method.angles[1] - method.angles[0])
    poses = np.tile([0.45, 0.15, 0.0], (3, 1))
    obs = observe(poses, np.stack([mask] * 3))
    method.reset(3)
    actions = np.stack([method.act(obs) for _ in range(3)])
    assert actions.shape == (3, 3, 2) and np.isfinite(actions).all()
    np.testing.assert_allclose(actions[..., 1], np.pi / 2.5, atol=1e-12)
    np.testing.assert_allclose(actions[:, :, 0], np.arange(1, 4)[:, None] * limit * np.ones(3), atol=1e-12)
    one = method.act(observe(poses[1], mask, episodes=np.array([1])))
    np.testing.assert_allclose(one[0, 0], 4 * limit, atol=1e-12)
    np.testing.assert_allclose(method.act(obs)[:, 0], [4 * limit, 5 * limit, 4 * limit], atol=1e-12)
    method.reset(3)
    np.testing.assert_allclose(method.act(obs)[:, 0], limit, atol=1e-12)


def test_greedy_follows_a_generated_core_to_the_board_without_entering_it() -> None:
    core = generate_core(CoresConfig(), SCENE, "train", "spline3", 0)
    mask = rasterize(core.contour, IMAGE)[0].astype(bool)
    method = GreedyMethod(IMAGE, SCENE)
    method.reset(1)
    pose, path = START, [START]
    while pose[1] >= SCENE.meat_lower[1] and len(path) < 120:
        pose = moved(pose, method.act(observe(pose, mask))[0])
        path.append(pose)
    path = np.array(path)
    assert path[-1, 1] < SCENE.meat_lower[1]
    rc = images.world_to_pixel(path[:, :2], IMAGE)
    assert not mask[rc[:, 0], rc[:, 1]].any()
    assert path[:, 0].max() > 0.49  # it hugged the core rather than running straight down at x = 0.485


SMALL = ImageConfig(resolution=32)


@settings(deadline=None, max_examples=60)
@given(
    xy=st.lists(
        st.tuples(st.floats(0.3, 0.7), st.floats(-0.05, 0.3), st.floats(-1.5, 1.5)), min_size=1, max_size=4
    ),
    seed=st.integers(0, 2**16),
    density=st.floats(0.0, 1.0),
)
def test_greedy_actions_are_finite_rate_limited_and_clear_whenever_clearing_is_possible(
    xy: list[tuple[float, float, float]], seed: int, density: float
) -> None:
    poses = np.array(xy)
    masks = np.random.default_rng(seed).random((len(poses), 32, 32)) < density
    method = GreedyMethod(SMALL, SCENE)
    step = method.angles[1] - method.angles[0]
    method.reset(len(poses))
    obs = observe(poses, masks)
    last = np.zeros(len(poses))
    for _ in range(3):
        actions = method.act(obs)
        assert actions.shape == (len(poses), 2) and np.isfinite(actions).all()
        assert (np.abs(actions) <= np.pi / 2.5 + 1e-12).all()
        assert (actions[:, 0] >= last - 4 * step - 1e-12).all()  # turns away from the core are limited
        for pose, action, mask, before in zip(poses, actions, masks, last, strict=True):
            lowest = np.clip(action[1], before - 4 * step, before + 4 * step)
            allowed = [a for a in method.angles if a >= lowest - 1e-12]
            target = moved(pose, action)
            if any(blade_hits(np.array([*target[:2], a]), mask, SMALL) == 0 for a in allowed):
                assert blade_hits(target, mask, SMALL) == 0
        last = actions[:, 0]


def straight_path(start: np.ndarray, travel: float, blades: np.ndarray) -> np.ndarray:
    actions = np.stack([blades, np.full(len(blades), travel)], 1)
    return kinematics.poses_from_actions(start, actions, SCENE.step_length)


def database() -> tuple[np.ndarray, list[np.ndarray]]:
    masks = np.stack([box(0.50, 0.03, 0.56, 0.12), box(0.47, 0.08, 0.55, 0.15), box(0.52, 0.1, 0.58, 0.18)])
    paths = [
        straight_path(START, 0.0, np.zeros(40)),
        straight_path(START, -0.2, np.linspace(0.0, -0.3, 40)),
        straight_path(START, 0.15, np.linspace(0.0, 0.2, 30)),
    ]
    return masks, paths


def test_nn_retrieves_the_matching_core_and_follows_its_path() -> None:
    masks, paths = database()
    method = NNMethod(masks, paths, SCENE)
    method.reset(3)
    np.testing.assert_array_equal(method.retrieve(masks[[2, 0, 1]]), [2, 0, 1])
    which, k = np.array([1, 2, 0]), np.array([5, 0, 17])
    poses = np.stack([paths[i][j] for i, j in zip(which, k, strict=True)])
    actions = method.act(observe(poses, masks[which]))
    assert actions.shape == (3, 2) and np.isfinite(actions).all()
    for pose, action, i, j in zip(poses, actions, which, k, strict=True):
        np.testing.assert_allclose(moved(pose, action), paths[i][j + 1], atol=1e-9)


def test_nn_heads_for_the_next_waypoint_and_goes_down_past_the_end() -> None:
    masks, paths = database()
    method = NNMethod(masks, paths, SCENE)
    off = paths[1][10] + np.array([-0.001, 0.0, 0.0])  # beside waypoint 10: head for waypoint 11
    end = paths[0][-1] + np.array([0.0, -0.002, 0.1])  # below the last waypoint: straight down
    actions = method.act(observe(np.stack([off, end]), masks[[1, 0]]))
    d = paths[1][11, :2] - off[:2]
    np.testing.assert_allclose(actions[0], [paths[1][11, 2], np.arctan2(d[0], -d[1])], atol=1e-12)
    np.testing.assert_allclose(actions[1], [0.1, 0.0], atol=1e-12)
    empty = method.act(observe(np.stack([START] * 3), np.zeros((3, 64, 64), bool)))
    assert empty.shape == (3, 2) and np.isfinite(empty).all()


class _Cores:
    def __init__(self, masks: np.ndarray) -> None:
        self.masks = masks

    def train_indices(self) -> list[int]:
        return [0, 1, 3]

    def core_mask(self, i: int) -> np.ndarray:
        return self.masks[i].astype(bool)


class _Demos:
    def __init__(self, paths: list[np.ndarray], core_index: list[int]) -> None:
        self.paths, self.core_index = paths, np.array(core_index)

    def __len__(self) -> int:
        return len(self.paths)

    def poses(self, i: int) -> np.ndarray:
        return self.paths[i]


def test_nn_from_datasets_pairs_each_train_demo_with_its_core() -> None:
    masks, paths = database()
    cores = _Cores(np.concatenate([masks, np.zeros_like(masks[:1])]))  # core 2 is not a train core
    demos = _Demos([paths[0], paths[1], paths[2]], [1, 2, 0])
    method = NNMethod.from_datasets(cores, demos, SCENE)  # type: ignore[arg-type]
    np.testing.assert_array_equal(method.retrieve(masks[[1, 0]]), [0, 1])  # core 1 → demo 0, core 0 → demo 2
    action = method.act(observe(paths[0][3], masks[1]))[0]
    np.testing.assert_allclose(moved(paths[0][3], action), paths[0][4], atol=1e-9)

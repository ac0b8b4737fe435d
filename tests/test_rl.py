"""The RL baseline: the gymnasium env keeps the executor's rules (retraction, end causes, reward),
SAC training commits a policy that the `rl` method loads and runs, and the CLI drives it."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from stable_baselines3.common.env_checker import check_env

from ninja_cli import presets
from ninja_cli.config import ImageConfig, Preset, SceneConfig
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.models import load_network, network_payload
from ninja_cli.evaluation.closed_loop import estimator_fn
from ninja_cli.evaluation.methods.base import Observation
from ninja_cli.evaluation.methods.rl import RLMethod
from ninja_cli.images import distance_image
from ninja_cli.learning.estimation import Estimator
from ninja_cli.learning.rl.energy import EnergyModel
from ninja_cli.learning.rl.gym_env import CuttingEnv, EnvConfig
from ninja_cli.learning.rl.networks import ACTION_SCALE
from ninja_cli.learning.settings import RLSettings
from ninja_cli.store import Store
from stages import gen_cores, train_estimator, train_rl
from tests.test_cli import one_line_error

CPU = torch.device("cpu")
SCENE = SceneConfig()
IMAGE = ImageConfig(resolution=32)
DOWN = np.zeros(2, np.float32)  # θ_k = θ_v = 0: straight down, blade vertical


@pytest.fixture(scope="module")
def rl_store(tmp_path_factory: pytest.TempPathFactory) -> Store:
    """Tiny cores and a tiny estimator; the tests of this module add RL policies to it."""
    store = Store(tmp_path_factory.mktemp("rl") / "data")
    gen_cores.run(store, presets.cores(Preset.tiny), SCENE)
    train_estimator.run(store, "cores@latest", presets.estimator(Preset.tiny), device=CPU, resume=False)
    return store


def box(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


class NoCore:
    """An estimator that never sees a core; records the contact lists it was given."""

    def __init__(self) -> None:
        self.calls: list[list[np.ndarray]] = []

    def __call__(self, contacts: list[np.ndarray], threshold: float) -> np.ndarray:
        self.calls.append(contacts)
        return np.zeros((len(contacts), IMAGE.resolution, IMAGE.resolution), bool)


def run_straight(env: CuttingEnv) -> tuple[list[float], bool, bool, dict]:
    env.reset(seed=0)
    rewards = []
    while True:
        _, reward, terminated, truncated, info = env.step(DOWN)
        rewards.append(reward)
        if terminated or truncated:
            return rewards, terminated, truncated, info


def test_env_passes_sb3_check_env(rl_store: Store) -> None:
    cores = CoreSet(rl_store.open("cores@latest"))
    est_ds = rl_store.open("estimator@latest")
    estimate = estimator_fn(Estimator(load_network(est_ds), cores.image), cores.image)
    env = CuttingEnv([cores.contour(i) for i in cores.train_indices()], estimate, cores.image, cores.scene)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    # by design the observation is a float image, not the uint8 frames SB3's NatureCNN wants
    assert all("image" in str(w.message) for w in caught), [str(w.message) for w in caught]
    obs, _ = env.reset(seed=1)
    assert obs.shape == (3, 32, 32) and obs.dtype == np.float32 and not obs[2].any()  # τ channel 0


def test_straight_cut_past_the_core_terminates_with_its_cut_and_one_unit_of_energy() -> None:
    env = CuttingEnv([box(0.53, 0.59, 0.025, 0.12)], NoCore(), IMAGE, SCENE)
    rewards, terminated, truncated, info = run_straight(env)
    assert terminated and not truncated and info["outcome"] == "complete"
    assert info["collisions"] == 0 and info["moves"] == len(rewards) == 48
    assert info["energy"] == pytest.approx(1.0)  # L_e is in units of exactly this cut
    assert info["cut_mass"] == pytest.approx(1.0)  # all the flesh left of the start line
    assert sum(rewards) == pytest.approx(env.config.reward_scale * (1.0 - 0.05 * 1.0))


def test_an_abrupt_rotation_in_the_flesh_fails_on_energy_as_in_the_executor() -> None:
    env = CuttingEnv([box(0.53, 0.59, 0.025, 0.12)], NoCore(), IMAGE, SCENE)
    env.reset(seed=0)
    for _ in range(20):  # straight down, into the flesh
        _, _, terminated, _, _ = env.step(DOWN)
        assert not terminated
    _, _, terminated, truncated, info = env.step(np.array([1.0, 0.0], np.float32))  # blade turns π/2
    assert terminated and not truncated and info["outcome"] == "energy"


def test_step_cap_truncates_without_terminating() -> None:
    env = CuttingEnv([box(0.53, 0.59, 0.025, 0.12)], NoCore(), IMAGE, SCENE, EnvConfig(max_moves=5))
    rewards, terminated, truncated, info = run_straight(env)
    assert truncated and not terminated and info["outcome"] == "step_cap" and len(rewards) == 5


def test_a_collision_retracts_inside_the_step_and_costs_cut_mass() -> None:
    core = [box(0.47, 0.55, 0.025, 0.15)]  # in the straight cut's way
    estimate = NoCore()
    env = CuttingEnv(core, estimate, IMAGE, SCENE)
    _, info = env.reset(seed=0)
    cut, rewards, ends = [], [], []
    while not info["collisions"]:
        obs, reward, terminated, truncated, info = env.step(DOWN)
        cut.append(info["cut_mass"])
        rewards.append(reward)
        ends.append(terminated or truncated)
    hit = len(cut)  # the step whose move met the core
    assert not any(ends) and hit > 8
    assert info["moves"] == hit + 8  # R_dis retraction moves, executed within the step
    assert rewards[-1] < 0 and cut[-1] < cut[-2]  # the retraction took back cut mass
    assert cut[-1] == pytest.approx(cut[hit - 1 - 8])  # the path is where it was 8 moves before the hit
    assert len(estimate.calls[-1][0]) == 1  # re-estimated from the contact point
    assert obs.shape == (3, 32, 32)

    env = CuttingEnv(core, estimate, IMAGE, SCENE, EnvConfig(max_collisions=0))
    env.reset(seed=0)
    for _ in range(hit):
        _, _, terminated, truncated, info = env.step(DOWN)
    # the collision after max_collisions ends the episode without retracting, as in the executor
    assert terminated and not truncated and info["outcome"] == "collisions" and info["moves"] == hit


def test_energy_stand_in_charges_rotation_and_caps_at_the_limit() -> None:
    model = EnergyModel()
    x, y, h = 0.45, 0.1, SCENE.step_length

    def move(y0: float, rotation: float) -> float:
        return model.move(np.array([x, y0, 0.0]), np.array([x, y0 - h, rotation]), SCENE)

    assert move(y, 0.0) == pytest.approx(model.c0)  # blade wholly in the flesh, aligned, not turning
    assert model.c0 < move(y, 0.3) < model.cap
    assert move(y, np.pi) == model.cap
    assert move(0.3, 0.5) == 0.0  # above the block


def test_sac_commits_the_best_seed_as_an_rl_policy_that_the_rl_method_runs(rl_store: Store) -> None:
    settings = RLSettings(steps=120, seeds=2, held_out=1, learning_starts=60, buffer_size=120, batch_size=16)
    summary = train_rl.run(rl_store, "cores@latest", "estimator@latest", settings, device=CPU)
    ds = rl_store.open(summary.ref)
    assert ds.attrs["kind"] == "rl" and not summary.reused
    assert {p["kind"] for p in ds.attrs["parents"]} == {"cores", "estimator"}
    training = ds.attrs["training"]
    assert training["seeds"] == [0, 1] and training["steps"] == 120
    scores = [s["held_out"]["cut_mass"] for s in training["per_seed"]]
    assert training["kept_seed"] == int(np.argmax(scores))
    assert ds.attrs["validation"]["held_out"]["cut_mass"] == max(scores)
    assert set(ds.attrs["validation"]) == {"held_out", "eval"}

    cores = CoreSet(rl_store.open("cores@latest"))
    method = RLMethod.from_payload(network_payload(ds), cores.image, cores.scene)
    assert method.name == "rl" and not method.adaptive
    rng = np.random.default_rng(0)
    mask = rng.random((2, 32, 32)) > 0.7
    obs = Observation(
        episodes=np.arange(2),
        poses=np.array([[0.485, 0.215, 0.0], [0.47, 0.1, 0.2]]),
        step=np.zeros(2, int),
        tolerance=np.zeros(2),
        mask=mask,
        distance=torch.as_tensor(np.stack([distance_image(m) for m in mask])),
        contacts=[np.zeros((0, 2))] * 2,
    )
    actions = method.act(obs)
    assert actions.shape == (2, 2) and np.all(np.abs(actions) <= ACTION_SCALE)
    np.testing.assert_array_equal(actions, method.act(obs))  # deterministic

    again = train_rl.run(rl_store, "cores@latest", "estimator@latest", settings, device=CPU)
    assert again.reused and again.ref == summary.ref


def test_cli_trains_an_rl_policy_and_rejects_options_of_other_kinds(rl_store: Store, cli) -> None:
    d = rl_store.root
    result = cli.json("train-policy", "--kind", "rl", "--preset", "tiny", "--data-dir", d)
    assert result["kind"] == "rl" and result["training"]["steps"] == 300
    assert rl_store.open(result["ref"]).attrs["kind"] == "rl"
    one_line_error(cli("train-policy", "--kind", "rl", "--data", "policy-data@v1", "--data-dir", d), "--data")
    one_line_error(cli("train-policy", "--cores", "cores@v1", "--data-dir", d), "--kind rl only")
    one_line_error(
        cli("train-policy", "--seed", "2", "--cores", "cores@v1", "--data-dir", d), "--cores applies"
    )
    exported = cli.json("data", "export", result["ref"], str(d / "out"), "--data-dir", d)
    assert any(f.endswith("model.safetensors") for f in exported["files"])  # tests/test_export.py loads it

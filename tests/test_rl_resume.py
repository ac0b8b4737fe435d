"""The RL baseline resumes after a kill (issue #19 §2) and logs to TensorBoard (§4): SAC's
networks, Adam states, entropy coefficient, replay buffer and step count survive a checkpoint
exactly, a SIGKILLed `train-policy --kind rl` goes on from its last checkpoint, and SB3's own
curves land beside the stage's hyper-parameters under the run id the version records."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from ninja_cli import presets
from ninja_cli.config import ImageConfig, Preset, SceneConfig
from ninja_cli.learning.rl.energy import EnergyModel
from ninja_cli.learning.rl.gym_env import CuttingEnv, EnvConfig
from ninja_cli.learning.rl.networks import SACNetConfig, policy_kwargs
from ninja_cli.learning.rl.sac import LeanSAC
from ninja_cli.learning.settings import RLSettings
from ninja_cli.store import Store
from ninja_cli.store.runs import RUNS_DIR
from stages import gen_cores, train_estimator, train_rl

CPU = torch.device("cpu")
IMAGE = ImageConfig(resolution=32)


def _no_core(contacts: list[np.ndarray], threshold: float) -> np.ndarray:
    return np.zeros((len(contacts), IMAGE.resolution, IMAGE.resolution), bool)


def _model(seed: int = 0) -> LeanSAC:
    box = np.array([[0.47, 0.05], [0.53, 0.05], [0.53, 0.1], [0.47, 0.1]])
    env = CuttingEnv([box], _no_core, IMAGE, SceneConfig(), EnvConfig(max_resolution=32), EnergyModel())
    return LeanSAC(
        train_rl.SACPolicy,
        env,
        buffer_size=200,
        learning_starts=20,
        batch_size=8,
        policy_kwargs=policy_kwargs(SACNetConfig(resolution=32)),
        seed=seed,
        device=CPU,
    )


def _same(a, b) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _same(x, y)
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    else:
        assert a == b


def test_a_checkpoint_restores_everything_sac_learns_from(tmp_path: Path) -> None:
    trained = _model()
    trained.learn(60)
    path = tmp_path / "seed-0.pt"
    train_rl.save_sac(trained, path, {"note": "record"})
    fresh = _model(seed=1)
    state = torch.load(path, weights_only=True)  # plain tensors: nothing unpickled
    train_rl.restore_sac(fresh, state)
    assert json.loads(state["record"]) == {"note": "record"}
    _same(fresh.policy.state_dict(), trained.policy.state_dict())
    _same(fresh.actor.optimizer.state_dict(), trained.actor.optimizer.state_dict())
    _same(fresh.critic.optimizer.state_dict(), trained.critic.optimizer.state_dict())
    _same(fresh.ent_coef_optimizer.state_dict(), trained.ent_coef_optimizer.state_dict())
    assert torch.equal(fresh.log_ent_coef, trained.log_ent_coef)
    assert (fresh.num_timesteps, fresh._n_updates) == (trained.num_timesteps, trained._n_updates) == (60, 40)
    for name in train_rl.BUFFER_ARRAYS:
        np.testing.assert_array_equal(
            getattr(fresh.replay_buffer, name), getattr(trained.replay_buffer, name)
        )
    assert fresh.replay_buffer.pos == trained.replay_buffer.pos == 60


@pytest.fixture(scope="module")
def rl_store(tmp_path_factory: pytest.TempPathFactory) -> Store:
    store = Store(tmp_path_factory.mktemp("rl_resume") / "data")
    gen_cores.run(store, presets.cores(Preset.tiny), SceneConfig())
    train_estimator.run(store, "cores@latest", presets.estimator(Preset.tiny), device=CPU, resume=False)
    return store


def _train(store: Store, *extra: str) -> subprocess.Popen:
    command = [str(Path(sys.executable).with_name("roboninja")), "train-policy", "--kind", "rl"]
    command += ["--preset", "tiny", "--seed", "7", "--data-dir", str(store.root), "--json", *extra]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_a_killed_rl_training_resumes_from_its_checkpoint(rl_store: Store, tmp_path: Path) -> None:
    logs = tmp_path / "tb"
    first = _train(rl_store, "--tensorboard", str(logs))
    deadline = time.monotonic() + 300
    checkpoints: list[Path] = []
    while not checkpoints and first.poll() is None and time.monotonic() < deadline:
        checkpoints = list((rl_store.root / RUNS_DIR).glob("train-policy-*/seed-7.pt"))
        time.sleep(0.01)
    os.kill(first.pid, signal.SIGKILL)
    first.wait()
    assert checkpoints, "no checkpoint appeared before the run ended"
    saved = torch.load(checkpoints[0], weights_only=True)["num_timesteps"]
    assert 0 < saved < presets.rl(Preset.tiny).steps

    second = _train(rl_store, "--tensorboard", str(logs))
    out, err = second.communicate(timeout=600)
    assert second.returncode == 0, err[-2000:]
    result = json.loads(out)
    [seed] = result["training"]["per_seed"]
    assert seed["resumed_at_step"] >= saved
    ds = rl_store.open(result["ref"])
    run_id = ds.attrs["run"]["id"]
    assert not (rl_store.root / RUNS_DIR / f"train-policy-{run_id}").exists()  # committed: cleaned up

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    folders = {p.name: p for p in logs.iterdir()}
    assert f"train-policy-rl-{run_id}" in folders  # the stage's hyper-parameters and scores
    sb3 = [p for name, p in folders.items() if name.startswith(f"train-policy-rl-{run_id}-seed7")]
    assert sb3, sorted(folders)
    events = EventAccumulator(str(sb3[0]))
    events.Reload()
    assert "train/critic_loss" in events.Tags()["scalars"]


def test_no_resume_starts_over(rl_store: Store) -> None:
    settings = RLSettings(steps=60, held_out=1, learning_starts=20, buffer_size=60, batch_size=8)
    run = train_rl.run(rl_store, "cores@latest", "estimator@latest", settings, device=CPU, resume=False)
    [seed] = rl_store.open(run.ref).attrs["training"]["per_seed"]
    assert "resumed_at_step" not in seed

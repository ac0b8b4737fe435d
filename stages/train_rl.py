"""Stage train-policy --kind rl: cores + estimator → a `policy` version of kind "rl" (paper §V-A).

SAC (stable-baselines3) learns in `rl.gym_env.CuttingEnv` on the train cores, except a few
held out to pick the best of the preset's seeds (the paper trained 3 seeds and reported the
best): each seed's deterministic policy runs under the evaluation's own executor
(`closed_loop.run_episodes`, geometric env, default `LoopConfig`) on the held-out cores, and
the highest mean cut mass is kept. The version stores `SACPolicy.state_dict()` as one array
per tensor (never SB3's cloudpickled zip) and, as `history/train_loss`, SAC's critic loss in
100 chunks of training. A version with the same parents and parameters is reused.

A killed run resumes: each seed saves, six times over its steps, everything SAC learns from
(networks, the three Adam states, the entropy coefficient, the replay buffer, the step count)
as plain tensors in the store's `.runs/` (`--no-resume` starts over), and a finished seed keeps
its policy there until the version is committed. A resumed seed starts a fresh episode where the
kill cut one short, so it is not bit-identical to an uninterrupted run; each seed's
`resumed_at_step` in `training.per_seed` records where it went on. With `--tensorboard DIR` SB3 writes its own curves
(`train/critic_loss`, `rollout/ep_rew_mean`, …) and the stage the hyper-parameters and scores.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.sac.policies import SACPolicy

from ninja_cli.config import ImageConfig, SceneConfig
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.models import check_same_resolution, image_of, load_network
from ninja_cli.evaluation.closed_loop import EstimateFn, LoopConfig, estimator_fn, run_episodes
from ninja_cli.evaluation.envs.geometric import GeometricEnv
from ninja_cli.evaluation.episode_metrics import episode_metrics
from ninja_cli.evaluation.methods.rl import RLMethod
from ninja_cli.learning.estimation import Estimator
from ninja_cli.learning.nets.precision import Precision, described, resolve
from ninja_cli.learning.nets.tensorboard import training_log
from ninja_cli.learning.nets.training import load_checkpoint, save_checkpoint
from ninja_cli.learning.rl.energy import EnergyModel
from ninja_cli.learning.rl.gym_env import CuttingEnv
from ninja_cli.learning.rl.networks import SACNetConfig, architecture, policy_kwargs, resolution_for
from ninja_cli.learning.rl.sac import UPDATE, LeanSAC, plain_state
from ninja_cli.learning.settings import RLSettings
from ninja_cli.store import Dataset, Store, writer
from ninja_cli.store.runs import RunDir
from ninja_cli.store.store import find_matching
from stages import Progress

STAGE = "train-policy"
KIND = "rl"
LOSS_CHUNKS = 100  # points of the stored critic-loss curve
# SAC alternates one env step (batch-1 inference) with one gradient step on a small batch: on the
# 2-core machine, loaded, one gradient step (batch 128, 64 px) took 132 ms on one torch thread
# and 300–980 ms on two, and batch-2 closed-loop inference was ~10× slower on two; so the stage
# runs on one thread.
CPU_THREADS = 1
CHECKPOINTS = 6  # per seed: a kill loses at most a sixth of a seed's steps
BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def with_seed(settings: RLSettings, seed: int | None) -> RLSettings:
    return settings if seed is None else dataclasses.replace(settings, seed=seed)


@dataclass(frozen=True)
class RLSummary:
    ref: str
    seconds: float
    reused: bool
    validation: dict
    training: dict


def split_train(cores: CoreSet, held_out: int) -> tuple[list[int], list[int]]:
    """(cores to learn on, cores to pick the seed on): the last `held_out` train cores are held
    out, keeping at least one to learn on; with a single train core it serves as both."""
    train = cores.train_indices()
    k = min(held_out, len(train) - 1)
    if k <= 0:
        return train, train
    return train[:-k], train[-k:]


def closed_loop_scores(
    method: RLMethod, contours: list[np.ndarray], estimate: EstimateFn, scene: SceneConfig
) -> dict[str, float]:
    """Mean completion, cut mass, collision ratio and collisions of `method` on `contours`,
    geometric env, the evaluation's executor and limits."""
    episodes = run_episodes(method, GeometricEnv(scene), estimate, contours, scene, LoopConfig())
    rows = [episode_metrics(ep, c, scene) for ep, c in zip(episodes, contours, strict=True)]
    keys = ("completion", "cut_mass", "collision_ratio", "collisions", "moves")
    return {k: float(np.mean([r[k] for r in rows])) for k in keys} | {"episodes": len(rows)}


class _Record(BaseCallback):
    """Progress, per-episode outcomes and the critic loss in chunks, read from SB3 as it trains."""

    def __init__(
        self, total: int, label: str, on_step: Progress | None, checkpoint: Path | None = None
    ) -> None:
        super().__init__()
        self.total, self.label, self.progress = total, label, on_step
        self.chunk = max(1, total // LOSS_CHUNKS)
        self.losses: list[float] = []
        self.chunk_losses: list[float] = []
        self.episodes: list[dict[str, Any]] = []
        self.checkpoint, self.every = checkpoint, max(1, total // CHECKPOINTS)
        self.next_save = self.every
        self.seconds_before, self.t0 = 0.0, time.perf_counter()
        self.resumed_at: int | None = None

    def state(self) -> dict[str, Any]:
        """What the record has gathered so far, as JSON, for a checkpoint."""
        return {
            "losses": self.losses,
            "chunk_losses": self.chunk_losses,
            "episodes": self.episodes,
            "seconds": self.seconds(),
        }

    def restore(self, state: dict[str, Any], at: int) -> None:
        self.losses, self.chunk_losses = state["losses"], state["chunk_losses"]
        self.episodes, self.seconds_before, self.resumed_at = state["episodes"], state["seconds"], at
        self.next_save = (at // self.every + 1) * self.every
        self.t0 = time.perf_counter()

    def seconds(self) -> float:
        return self.seconds_before + time.perf_counter() - self.t0

    def _on_rollout_end(self) -> None:
        """After a step is stored and before its gradient step: a consistent point to save."""
        done = self.num_timesteps
        if self.checkpoint is not None and self.next_save <= done < self.total:
            save_sac(self.model, self.checkpoint, self.state())
            self.next_save = (done // self.every + 1) * self.every

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"], strict=True):
            if done:
                self.episodes.append(
                    {
                        "return": float(info["episode"]["r"]),
                        "cut_mass": info["cut_mass"],
                        "outcome": info["outcome"],
                    }
                )
        loss = self.model.logger.name_to_value.get("train/critic_loss")
        if loss is not None:
            self.chunk_losses.append(float(loss))
        if self.num_timesteps % self.chunk == 0 and self.chunk_losses:
            self.losses.append(float(np.mean(self.chunk_losses)))
            self.chunk_losses = []
        if self.progress and (self.num_timesteps % 50 == 0 or self.num_timesteps == self.total):
            recent = self.episodes[-20:]
            info = f"cut {np.mean([e['cut_mass'] for e in recent]):.3f}" if recent else ""
            self.progress(self.label, self.num_timesteps, self.total, info)
        return True

    def summary(self) -> dict[str, Any]:
        recent = self.episodes[-20:]
        return {
            "episodes": len(self.episodes),
            "last_20_return": float(np.mean([e["return"] for e in recent])) if recent else 0.0,
            "last_20_cut_mass": float(np.mean([e["cut_mass"] for e in recent])) if recent else 0.0,
            "last_20_completion": float(np.mean([e["outcome"] == "complete" for e in recent]))
            if recent
            else 0.0,
        }


def save_sac(model: SAC, path: Path, record: dict[str, Any]) -> None:
    """Everything SAC goes on learning from, as plain tensors (no pickled objects)."""
    buffer = model.replay_buffer
    assert buffer is not None
    filled = buffer.buffer_size if buffer.full else buffer.pos
    state = {
        "num_timesteps": model.num_timesteps,
        "n_updates": model._n_updates,
        "episode_num": model._episode_num,
        "policy": model.policy.state_dict(),
        "actor_optimizer": model.actor.optimizer.state_dict(),
        "critic_optimizer": model.critic.optimizer.state_dict(),
        "log_ent_coef": model.log_ent_coef.detach().clone(),
        "ent_coef_optimizer": model.ent_coef_optimizer.state_dict(),
        "buffer": {name: torch.from_numpy(getattr(buffer, name)[:filled].copy()) for name in BUFFER_ARRAYS},
        "buffer_pos": buffer.pos,
        "buffer_full": buffer.full,
        "record": json.dumps(record),
    }
    save_checkpoint(path, state)


def restore_sac(model: SAC, state: dict[str, Any]) -> None:
    """The inverse of `save_sac` on a freshly built model of the same settings."""
    model.policy.load_state_dict(state["policy"])
    model.actor.optimizer.load_state_dict(state["actor_optimizer"])
    model.critic.optimizer.load_state_dict(state["critic_optimizer"])
    with torch.no_grad():
        model.log_ent_coef.copy_(state["log_ent_coef"])
    model.ent_coef_optimizer.load_state_dict(state["ent_coef_optimizer"])
    buffer = model.replay_buffer
    assert buffer is not None
    for name in BUFFER_ARRAYS:
        values = state["buffer"][name].numpy()
        getattr(buffer, name)[: len(values)] = values
    buffer.pos, buffer.full = int(state["buffer_pos"]), bool(state["buffer_full"])
    model.num_timesteps, model._n_updates = int(state["num_timesteps"]), int(state["n_updates"])
    model._episode_num = int(state["episode_num"])


def train_seed(
    seed: int,
    settings: RLSettings,
    net: SACNetConfig,
    env: CuttingEnv,
    device: torch.device,
    on_step: Progress | None,
    run_dir: RunDir | None = None,
    tensorboard: Path | None = None,
) -> tuple[SAC, _Record, float]:
    """One SAC run, resumed from `run_dir`'s checkpoint of this seed if it holds one, or taken
    whole from its finished policy there; returns the model, its record and the wall time."""
    model = LeanSAC(
        SACPolicy,
        env,
        learning_rate=settings.learning_rate,
        buffer_size=settings.buffer_size,
        learning_starts=settings.learning_starts,
        batch_size=settings.batch_size,
        tau=settings.tau,
        gamma=settings.gamma,
        train_freq=settings.train_freq,
        gradient_steps=settings.gradient_steps,
        policy_kwargs=policy_kwargs(net),
        seed=seed,
        device=device,
        tensorboard_log=str(tensorboard) if tensorboard is not None else None,
    )
    finished = run_dir.path / f"seed-{seed}-done.pt" if run_dir else None
    checkpoint = run_dir.path / f"seed-{seed}.pt" if run_dir else None
    record = _Record(settings.steps, f"rl policy seed {seed}", on_step, checkpoint)
    if finished is not None and finished.is_file():
        state = load_checkpoint(finished, device)
        model.policy.load_state_dict(state["policy"])
        record.restore(json.loads(state["record"]), int(state["num_timesteps"]))
        return model, record, record.seconds_before
    if checkpoint is not None and checkpoint.is_file():
        state = load_checkpoint(checkpoint, device)
        restore_sac(model, state)
        record.restore(json.loads(state["record"]), model.num_timesteps)
    # SB3 logs only when it dumps (every 4 episodes here), and only with --tensorboard; the
    # callback reads each critic loss before a dump clears it.
    model.learn(
        settings.steps - model.num_timesteps,
        callback=record,
        log_interval=4 if tensorboard is not None else None,
        tb_log_name=f"{STAGE}-rl-{run_dir.run_id if run_dir else 'run'}-seed{seed}",
        reset_num_timesteps=record.resumed_at is None,
    )
    if finished is not None and checkpoint is not None:
        state = {"policy": model.policy.state_dict(), "num_timesteps": model.num_timesteps}
        save_checkpoint(finished, state | {"record": json.dumps(record.state())})
        checkpoint.unlink(missing_ok=True)
    return model, record, record.seconds()


def run(
    store: Store,
    cores_ref: str,
    estimator_ref: str,
    settings: RLSettings,
    *,
    device: torch.device,
    precision: Precision | str = Precision.auto,
    resume: bool = True,
    tensorboard: Path | None = None,
    on_step: Progress | None = None,
) -> RLSummary:
    """`precision`: the estimator's inference inside the training env (SAC's networks are float32)."""
    t0 = time.perf_counter()
    requested, used = precision, resolve(precision, "cpu")
    cores_ds = store.open(cores_ref, expect_kind="cores", verify=True)
    est_ds = store.open(estimator_ref, expect_kind="estimator")
    cores = CoreSet(cores_ds)
    image: ImageConfig = cores.image
    check_same_resolution(image_of(est_ds.attrs), image, est_ds.ref, f"the RL policy of {cores_ds.ref}")
    net = SACNetConfig(resolution=resolution_for(image, settings.env.max_resolution))
    energy = EnergyModel()
    params = {
        "kind": KIND,
        "sac": asdict(settings),
        "net": asdict(net),
        "energy": asdict(energy),
        "precision": used.value,
        "update": UPDATE,
    }
    existing = find_matching(store, "policy", STAGE, params, [cores_ds, est_ds])
    if existing is not None:
        return RLSummary(existing.ref, 0.0, True, existing.attrs["validation"], existing.attrs["training"])
    run_dir = RunDir(store, STAGE, {"cores": cores_ds.as_parent(), "estimator": est_ds.as_parent(), **params})
    if not resume:
        run_dir.remove()
        run_dir = RunDir(
            store, STAGE, {"cores": cores_ds.as_parent(), "estimator": est_ds.as_parent(), **params}
        )
    with torch_threads(CPU_THREADS), training_log(tensorboard, f"{STAGE}-rl-{run_dir.run_id}") as log:
        kept, per_seed, validation = train_and_validate(
            cores, est_ds, settings, net, energy, device, used, on_step, run_dir, tensorboard
        )
        log.hparams(params, validation)
    model, record = kept
    learn, held = split_train(cores, settings.held_out)
    best = next(s for s in per_seed if s["kept"])
    training = {
        "algorithm": "SAC (stable-baselines3)",
        "steps": settings.steps,
        "seconds": float(sum(s["seconds"] for s in per_seed)),
        "seeds": [s["seed"] for s in per_seed],
        "kept_seed": best["seed"],
        "per_seed": per_seed,
        "learn_cores": learn,
        "held_out_cores": held,
    }
    state = plain_state(model.policy)
    with writer(store, "policy", stage=STAGE, params=params, parents=[cores_ds, est_ds]) as w:
        for name, array in state.items():
            w.array(f"weights/{name}", array, compress=False)
        w.array("history/train_loss", np.asarray(record.losses, np.float64))
        w.array("history/val_loss", np.zeros(0))
        w.attrs.update(
            architecture=architecture(net),
            tensors=list(state),
            training=training,
            image=asdict(image),
            scene=asdict(cores.scene),
            kind=KIND,
            validation=validation,
            precision=described(used, requested, "cpu"),
            run={"id": run_dir.run_id, "tensorboard": str(tensorboard) if tensorboard else None},
        )
    assert w.dataset is not None
    run_dir.remove()
    return RLSummary(w.dataset.ref, time.perf_counter() - t0, False, validation, training)


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block on `n` torch threads, then restore the caller's count."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def train_and_validate(
    cores: CoreSet,
    est_ds: Dataset,
    settings: RLSettings,
    net: SACNetConfig,
    energy: EnergyModel,
    device: torch.device,
    precision: Precision,
    on_step: Progress | None,
    run_dir: RunDir | None = None,
    tensorboard: Path | None = None,
) -> tuple[tuple[SAC, _Record], list[dict[str, Any]], dict[str, dict[str, float]]]:
    """Train every seed and keep the best on the held-out cores: ((model, its record), per-seed
    summaries, the kept policy's closed-loop scores on the held-out and eval cores)."""
    image, scene = cores.image, cores.scene
    learn, held = split_train(cores, settings.held_out)
    estimate = estimator_fn(Estimator(load_network(est_ds), image, precision=precision), image)
    learn_contours = [cores.contour(i) for i in learn]
    held_contours = [cores.contour(i) for i in held]
    runs, per_seed = [], []
    for k in range(settings.seeds):
        seed = settings.seed + k
        env = CuttingEnv(learn_contours, estimate, image, scene, settings.env, energy)
        model, record, seconds = train_seed(seed, settings, net, env, device, on_step, run_dir, tensorboard)
        score = closed_loop_scores(RLMethod(model.policy, image, scene), held_contours, estimate, scene)
        runs.append((model, record))
        resumed = {"resumed_at_step": record.resumed_at} if record.resumed_at is not None else {}
        per_seed.append({"seed": seed, "seconds": seconds, "held_out": score, **record.summary(), **resumed})
    kept = int(np.argmax([s["held_out"]["cut_mass"] for s in per_seed]))
    for k, s in enumerate(per_seed):
        s["kept"] = k == kept
    validation = {"held_out": per_seed[kept]["held_out"]}
    evaluation = cores.indices("eval")
    if evaluation:
        method = RLMethod(runs[kept][0].policy, image, scene)
        contours = [cores.contour(i) for i in evaluation]
        validation["eval"] = closed_loop_scores(method, contours, estimate, scene)
    return runs[kept], per_seed, validation

"""Stage train-policy --kind rl: cores + estimator → a `policy` version of kind "rl" (paper §V-A).

SAC (stable-baselines3) learns in `rl.gym_env.CuttingEnv` on the train cores, except a few
held out to pick the best of the preset's seeds (the paper trained 3 seeds and reported the
best): each seed's deterministic policy runs under the evaluation's own executor
(`closed_loop.run_episodes`, geometric env, default `LoopConfig`) on the held-out cores, and
the highest mean cut mass is kept. The version stores `SACPolicy.state_dict()` as one array
per tensor (never SB3's cloudpickled zip) and, as `history/train_loss`, SAC's critic loss in
100 chunks of training. A version with the same parents and parameters is reused.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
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
from ninja_cli.learning.rl.energy import EnergyModel
from ninja_cli.learning.rl.gym_env import CuttingEnv
from ninja_cli.learning.rl.networks import SACNetConfig, architecture, policy_kwargs, resolution_for
from ninja_cli.learning.settings import RLSettings
from ninja_cli.store import Dataset, Store, writer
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

    def __init__(self, total: int, label: str, on_step: Progress | None) -> None:
        super().__init__()
        self.total, self.label, self.progress = total, label, on_step
        self.chunk = max(1, total // LOSS_CHUNKS)
        self.losses: list[float] = []
        self.chunk_losses: list[float] = []
        self.episodes: list[dict[str, Any]] = []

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


def train_seed(
    seed: int,
    settings: RLSettings,
    net: SACNetConfig,
    env: CuttingEnv,
    device: torch.device,
    on_step: Progress | None,
) -> tuple[SAC, _Record, float]:
    """One SAC run; returns the model, what the callback recorded and the wall time."""
    model = SAC(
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
    )
    record = _Record(settings.steps, f"rl policy seed {seed}", on_step)
    t0 = time.perf_counter()
    model.learn(settings.steps, callback=record, log_interval=None)  # no dumps: the callback reads the loss
    return model, record, time.perf_counter() - t0


def run(
    store: Store,
    cores_ref: str,
    estimator_ref: str,
    settings: RLSettings,
    *,
    device: torch.device,
    precision: Precision | str = Precision.auto,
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
    }
    existing = find_matching(store, "policy", STAGE, params, [cores_ds, est_ds])
    if existing is not None:
        return RLSummary(existing.ref, 0.0, True, existing.attrs["validation"], existing.attrs["training"])
    with torch_threads(CPU_THREADS):
        kept, per_seed, validation = train_and_validate(
            cores, est_ds, settings, net, energy, device, used, on_step
        )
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
    state = model.policy.state_dict()
    with writer(store, "policy", stage=STAGE, params=params, parents=[cores_ds, est_ds]) as w:
        for name, tensor in state.items():
            w.array(f"weights/{name}", tensor.detach().cpu().numpy(), compress=False)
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
        )
    assert w.dataset is not None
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
        model, record, seconds = train_seed(seed, settings, net, env, device, on_step)
        score = closed_loop_scores(RLMethod(model.policy, image, scene), held_contours, estimate, scene)
        runs.append((model, record))
        per_seed.append({"seed": seed, "seconds": seconds, "held_out": score, **record.summary()})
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

"""Stage evaluate: every method in the closed loop on every core of the splits asked for →
an `evaluation` version, and the paper's Table I.

Resumable like optimize-demos: each finished job (one method on a few cores) is saved at once
in a run area keyed by what determines the episodes (cores, estimator, environment, loop
parameters); the part names carry the method and its model's hash, so a rerun, or a run
with fewer or more methods, only does what is missing.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np

from ninja_cli import presets
from ninja_cli.compute.executors import Executor, run_jobs
from ninja_cli.config import Preset, to_params
from ninja_cli.datasets.coreset import CoreSet, select_cores
from ninja_cli.datasets.episodes import episode_from, write_episodes
from ninja_cli.datasets.models import network_payload
from ninja_cli.errors import NinjaError
from ninja_cli.evaluation.closed_loop import OUTCOMES, LoopConfig
from ninja_cli.evaluation.envs.geometric import COLLISION_RULES
from ninja_cli.evaluation.episode_metrics import METRIC_NAMES, summarize
from ninja_cli.evaluation.factory import (
    METHODS,
    Models,
    method_payload,
    resolve_models,
)
from ninja_cli.evaluation.jobs import default_batch, metrics_of, run_job
from ninja_cli.geometry.raster import MASK_RULE
from ninja_cli.learning.nets.precision import Precision, described, resolve
from ninja_cli.sim.config import SimConfig
from ninja_cli.store import Dataset, Store, writer
from ninja_cli.store.commit import DatasetWriter
from ninja_cli.store.runs import RunDir
from ninja_cli.store.store import find_matching
from stages import Progress

ENVS = ("geometric", "mpm")


@dataclass(frozen=True)
class RunSettings:
    executor: Executor = Executor.local
    workers: int = 1
    ray_address: str | None = None
    batch: int | None = None  # episodes per job; default: the env's


@dataclass
class EvaluationSummary:
    ref: str
    env: str
    splits: list[str]
    methods: list[str]
    episodes: int
    resumed: int
    table: dict[str, dict[str, dict[str, float]]]
    seconds: float = 0.0
    models: dict[str, str] = field(default_factory=dict)
    reused: bool = False
    collision: str = "blade"


def parse_methods(text: str) -> list[str]:
    if text.strip() == "all":
        return list(METHODS)
    names = [m.strip().replace("-", "_") for m in text.split(",") if m.strip()]
    unknown = [m for m in names if m not in METHODS]
    if unknown or not names:
        raise NinjaError(
            f"unknown method(s) {', '.join(unknown) or text!r}; choose from all, {', '.join(METHODS)}"
        )
    return list(dict.fromkeys(names))


@dataclass(frozen=True)
class EvaluationRequest:
    """What to evaluate: `methods` on the cores of `splits` in `env`, with these models and loop.
    `precision`: the networks' inference format (it can flip a near-tie action, so it is part of
    the identity). `collision`: the env's rule, `blade` (whole swept blade) or `tip` (the paper's
    Table I). `limit`: at most this many cores per split (`coreset.spread_first`; None or 0: all)."""

    cores: str
    methods: list[str]
    splits: list[str]
    env: str
    preset: Preset
    estimator: str = "estimator@latest"
    policy: str | None = None
    loop: LoopConfig = field(default_factory=LoopConfig)
    precision: Precision | str = Precision.auto
    collision: str = "blade"
    limit: int | None = None

    def __post_init__(self) -> None:
        if self.collision not in COLLISION_RULES:
            raise NinjaError(
                f"unknown collision rule {self.collision!r}; choose from {', '.join(COLLISION_RULES)}"
            )
        if self.env not in ENVS:
            raise NinjaError(f"unknown env {self.env!r}; choose from {', '.join(ENVS)}")


@dataclass(frozen=True)
class EpisodeResult:
    """One finished episode as its run part holds it: the method, the core and its split, and the
    episode's arrays with its metrics (`jobs.run_job`)."""

    method: str
    core: int
    split: str
    arrays: dict[str, np.ndarray]


def table_i(results: list[EpisodeResult], methods: list[str], splits: list[str]) -> dict:
    """The paper's Table I: method → split → metric means and their 95% intervals."""
    return {
        m: {
            s: summarize([metrics_of(r.arrays) for r in results if r.method == m and r.split == s])
            for s in splits
        }
        for m in methods
    }


def stored_params(request: EvaluationRequest, sim: SimConfig | None, used: Precision) -> dict:
    """The evaluation's params: what an identical committed one must match to be reused."""
    return {
        "methods": request.methods,
        "splits": request.splits,
        "env": request.env,
        "preset": request.preset.value,
        "sim": to_params(sim) if sim is not None else None,
        "loop": to_params(request.loop),
        "precision": used.value,
        "masks": MASK_RULE,  # NN's database
        "collision": request.collision,
        "limit": request.limit or None,
    }


@dataclass
class _Plan:
    """What `run` and `run_ahead` share: a request's models, cores and run area, and its jobs
    not yet done (one method on a few cores each)."""

    models: Models
    per_split: dict[str, list[int]]
    indices: list[int]
    batch: int
    run_dir: RunDir
    jobs: list[dict]
    resumed: int

    def part_key(self, method: str, core: int) -> str:
        return part_key(method, self.models, core)


def part_key(method: str, models: Models, core: int) -> str:
    return f"{method}-{models.key(method)}-{core:05d}"


def _models(
    store: Store, request: EvaluationRequest, given: Mapping[str, Dataset] | None = None
) -> tuple[Dataset, CoreSet, dict, Models]:
    cores_ds = store.open(request.cores, expect_kind="cores", verify=True)
    cores = CoreSet(cores_ds)
    per_split = select_cores(cores, request.splits, request.limit)
    models = resolve_models(store, request.methods, request.estimator, request.policy, cores.image, given)
    return cores_ds, cores, per_split, models


def _plan(
    store: Store,
    request: EvaluationRequest,
    settings: RunSettings,
    opened: tuple[Dataset, CoreSet, dict, Models],
    used: Precision,
) -> _Plan:
    cores_ds, cores, per_split, models = opened
    env, scene = request.env, cores.scene
    sim = presets.simulator(request.preset) if env == "mpm" else None
    identity = {
        "cores": cores_ds.as_parent(),
        "estimator": models.estimator.as_parent(),
        "env": env,
        "sim": to_params(sim) if sim is not None else None,
        "loop": to_params(request.loop),
        "scene": to_params(scene),
        "precision": used.value,
        "masks": MASK_RULE,
        "collision": request.collision,
    }
    run_dir = RunDir(store, "evaluate", identity)
    done = run_dir.done()
    indices = [i for s in request.splits for i in per_split[s]]
    batch = settings.batch or default_batch(env, len(indices), settings.workers)
    context = {
        "estimator": network_payload(models.estimator),
        "env": env,
        "sim": sim,
        "batch": batch,
        "loop": request.loop,
        "scene": scene,
        # one torch thread per job when jobs run side by side: measured here, a second thread
        # competing with another process made each policy call 12× slower (165 vs 14 ms); alone, a
        # job keeps torch's threads (a geometric episode: 0.095 s with 2 threads against 0.132 with 1)
        "threads": 1 if settings.workers > 1 else 0,
        "precision": used,
        "collision": request.collision,
    }
    jobs, resumed = [], 0
    for method in request.methods:
        pending = [i for i in indices if part_key(method, models, i) not in done]
        resumed += len(indices) - len(pending)
        payload = method_payload(method, models) if pending else {}
        for k in range(0, len(pending), batch):
            chunk = pending[k : k + batch]
            jobs.append(
                context
                | {
                    "method": method,
                    "method_key": models.key(method),
                    "payload": payload,
                    "core_indices": chunk,
                    "contours": [cores.contour(i) for i in chunk],
                }
            )
    return _Plan(models, per_split, indices, batch, run_dir, jobs, resumed)


def run_ahead(
    store: Store,
    request: EvaluationRequest,
    settings: RunSettings,
    policies: Mapping[str, Dataset] | None = None,
) -> Iterator[tuple[int, int]]:
    """Run the pending episodes of `request` in this process, one job at a time, and save them
    in the run area `run` resumes from; yields (episodes done, episodes pending) after each job,
    so the caller can stop between jobs. `settings` must be those `run` will get: they decide
    the jobs' batches and torch threads, so these episodes are the ones `run` would make.
    `policies`: method → the policy to use instead of the store's newest of its kind, such as
    one staged but not yet published; its episodes are filed under its content hash, so `run`
    resumes them once that version is the newest. Nothing is committed."""
    used = resolve(request.precision, "cpu")
    plan = _plan(store, request, settings, _models(store, request, policies), used)
    pending, finished = sum(len(job["core_indices"]) for job in plan.jobs), 0
    for job in plan.jobs:
        for arrays, meta in run_job(**job):
            plan.run_dir.save_part(plan.part_key(job["method"], meta["core_index"]), arrays, meta)
            finished += 1
        yield finished, pending


@dataclass
class _Pending:
    """One request of `run_many` that has episodes to run or to commit."""

    request: EvaluationRequest
    plan: _Plan
    cores: CoreSet
    params: dict
    parents: list[Dataset]
    models_used: dict[str, str]
    label: str
    finished: int = 0


def _prepare(
    store: Store, request: EvaluationRequest, settings: RunSettings, commit: bool
) -> EvaluationSummary | _Pending:
    """The committed evaluation `request` asks for, if an identical one exists, or its plan."""
    t0 = time.perf_counter()
    used = resolve(request.precision, "cpu")
    opened = _models(store, request)
    cores_ds, cores, _, models = opened
    sim = presets.simulator(request.preset) if request.env == "mpm" else None
    params = stored_params(request, sim, used)
    parents = [cores_ds, models.estimator, *models.policies.values()]
    if models.nn_demos is not None:
        parents.append(models.nn_demos.dataset)
    models_used = {"estimator": models.estimator.ref} | {m: ds.ref for m, ds in models.policies.items()}
    existing = find_matching(store, "evaluation", "evaluate", params, parents) if commit else None
    if existing is not None:
        return EvaluationSummary(
            existing.ref,
            request.env,
            request.splits,
            request.methods,
            int(existing.group["meta/method"].shape[0]),
            0,
            existing.attrs["table"],
            time.perf_counter() - t0,
            models_used,
            reused=True,
            collision=request.collision,
        )
    plan = _plan(store, request, settings, opened, used)
    label = f"evaluate ({request.env}, {request.collision})"
    return _Pending(request, plan, cores, params, parents, models_used, label, plan.resumed)


def _finish(
    store: Store, pending: _Pending, settings: RunSettings, commit: bool, t0: float
) -> EvaluationSummary:
    """Table I from the run area, and its evaluation version committed (unless not `commit`)."""
    request, plan = pending.request, pending.plan
    splits, methods = request.splits, request.methods
    split_of = {i: s for s in splits for i in plan.per_split[s]}
    results = [
        EpisodeResult(m, i, split_of[i], plan.run_dir.load_part(plan.part_key(m, i))[0])
        for m in methods
        for i in plan.indices
    ]
    table = table_i(results, methods, splits)
    summary = EvaluationSummary(
        ref="",
        env=request.env,
        splits=splits,
        methods=methods,
        episodes=len(results),
        resumed=plan.resumed,
        table=table,
        models=pending.models_used,
        collision=request.collision,
    )
    if commit:
        run_params = to_params(settings) | {"executor": settings.executor.value, "batch": plan.batch}
        with writer(
            store, "evaluation", stage="evaluate", params=pending.params, parents=pending.parents
        ) as w:
            write_evaluation(w, results, request, table, pending.cores, run_params)
            w.attrs.update(precision=described(resolve(request.precision, "cpu"), request.precision, "cpu"))
        assert w.dataset is not None
        summary.ref = w.dataset.ref
        plan.run_dir.remove()
    summary.seconds = time.perf_counter() - t0
    return summary


def run_many(
    store: Store,
    requests: list[EvaluationRequest],
    settings: RunSettings,
    *,
    on_step: Progress | None = None,
    commit: bool = True,
) -> list[EvaluationSummary]:
    """Evaluate every request and commit an `evaluation` version each (unless `commit` is False,
    for ablation sweeps), in their order. Their jobs share one pool of workers, the simulated
    ones first: one start-up for all, and no worker idle at the end of one evaluation while the
    other finishes its last job. An identical committed evaluation (same models, cores, env and
    parameters, however it was scheduled) is reused, not rerun."""
    t0 = time.perf_counter()
    prepared = [_prepare(store, r, settings, commit) for r in requests]
    pending = [p for p in prepared if isinstance(p, _Pending)]
    if len({p.plan.run_dir.path for p in pending}) < len(pending):
        # the first to commit would remove the run area the other still reads
        raise NinjaError("evaluate each env and collision rule once per call")
    owner = {id(job): p for p in pending for job in p.plan.jobs}
    jobs = sorted((job for p in pending for job in p.plan.jobs), key=lambda job: job["env"] != "mpm")
    if on_step:
        for p in pending:
            on_step(p.label, p.finished, len(p.request.methods) * len(p.plan.indices))

    def job_progress(message: tuple) -> None:
        method, chunk, moves, ended = message
        if on_step:
            on_step(f"  {method} cores {chunk[0]}–{chunk[-1]}", ended, len(chunk), f"{moves} moves")

    for job, parts in run_jobs(
        run_job,
        jobs,
        executor=settings.executor,
        workers=settings.workers,
        ray_address=settings.ray_address,
        on_progress=job_progress,
    ):
        p = owner[id(job)]
        for arrays, meta in parts:
            p.plan.run_dir.save_part(p.plan.part_key(job["method"], meta["core_index"]), arrays, meta)
        p.finished += len(parts)
        if on_step:
            on_step(p.label, p.finished, len(p.request.methods) * len(p.plan.indices))
    return [
        p if isinstance(p, EvaluationSummary) else _finish(store, p, settings, commit, t0) for p in prepared
    ]


def run(
    store: Store,
    request: EvaluationRequest,
    settings: RunSettings,
    *,
    on_step: Progress | None = None,
    commit: bool = True,
) -> EvaluationSummary:
    """`run_many` of one request."""
    return run_many(store, [request], settings, on_step=on_step, commit=commit)[0]


def write_evaluation(
    w: DatasetWriter,
    results: list[EpisodeResult],
    request: EvaluationRequest,
    table: dict,
    cores: CoreSet,
    run_params: dict,
) -> None:
    """Stack the episodes (method-major, then split, then core) into the ReplayBuffer layout."""
    methods, splits = request.methods, request.splits
    order = sorted(results, key=lambda r: (methods.index(r.method), splits.index(r.split), r.core))
    eps = [episode_from(r.arrays, cores.scene) for r in order]
    write_episodes(w, eps, OUTCOMES, cores.image.resolution)
    w.array("meta/core_index", np.array([r.core for r in order], np.int64), compress=False)
    w.array("meta/split", np.array([splits.index(r.split) for r in order], np.int8), compress=False)
    w.array("meta/method", np.array([methods.index(r.method) for r in order], np.int8), compress=False)
    w.array("meta/metrics", np.stack([r.arrays["metrics"] for r in order]).astype(np.float64))
    w.attrs.update(
        methods=list(methods),
        outcomes=list(OUTCOMES),
        splits=list(splits),
        metric_names=list(METRIC_NAMES),
        env=request.env,
        table=table,
        image=to_params(cores.image),
        scene=to_params(cores.scene),
        settings={"loop": to_params(request.loop), "run": run_params},
    )

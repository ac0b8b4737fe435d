"""Stage evaluate: every method in the closed loop on every core of the splits asked for →
an `evaluation` version, and the paper's Table I.

Resumable like optimize-demos: each finished job (one method on a few cores) is saved at once
in a run area keyed by what determines the episodes (cores, estimator, environment, loop
parameters); the part names carry the method and its model's hash, so a rerun, or a run
with fewer or more methods, only does what is missing.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ninja_cli.closed_loop import OUTCOMES, Episode, LoopConfig, estimator_fn, run_episodes
from ninja_cli.config import Preset, SceneConfig, to_params
from ninja_cli.demos import DemoSet
from ninja_cli.envs.geometric import COLLISION_RULES
from ninja_cli.episode_metrics import METRIC_NAMES, episode_metrics, summarize
from ninja_cli.errors import NinjaError
from ninja_cli.executors import Executor, run_jobs
from ninja_cli.geometry.coreset import CoreSet
from ninja_cli.geometry.raster import MASK_RULE
from ninja_cli.models import check_same_resolution, image_of, network_from_payload, network_payload
from ninja_cli.nets.precision import Precision, described, resolve
from ninja_cli.sim.config import SimConfig, sim_preset
from ninja_cli.store import Dataset, Store, writer
from ninja_cli.store.refs import Ref
from ninja_cli.store.runs import RunDir
from ninja_cli.store.store import find_matching

METHODS = ("roboninja", "non_adaptive", "greedy", "nn", "rl")
POLICY_KINDS = {"roboninja": "adaptive", "non_adaptive": "non_adaptive", "rl": "rl"}
ENVS = ("geometric", "mpm")
Progress = Callable[..., None]  # (label, done, total, info="")


@dataclass(frozen=True)
class RunSettings:
    executor: Executor = Executor.local
    workers: int = 1
    ray_address: str | None = None
    batch: int | None = None  # episodes per job; default: the env's


@dataclass
class Models:
    """What the methods run on, resolved from the store."""

    estimator: Dataset
    policies: dict[str, Dataset]  # method → policy version (learned methods only)
    nn_cores: CoreSet | None = None
    nn_demos: DemoSet | None = None

    def key(self, method: str) -> str:
        """Which model version a method's episodes depend on (part names carry it)."""
        if method in self.policies:
            return self.policies[method].content_hash[:12]
        if method == "nn" and self.nn_demos is not None:
            return self.nn_demos.dataset.content_hash[:12]
        return "none"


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


def mpm_config(preset: Preset) -> SimConfig:
    """The grid MPM episodes run on: the preset's (quick by default, paper on request)."""
    return sim_preset(preset)


def default_batch(env: str, episodes: int, workers: int) -> int:
    """Geometric episodes are cheap, so one batch per method; MPM scenes of a batch cost the sum of
    their particles even once finished, so a few per job, spread over the workers."""
    if env == "geometric":
        return max(1, episodes)
    return max(1, min(4, math.ceil(episodes / max(1, workers))))


def ancestor(store: Store, ds: Dataset, kind: str) -> Dataset | None:
    """The nearest recorded ancestor of `ds` of `kind`, if it is still in the store."""
    for parent in ds.attrs["parents"]:
        try:
            found = store.open(Ref(parent["kind"], version=parent["version"]))
        except NinjaError:
            continue
        if found.kind == kind:
            return found
        deeper = ancestor(store, found, kind)
        if deeper is not None:
            return deeper
    return None


def latest_policy(store: Store, kind: str) -> Dataset | None:
    for version in reversed(store.versions("policy")):
        ds = store.open(Ref("policy", version=version))
        if ds.attrs.get("kind") == kind:
            return ds
    return None


def resolve_models(
    store: Store, methods: list[str], estimator_ref: str, policy_ref: str | None, image_of_cores
) -> Models:
    """Open every model the methods need; one-line errors for missing or mismatched ones."""
    estimator = store.open(estimator_ref, expect_kind="estimator")
    est_image = image_of(estimator.attrs)
    check_same_resolution(est_image, image_of_cores, estimator.ref, "the cores")
    policies: dict[str, Dataset] = {}
    for method in methods:
        if method not in POLICY_KINDS:
            continue
        kind = POLICY_KINDS[method]
        if method == "roboninja" and policy_ref:
            ds = store.open(policy_ref, expect_kind="policy")
            if ds.attrs.get("kind") != "adaptive":
                raise NinjaError(
                    f"{ds.ref} is a {ds.attrs.get('kind')} policy; --policy takes an adaptive one"
                )
        else:
            ds = latest_policy(store, kind)
            if ds is None:
                how = "roboninja train-policy --kind rl" if kind == "rl" else "roboninja train"
                raise NinjaError(
                    f"method {method} needs a {kind} policy and the store has none; make one with `{how}`"
                )
        check_same_resolution(est_image, image_of(ds.attrs), estimator.ref, ds.ref)
        policies[method] = ds
    models = Models(estimator, policies)
    if "nn" in methods:
        source = (
            policies.get("roboninja")
            or latest_policy(store, "adaptive")
            or latest_policy(store, "non_adaptive")
        )
        demos = ancestor(store, source, "demos") if source is not None else None
        if demos is None and store.versions("demos"):
            demos = store.open("demos@latest")
        if demos is None:
            raise NinjaError(
                "method nn retrieves expert demos and the store has none; make them with `roboninja train`"
            )
        cores = ancestor(store, demos, "cores")
        if cores is None:
            raise NinjaError(f"{demos.ref}: its cores version is gone from the store; nn needs their masks")
        models.nn_cores, models.nn_demos = CoreSet(cores), DemoSet(demos)
        check_same_resolution(
            est_image, models.nn_cores.image, estimator.ref, f"the nn database ({cores.ref})"
        )
    return models


def method_payload(method: str, models: Models) -> dict[str, Any]:
    """Everything a worker needs to rebuild a method, as plain arrays (no store access there)."""
    if method in models.policies:
        return {"network": network_payload(models.policies[method])}
    if method == "nn":
        assert models.nn_cores is not None and models.nn_demos is not None
        from ninja_cli.methods.nn import database_arrays

        return database_arrays(models.nn_cores, models.nn_demos)
    return {}


_CACHE: dict[tuple, Any] = {}


def _cached(key: tuple, make: Callable[[], Any]) -> Any:
    """Per-process reuse of envs, estimators and methods across the jobs a worker runs."""
    if key not in _CACHE:
        _CACHE[key] = make()
    return _CACHE[key]


def build_method(
    method: str,
    payload: dict[str, Any],
    key: str,
    image,
    scene: SceneConfig,
    precision: Precision = Precision.fp32,
) -> Any:
    """`precision` is the learned policies' inference format (already resolved: workers never measure)."""

    def make() -> Any:
        if method in ("roboninja", "non_adaptive"):
            from ninja_cli.methods.learned import PolicyMethod
            from ninja_cli.policy_learning import CuttingPolicy

            policy = CuttingPolicy(
                network_from_payload(payload["network"]), image, scene, precision=precision
            )
            return PolicyMethod(policy, method, adaptive=method == "roboninja")
        if method == "rl":
            from ninja_cli.methods.rl import RLMethod

            return RLMethod.from_payload(payload["network"], image, scene)
        if method == "greedy":
            from ninja_cli.methods.greedy import GreedyMethod

            return GreedyMethod(image, scene)
        from ninja_cli.methods.nn import NNMethod

        return NNMethod.from_arrays(payload, scene)

    return _cached(("method", method, key, precision), make)


def build_env(
    env: str, sim: SimConfig | None, batch: int, scene: SceneConfig, collision: str = "blade"
) -> Any:
    if env == "geometric":
        from ninja_cli.envs.geometric import GeometricEnv

        return GeometricEnv(scene, collision)
    from ninja_cli.envs.mpm import MpmEnv

    assert sim is not None
    config = dataclasses.replace(sim, batch=batch)
    return _cached(("env", repr(config), collision), lambda: MpmEnv(scene, config, collision))


def run_job(
    method: str,
    method_key: str,
    payload: dict[str, Any],
    estimator: dict[str, Any],
    env: str,
    sim: SimConfig | None,
    batch: int,
    core_indices: list[int],
    contours: list[np.ndarray],
    loop: LoopConfig,
    scene: SceneConfig,
    threads: int,
    precision: Precision = Precision.fp32,
    collision: str = "blade",
    progress: Any = None,
) -> list[tuple[dict[str, np.ndarray], dict[str, Any]]]:
    """Run `method` on a few cores in one batch (in a worker); episodes and metrics as parts."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    from ninja_cli.estimation import Estimator

    image = image_of(estimator)
    est = _cached(
        ("estimator", estimator["hash"], precision),
        lambda: Estimator(network_from_payload(estimator), image, precision=precision),
    )
    the_method = build_method(method, payload, method_key, image, scene, precision)
    the_env = build_env(env, sim, batch, scene, collision)

    def on_move(moves: int, finished: int) -> None:
        if progress is not None and moves % 10 == 0:
            progress.put((method, core_indices, moves, finished))

    episodes = run_episodes(the_method, the_env, estimator_fn(est, image), contours, scene, loop, on_move)
    paths = [_forward(ep, scene) for ep in episodes]
    physical = the_env.physical_cut(paths)
    parts = []
    for b, (core, ep) in enumerate(zip(core_indices, episodes, strict=True)):
        cut = float(physical[b]) if physical is not None else float("nan")
        metrics = episode_metrics(ep, contours[b], scene, cut)
        values = np.array([metrics[k] for k in METRIC_NAMES])  # NaN where a metric does not exist
        parts.append((_episode_arrays(ep) | {"metrics": values}, {"core_index": core, "method": method}))
    return parts


def _forward(ep: Episode, scene: SceneConfig) -> np.ndarray:
    from ninja_cli.episode_metrics import forward_path

    return forward_path(np.array([*scene.knife_start, 0.0]), ep.poses[: ep.stop], ep.move[: ep.stop])


EPISODE_ARRAYS = ("poses", "move", "collision", "contact", "energy", "tolerance", "masks", "mask_moves")


def _episode_arrays(ep: Episode) -> dict[str, np.ndarray]:
    return {k: getattr(ep, k) for k in EPISODE_ARRAYS} | {
        "outcome": np.array(OUTCOMES.index(ep.outcome)),
        "stop": np.array(ep.stop),
    }


def _metrics(arrays: dict[str, np.ndarray]) -> dict[str, float]:
    return dict(zip(METRIC_NAMES, arrays["metrics"].tolist(), strict=True))


def _episode_from(arrays: dict[str, np.ndarray]) -> Episode:
    return Episode(
        **{k: arrays[k] for k in EPISODE_ARRAYS if k not in ("outcome", "stop")},
        outcome=OUTCOMES[int(arrays["outcome"])],
        stop=int(arrays["stop"]),
    )


QUICK_MPM_LIMIT = 10  # cores per split: 5 methods × 20 MPM episodes took 206-218 s on 2 AVX2 cores


def default_limit(env: str, preset: Preset) -> int | None:
    """How many cores per split an evaluation takes when the user does not say: the quick preset's
    MPM runs the quick set (the first 10 per split); the geometric env and the other presets, all."""
    return QUICK_MPM_LIMIT if env == "mpm" and preset is Preset.quick else None


def spread_first(cores: CoreSet, indices: list[int], limit: int | None) -> list[int]:
    """The first `limit` of `indices`, taken round-robin over their categories in order (the OOD
    split lists its five categories one after another: its first 10 are 2 of each, not 10
    spline2). Because gen-cores never changes the first k cores of a category when asked for
    more, session 6's quick 8 + 10 are the first cores of today's 50 + 50 set."""
    if limit is None or limit <= 0 or limit >= len(indices):
        return list(indices)
    by_category: dict[str, list[int]] = {}
    for i in indices:
        by_category.setdefault(cores.category(i), []).append(i)
    queues = list(by_category.values())
    picked: list[int] = []
    depth = 0
    while len(picked) < limit:
        picked += [q[depth] for q in queues if depth < len(q)][: limit - len(picked)]
        depth += 1
    return sorted(picked)


def select_cores(cores: CoreSet, splits: list[str], limit: int | None = None) -> dict[str, list[int]]:
    """Core indices per split (at most `limit` each, see `spread_first`); a one-line error naming
    what the cores do have."""
    have = sorted({cores.split(i) for i in range(len(cores))})
    missing = [s for s in splits if not cores.indices(split=s)]
    if missing:
        raise NinjaError(
            f"{cores.dataset.ref} has no {', '.join(repr(s) for s in missing)} cores (it has: {', '.join(have)}); "
            f"use --split {','.join(s for s in have if s != 'train')}"
        )
    return {s: spread_first(cores, cores.indices(split=s), limit) for s in splits}


def run(
    store: Store,
    cores_ref: str,
    methods: list[str],
    splits: list[str],
    env: str,
    preset: Preset,
    settings: RunSettings,
    *,
    estimator_ref: str = "estimator@latest",
    policy_ref: str | None = None,
    loop: LoopConfig | None = None,
    precision: Precision | str = Precision.auto,
    collision: str = "blade",
    limit: int | None = None,
    on_step: Progress | None = None,
    commit: bool = True,
) -> EvaluationSummary:
    """Evaluate `methods` on the cores of `splits` and commit an `evaluation` version (unless
    `commit` is False, for ablation sweeps). An identical committed evaluation (same models,
    cores, env and parameters, however it was scheduled) is reused, not rerun. `precision`: the
    networks' inference format (it can flip a near-tie action, so it is part of the identity).
    `collision`: the env's rule, `blade` (whole swept blade) or `tip` (the paper's Table I).
    `limit`: at most this many cores per split (`spread_first`; None or 0: all)."""
    t0 = time.perf_counter()
    used = resolve(precision, "cpu")
    if collision not in COLLISION_RULES:
        raise NinjaError(f"unknown collision rule {collision!r}; choose from {', '.join(COLLISION_RULES)}")
    loop = loop or LoopConfig()
    if env not in ENVS:
        raise NinjaError(f"unknown env {env!r}; choose from {', '.join(ENVS)}")
    cores_ds = store.open(cores_ref, expect_kind="cores")
    cores = CoreSet(cores_ds)
    per_split = select_cores(cores, splits, limit)
    models = resolve_models(store, methods, estimator_ref, policy_ref, cores.image)
    scene = cores.scene
    sim = mpm_config(preset) if env == "mpm" else None
    params = {
        "methods": methods,
        "splits": splits,
        "env": env,
        "preset": preset.value,
        "sim": to_params(sim) if sim is not None else None,
        "loop": to_params(loop),
        "precision": used.value,
        "masks": MASK_RULE,  # NN's database
        "collision": collision,
        "limit": limit or None,
    }
    parents = [cores_ds, models.estimator, *models.policies.values()]
    if models.nn_demos is not None:
        parents.append(models.nn_demos.dataset)
    models_used = {"estimator": models.estimator.ref} | {m: ds.ref for m, ds in models.policies.items()}
    existing = find_matching(store, "evaluation", "evaluate", params, parents) if commit else None
    if existing is not None:
        g = existing.group
        return EvaluationSummary(
            existing.ref,
            env,
            splits,
            methods,
            int(g["meta/method"].shape[0]),
            0,
            existing.attrs["table"],
            time.perf_counter() - t0,
            models_used,
            reused=True,
            collision=collision,
        )
    identity = {
        "cores": cores_ds.as_parent(),
        "estimator": models.estimator.as_parent(),
        "env": env,
        "sim": to_params(sim) if sim is not None else None,
        "loop": to_params(loop),
        "scene": to_params(scene),
        "precision": used.value,
        "masks": MASK_RULE,
        "collision": collision,
    }
    run_dir = RunDir(store, "evaluate", identity)
    done = run_dir.done()
    indices = [i for s in splits for i in per_split[s]]
    batch = settings.batch or default_batch(env, len(indices), settings.workers)
    estimator_payload = network_payload(models.estimator)
    # one torch thread per job when jobs run side by side: measured here, a second thread competing
    # with another process made each policy call 12× slower (165 vs 14 ms); alone, a job keeps
    # torch's threads (a geometric episode: 0.095 s with 2 threads against 0.132 with 1)
    threads = 1 if settings.workers > 1 else 0

    def part_key(method: str, core: int) -> str:
        return f"{method}-{models.key(method)}-{core:05d}"

    jobs, total, resumed = [], len(methods) * len(indices), 0
    for method in methods:
        pending = [i for i in indices if part_key(method, i) not in done]
        resumed += len(indices) - len(pending)
        payload = method_payload(method, models) if pending else {}
        for k in range(0, len(pending), batch):
            chunk = pending[k : k + batch]
            jobs.append(
                {
                    "method": method,
                    "method_key": models.key(method),
                    "payload": payload,
                    "estimator": estimator_payload,
                    "env": env,
                    "sim": sim,
                    "batch": batch,
                    "core_indices": chunk,
                    "contours": [cores.contour(i) for i in chunk],
                    "loop": loop,
                    "scene": scene,
                    "threads": threads,
                    "precision": used,
                    "collision": collision,
                }
            )
    finished = resumed
    label = f"evaluate ({env})"
    if on_step:
        on_step(label, finished, total)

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
        for arrays, meta in parts:
            run_dir.save_part(part_key(job["method"], meta["core_index"]), arrays, meta)
        finished += len(parts)
        if on_step:
            on_step(label, finished, total)
    results = [(m, i, *run_dir.load_part(part_key(m, i))) for m in methods for i in indices]
    split_of = {i: s for s in splits for i in per_split[s]}
    table = {
        m: {
            s: summarize([_metrics(arrays) for mm, i, arrays, _ in results if mm == m and split_of[i] == s])
            for s in splits
        }
        for m in methods
    }
    summary = EvaluationSummary(
        ref="",
        env=env,
        splits=splits,
        methods=methods,
        episodes=len(results),
        resumed=resumed,
        table=table,
        models=models_used,
        collision=collision,
    )
    if commit:
        run_params = to_params(settings) | {"executor": settings.executor.value, "batch": batch}
        with writer(store, "evaluation", stage="evaluate", params=params, parents=parents) as w:
            write_evaluation(
                w, results, split_of, splits, methods, env, table, cores, scene, loop, run_params
            )
            w.attrs.update(precision=described(used, precision, "cpu"))
        assert w.dataset is not None
        summary.ref = w.dataset.ref
        run_dir.remove()
    summary.seconds = time.perf_counter() - t0
    return summary


def write_episodes(w, eps: list[Episode], outcomes: tuple[str, ...], resolution: int) -> None:
    """The executor's rows of every episode in the ReplayBuffer layout, and its estimates (shared by
    `evaluation` and `runs`)."""
    w.array("data/pose", np.concatenate([e.poses for e in eps]))
    w.array("data/move", np.concatenate([e.move for e in eps]))
    w.array("data/collision", np.concatenate([e.collision for e in eps]))
    w.array("data/contact", np.concatenate([e.contact for e in eps]))
    w.array("data/energy", np.concatenate([e.energy for e in eps]))
    w.array("data/tolerance", np.concatenate([e.tolerance for e in eps]))
    w.array("meta/episode_ends", np.cumsum([len(e.move) for e in eps]).astype(np.int64), compress=False)
    w.array("meta/outcome", np.array([outcomes.index(e.outcome) for e in eps], np.int8), compress=False)
    w.array("meta/stop", np.array([e.stop for e in eps], np.int64), compress=False)
    masks = [e.masks for e in eps if len(e.masks)]
    w.array(
        "estimate/mask",
        np.concatenate(masks).astype(bool) if masks else np.zeros((0, resolution, resolution), bool),
        chunk_rows=256,
    )
    w.array(
        "estimate/episode",
        np.concatenate([np.full(len(e.masks), k) for k, e in enumerate(eps)]).astype(np.int64),
    )
    w.array("estimate/move", np.concatenate([e.mask_moves for e in eps]).astype(np.int64))


def write_evaluation(
    w, results, split_of, splits, methods, env, table, cores: CoreSet, scene, loop, run_params: dict
) -> None:
    """Stack the episodes (method-major, then split, then core) into the ReplayBuffer layout."""
    order = sorted(results, key=lambda r: (methods.index(r[0]), splits.index(split_of[r[1]]), r[1]))
    eps = [_episode_from(arrays) for _, _, arrays, _ in order]
    write_episodes(w, eps, OUTCOMES, cores.image.resolution)
    w.array("meta/core_index", np.array([r[1] for r in order], np.int64), compress=False)
    w.array("meta/split", np.array([splits.index(split_of[r[1]]) for r in order], np.int8), compress=False)
    w.array("meta/method", np.array([methods.index(r[0]) for r in order], np.int8), compress=False)
    w.array("meta/metrics", np.stack([r[2]["metrics"] for r in order]).astype(np.float64))
    w.attrs.update(
        methods=list(methods),
        outcomes=list(OUTCOMES),
        splits=list(splits),
        metric_names=list(METRIC_NAMES),
        env=env,
        table=table,
        image=to_params(cores.image),
        scene=to_params(scene),
        settings={"loop": to_params(loop), "run": run_params},
    )


ABLATIONS: dict[str, tuple[str, tuple[float, ...]]] = {
    "threshold": ("threshold", (0.15, 0.2, 0.25, 0.3, 0.4, 0.5)),
    "tolerance-increment": ("tolerance_increment", (0.0, 0.0025, 0.005, 0.01, 0.015, 0.02)),
    "retract-steps": ("retract_steps", (4, 6, 8, 10, 14, 18)),
}


@dataclass
class AblationSummary:
    parameter: str
    values: list[float]
    env: str
    splits: list[str]
    results: list[dict[str, dict[str, float]]]  # per value: split → Table I cells of RoboNinja
    seconds: float = 0.0


def ablate(
    store: Store,
    cores_ref: str,
    parameter: str,
    splits: list[str],
    env: str,
    preset: Preset,
    settings: RunSettings,
    *,
    estimator_ref: str = "estimator@latest",
    policy_ref: str | None = None,
    loop: LoopConfig | None = None,
    precision: Precision | str = Precision.auto,
    collision: str = "blade",
    limit: int | None = None,
    on_step: Progress | None = None,
) -> AblationSummary:
    """RoboNinja with one loop parameter swept over the paper's range (Fig. 10); every other
    parameter as given. Each point resumes like a plain evaluation; nothing is committed."""
    if parameter not in ABLATIONS:
        raise NinjaError(f"unknown ablation {parameter!r}; choose from {', '.join(ABLATIONS)}")
    t0 = time.perf_counter()
    field_name, values = ABLATIONS[parameter]
    base = loop or LoopConfig()
    results = []
    for k, value in enumerate(values):
        if on_step:
            on_step(f"ablate {parameter}", k, len(values), f"{value:g}")
        cast = int(value) if field_name == "retract_steps" else float(value)
        point = dataclasses.replace(base, **{field_name: cast})
        summary = run(
            store,
            cores_ref,
            ["roboninja"],
            splits,
            env,
            preset,
            settings,
            estimator_ref=estimator_ref,
            policy_ref=policy_ref,
            loop=point,
            precision=precision,
            collision=collision,
            limit=limit,
            on_step=on_step,
            commit=False,
        )
        results.append(summary.table["roboninja"])
    if on_step:
        on_step(f"ablate {parameter}", len(values), len(values))
    return AblationSummary(
        parameter, [float(v) for v in values], env, splits, results, time.perf_counter() - t0
    )

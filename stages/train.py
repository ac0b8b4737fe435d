"""`roboninja train`: every stage between cores and deployable models, skipping work already done.

optimize-demos → augment-tolerance (non-adaptive, adaptive) → train-policy (non-adaptive,
adaptive), and train-estimator → train-policy (the RL baseline). A stage whose inputs and
parameters match a committed version is not run again (like `dvc repro`): its version is
reused, so a second identical call does no work and an interrupted one picks up where it
stopped (each long stage also resumes inside). The adaptive policy is committed last, so on a
fresh store `policy@latest` is RoboNinja's policy; `roboninja evaluate` picks each method's
policy by kind.

The stages form two chains that meet only at the end: the estimator needs nothing but the
cores, and the RL baseline nothing but the cores and the estimator. With `--workers` ≥ 2 on
the CPU the estimator → RL chain runs in its own process on one core (one torch thread: SAC
is serial anyway, `train_rl.CPU_THREADS`) while this process optimizes the demos on the other
workers. The two supervised policies then go to whichever process is free first, one torch
thread each (`_take_policies`): this one after the demos, the other after the RL baseline. The
adaptive one waits for the RL and non-adaptive policies only to commit. Run one after another,
the second core idled through the RL stage and most of the estimator's (a second torch thread
gains little on these networks, docs/benchmarks.md). The wait for RL's commit can be filled
with evaluation episodes (`EvaluateAhead`), RoboNinja's among them: the adaptive policy waits
written and hashed, only not yet published, and its episodes are filed under its content hash.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator, Mapping, MutableMapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch

from ninja_cli import presets
from ninja_cli.compute.executors import Executor
from ninja_cli.compute.workers import spawn_manager, spawn_pool
from ninja_cli.config import Precision, Preset
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.demos import DemoSet
from ninja_cli.datasets.models import check_same_resolution, image_of
from ninja_cli.errors import NinjaError
from ninja_cli.store import Dataset
from stages import (
    Progress,
    augment_tolerance,
    evaluate,
    optimize_demos,
    train_estimator,
    train_policy,
    train_rl,
)


@dataclass(frozen=True)
class StageRow:
    stage: str
    ref: str
    reused: bool
    seconds: float
    metric: str  # what the headline number is ("mean cut", "tuples", …)
    value: float | None  # None where the cores lack the split it is measured on


@dataclass
class TrainSummary:
    cores: str
    stages: list[StageRow] = field(default_factory=list)
    seconds: float = 0.0
    ahead_episodes: int = 0  # evaluation episodes run while waiting for the other chain
    ahead_idle_s: float = 0.0  # of that wait, the time with nothing left to run ahead
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class EvaluateAhead:
    """`roboninja evaluate --env E --collision R --preset P --workers W`, its other options at
    their defaults, for each env and rule: while this process would only wait for the other
    chain to commit, it runs the episodes of the methods whose models are already committed
    (`evaluate.run_ahead`), and that evaluate then resumes them instead of running them."""

    envs: tuple[str, ...]
    rules: tuple[str, ...]
    workers: int


SPLITS = ["eval", "ood"]  # `roboninja evaluate`'s default --split


class _Ahead:
    """The idle work of an `EvaluateAhead`: each call runs one evaluation job, if one is ready,
    and says whether it did. Greedy needs the estimator; the non-adaptive policy and NN (on its
    demos) the non-adaptive commit; RoboNinja its policy, which the wait this fills holds staged
    (`policies`); RL's episodes come after that wait."""

    def __init__(
        self,
        store,
        cores_ref: str,
        preset: Preset,
        precision: Precision,
        ahead: EvaluateAhead,
        done: Mapping[str, bool],
        on_step: Progress | None,
    ) -> None:
        self.store, self.cores_ref, self.preset, self.precision = store, cores_ref, preset, precision
        self.ahead, self.done, self.on_step = ahead, done, on_step
        self.policies: dict[str, Dataset] = {}  # method → a policy not yet published
        self.jobs: Iterator[None] | None = None
        self.episodes = 0
        self.idle_s = 0.0  # waited with nothing to run
        self.error: str | None = None

    def _jobs(self, methods: list[str]) -> Iterator[None]:
        settings = evaluate.RunSettings(workers=self.ahead.workers)
        for env in self.ahead.envs:
            for rule in self.ahead.rules:
                request = evaluate.EvaluationRequest(
                    self.cores_ref,
                    methods,
                    SPLITS,
                    env,
                    self.preset,
                    precision=self.precision,
                    collision=rule,
                    limit=presets.evaluation_cores(env, self.preset),
                )
                before = self.episodes
                for finished, pending in evaluate.run_ahead(self.store, request, settings, self.policies):
                    self.episodes = before + finished
                    if self.on_step:
                        self.on_step(f"evaluate ahead ({env}, {rule})", finished, pending)
                    yield

    def __call__(self) -> bool:
        if self.error is not None or not self.done.get("estimator"):
            return False
        if self.jobs is None:
            ready = ["non_adaptive", "nn"] if self.done.get("non_adaptive") else []
            self.jobs = self._jobs(["greedy", *ready, *self.policies])
        try:
            return next(self.jobs, False) is None
        except Exception as e:  # running ahead only saves time: the policies must still commit
            self.error = f"evaluating ahead stopped: {type(e).__name__}: {e}"
            return False


POLICY_THREADS = 1  # a policy trained beside the other chain gets one core


def _store(root: str):
    from ninja_cli.store import Store

    return Store(root)


def _estimator_row(est: train_estimator.EstimatorSummary) -> StageRow:
    value = est.metrics["eval"]["iou"]["5"] if "eval" in est.metrics else None
    return StageRow("train-estimator", est.ref, est.reused, est.seconds, "eval IoU k=5", value)


def policy_job(
    name: str,
    root: str,
    cores_ref: str,
    estimator_ref: str | None,
    data_ref: str | None,
    preset: Preset,
    precision: Precision,
    device: str,
    tensorboard: Path | None,
    progress,
    before_commit: Callable[[Dataset], None] | None = None,
) -> StageRow:
    """Train (or reuse) one policy and return its row (RL on one torch thread, `train_rl.CPU_THREADS`);
    `before_commit`: see `train_policy.run`."""
    store = _store(root)

    def on_step(*message) -> None:
        progress.put(message)

    if name == "rl":
        assert estimator_ref is not None
        rl = train_rl.run(
            store,
            cores_ref,
            estimator_ref,
            presets.rl(preset),
            device=torch.device(device),
            precision=precision,
            on_step=on_step,
        )
        cut = rl.validation.get("eval", {}).get("cut_mass")
        return StageRow("train-policy rl", rl.ref, rl.reused, rl.seconds, "eval cut mass", cut)
    assert data_ref is not None
    pol = train_policy.run(
        store,
        data_ref,
        train_policy.with_overrides(presets.policy(preset), None, precision),
        device=torch.device(device),
        tensorboard=tensorboard,
        on_step=on_step,
        before_commit=before_commit,
    )
    free = pol.validation.get("eval", {}).get("0.005", {}).get("collision_free")
    return StageRow(f"train-policy {name}", pol.ref, pol.reused, pol.seconds, "collision-free τ=0.005", free)


@contextlib.contextmanager
def _recorded(done: MutableMapping[str, bool] | None, key: str) -> Iterator[None]:
    """Record in the shared dict `done` (if any) whether the block ended well, for the jobs
    that wait on it (`_wait_committed`)."""
    try:
        yield
    except BaseException:
        if done is not None:
            done[key] = False
        raise
    if done is not None:
        done[key] = True


def estimator_chain(
    root: str,
    cores_ref: str,
    estimator_ref: str | None,
    preset: Preset,
    precision: Precision,
    device: str,
    tensorboard: Path | None,
    progress,
    threads: int | None = None,
    done: MutableMapping[str, bool] | None = None,
) -> tuple[StageRow, StageRow]:
    """train-estimator (or the given one) → the RL baseline on it: the chain that needs no demos,
    so it can run in its own process beside them. `progress.put(message)` reports; `done["rl"]`
    (a shared dict) says whether the chain committed (`_take_policies`)."""
    if threads is not None:
        torch.set_num_threads(threads)
    with _recorded(done, "rl"):
        store = _store(root)
        if estimator_ref is not None:
            given = store.open(estimator_ref, expect_kind="estimator")
            est = train_estimator.EstimatorSummary(given.ref, 0.0, True, given.attrs["metrics"])
        else:
            est = train_estimator.run(
                store,
                cores_ref,
                train_estimator.with_overrides(presets.estimator(preset), None, None, precision),
                device=torch.device(device),
                tensorboard=tensorboard,
                on_step=lambda *message: progress.put(message),
            )
        if done is not None:
            done["estimator"] = True
        rl = policy_job(
            "rl", root, cores_ref, est.ref, None, preset, precision, device, tensorboard, progress
        )
        return _estimator_row(est), rl


def _demos_chain(
    store,
    cores_ds,
    preset: Preset,
    demo_settings: optimize_demos.RunSettings,
    on_step: Progress | None,
) -> tuple[list[StageRow], dict[str, str]]:
    """optimize-demos → augment-tolerance for both policy kinds: rows and policy-data refs."""
    optimize = presets.optimize(preset)
    traj, sim, eval_sim = optimize.traj, optimize.sim, optimize.evaluation
    t0 = time.perf_counter()
    demos = optimize_demos.find_existing(store, cores_ds, traj, sim, eval_sim)
    reused = demos is not None
    if demos is None:
        [result] = optimize_demos.run(store, cores_ds.ref, traj, sim, demo_settings, [], on_step, eval_sim)
        demos = store.open(result.ref)
    stats = DemoSet(demos).summary()
    rows = [
        StageRow(
            "optimize-demos",
            demos.ref,
            reused,
            time.perf_counter() - t0,
            "mean cut",
            stats["mean_cut_geometric"],
        )
    ]
    data_refs = {}
    for adaptive in (False, True):
        name = "adaptive" if adaptive else "non_adaptive"
        result = augment_tolerance.run(store, demos.ref, cores_ds.ref, presets.augment(preset, adaptive))
        data_refs[name] = result.ref
        rows.append(
            StageRow(
                f"augment-tolerance {name}",
                result.ref,
                result.reused,
                result.seconds,
                "tuples",
                result.tuples,
            )
        )
    return rows, data_refs


WAIT_POLL_S = 1.0


def _wait_committed(
    done: Mapping[str, bool], kinds: tuple[str, ...], idle: Callable[[], bool] | None = None
) -> float:
    """Block until every job in `kinds` has ended; an error if one failed, so the adaptive
    policy (`policy@latest`) is never committed before a policy that a rerun would still train.
    `idle()` is called meanwhile: work that fills the wait, True while it found some. Returns
    the seconds slept for want of such work."""
    slept = 0.0
    while not all(k in done for k in kinds):
        if idle is None or not idle():
            time.sleep(WAIT_POLL_S)
            slept += WAIT_POLL_S
    failed = [k for k in kinds if not done[k]]
    if failed:
        raise NinjaError(f"the {', '.join(failed)} policy failed, so the adaptive one is not committed")
    return slept


def _take_policies(
    jobs,
    done: MutableMapping[str, bool],
    job: dict,
    progress,
    threads: int,
    idle: _Ahead | None = None,
) -> list[StageRow]:
    """Train the supervised policies taken from `jobs` (`(kind, data_ref)`, until a None) on
    `threads` torch threads. Both processes run this, so a policy starts on whichever core is
    free first; the adaptive one commits only after the RL and non-adaptive ones did, and
    `idle` fills that wait, RoboNinja's episodes on the staged adaptive policy among its jobs."""
    torch.set_num_threads(threads)

    def wait(staged: Dataset) -> None:
        if idle is not None:
            idle.policies["roboninja"] = staged
        slept = _wait_committed(done, ("rl", "non_adaptive"), idle)
        if idle is not None:
            idle.idle_s += slept

    rows = []
    while (task := jobs.get()) is not None:
        kind, data_ref = task
        last = wait if kind == "adaptive" else None
        with _recorded(done, kind):
            rows.append(
                policy_job(
                    kind, **job, estimator_ref=None, data_ref=data_ref, progress=progress, before_commit=last
                )
            )
    return rows


class _Calls:
    """`put(message)` calls `on_step(*message)`: a chain's progress when it runs in this process."""

    def __init__(self, on_step: Progress | None) -> None:
        self.on_step = on_step

    def put(self, message: tuple) -> None:
        if self.on_step:
            self.on_step(*message)


class _Relay:
    """Forwards a worker's progress messages from a manager queue to `on_step`, from a thread,
    while this process's main thread runs its own chain."""

    def __init__(self, queue, on_step: Progress | None) -> None:
        self.queue, self.on_step = queue, on_step
        self.thread = threading.Thread(target=self._forward, daemon=True)
        self.thread.start()

    def _forward(self) -> None:
        while (message := self.queue.get()) is not None:
            if self.on_step:
                self.on_step(*message)

    def close(self) -> None:
        self.queue.put(None)
        self.thread.join()


def run(
    store,
    cores_ref: str,
    preset: Preset,
    demo_settings: optimize_demos.RunSettings,
    *,
    device: torch.device,
    precision: Precision = Precision.auto,
    estimator_ref: str | None = None,
    tensorboard: Path | None = None,
    ahead: EvaluateAhead | None = None,
    on_step: Progress | None = None,
) -> TrainSummary:
    """`estimator_ref`: use this estimator instead of training one (it must read the cores'
    image size, which is also the policies'). `precision`: every network's, trained and used.
    `ahead`: evaluations to run episodes of while waiting (with `--workers` ≥ 2 on the CPU)."""
    t_all = time.perf_counter()
    cores_ds = store.open(cores_ref, expect_kind="cores")
    cores = CoreSet(cores_ds)
    cores.train_indices()  # a user error, before any work, for sets without one
    given = store.open(estimator_ref, expect_kind="estimator") if estimator_ref else None
    if given is not None:
        check_same_resolution(
            image_of(given.attrs), cores.image, given.ref, f"the policies of {cores_ds.ref}"
        )
    summary = TrainSummary(cores_ds.ref)
    job = {
        "root": str(store.root),
        "cores_ref": cores_ds.ref,
        "preset": preset,
        "precision": precision,
        "device": str(device),
        "tensorboard": tensorboard,
    }
    estimator_job = {**job, "estimator_ref": given.ref if given else None}

    def stage_progress(name: str, done: int) -> None:
        if on_step:
            on_step("roboninja train", done, 3, name)

    def supervised(kind: str, data_refs: dict[str, str], before_commit=None) -> StageRow:
        """The adaptive or non-adaptive policy, in this process."""
        return policy_job(
            kind,
            **job,
            estimator_ref=None,
            data_ref=data_refs[kind],
            progress=_Calls(on_step),
            before_commit=before_commit,
        )

    if demo_settings.workers >= 2 and device.type == "cpu":
        # the estimator → RL chain on one core, in its own process; the demos on the others
        stage_progress("optimize-demos ‖ train-estimator → rl", 0)
        local = demo_settings.executor is Executor.local
        demos_here = replace(demo_settings, workers=demo_settings.workers - 1) if local else demo_settings
        threads = torch.get_num_threads()
        with spawn_manager() as manager, spawn_pool(1) as pool:
            relay = _Relay(manager.Queue(), on_step)
            jobs, done = manager.Queue(), manager.dict()
            chain = pool.apply_async(
                estimator_chain, kwds={**estimator_job, "progress": relay.queue, "threads": 1, "done": done}
            )
            theirs = pool.apply_async(_take_policies, (jobs, done, job, relay.queue, POLICY_THREADS))
            idle = _Ahead(store, cores_ds.ref, preset, precision, ahead, done, on_step) if ahead else None
            try:
                try:
                    demo_rows, data_refs = _demos_chain(store, cores_ds, preset, demos_here, on_step)
                    if chain.ready() and not chain.successful():
                        chain.get()  # the other chain failed: its error now, not after the policies
                    for kind in ("non_adaptive", "adaptive"):  # the adaptive waits for the other
                        jobs.put((kind, data_refs[kind]))
                finally:  # each process's policy loop stops at a None, whatever happened
                    jobs.put(None)
                    jobs.put(None)
                stage_progress("train-policy non_adaptive, adaptive ‖ rl", 2)
                try:
                    ours = _take_policies(jobs, done, job, _Calls(on_step), POLICY_THREADS, idle)
                except BaseException:
                    for other in (chain, theirs):  # the first cause, not the adaptive one's refusal
                        if other.ready() and not other.successful():
                            other.get()
                    raise
                est_row, rl_row = chain.get()
                policies = {row.stage: row for row in ours + theirs.get()}
            finally:
                torch.set_num_threads(threads)
                relay.close()
            pool.close()
            pool.join()
        non_adaptive = policies["train-policy non_adaptive"]
        adaptive = policies["train-policy adaptive"]
        if idle is not None:
            summary.ahead_episodes, summary.ahead_idle_s = idle.episodes, idle.idle_s
            summary.notes += [idle.error] if idle.error else []
    else:
        if ahead is not None:  # one process runs every stage: it never waits for another
            summary.notes.append("nothing evaluated ahead: that needs --workers 2 or more on the CPU")
        stage_progress("optimize-demos → train-policy non_adaptive", 0)
        demo_rows, data_refs = _demos_chain(store, cores_ds, preset, demo_settings, on_step)
        non_adaptive = supervised("non_adaptive", data_refs)
        stage_progress("train-estimator → rl", 1)
        est_row, rl_row = estimator_chain(**estimator_job, progress=_Calls(on_step))
        stage_progress("train-policy adaptive", 2)  # last: it is `@latest`
        adaptive = supervised("adaptive", data_refs)
    stage_progress("done", 3)
    summary.stages = [*demo_rows, est_row, non_adaptive, rl_row, adaptive]
    summary.seconds = time.perf_counter() - t_all
    return summary

"""`roboninja train`: every stage between cores and deployable models, skipping work already done.

optimize-demos → augment-tolerance (non-adaptive, adaptive) → train-estimator → train-policy
(non-adaptive, the RL baseline, adaptive). A stage whose inputs and parameters match a
committed version is not run again (like `dvc repro`): its version is reused, so a second
identical call does no work and an interrupted one picks up where it stopped (each long
supervised stage also resumes inside). The adaptive policy is trained last, so on a fresh store
`policy@latest` is RoboNinja's policy; `roboninja evaluate` picks each method's policy by kind.

With `--workers` ≥ 2 on the CPU the non-adaptive and RL policies train side by side, one
process and one torch thread each: SAC runs on one thread anyway (`train_rl.CPU_THREADS`), so
sequentially the second core idled for the whole RL stage, a third of `roboninja train`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ninja_cli import presets
from ninja_cli.compute.executors import run_jobs
from ninja_cli.config import Precision, Preset
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.demos import DemoSet
from ninja_cli.datasets.models import check_same_resolution, image_of
from stages import Progress, augment_tolerance, optimize_demos, train_estimator, train_policy, train_rl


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


POLICY_THREADS = 1  # each of the two policies trained side by side gets one core


def policy_job(
    name: str,
    root: str,
    cores_ref: str,
    estimator_ref: str,
    data_ref: str | None,
    preset: Preset,
    precision: Precision,
    device: str,
    tensorboard: Path | None,
    progress,
    threads: int | None = None,
) -> StageRow:
    """Train (or reuse) one policy and return its row. A job for `executors.run_jobs`, so the
    non-adaptive and RL policies can train side by side in two processes; `threads` bounds
    this process's torch threads (RL always runs on one, `train_rl.CPU_THREADS`)."""
    from ninja_cli.store import Store

    if threads is not None:
        torch.set_num_threads(threads)
    store = Store(root)

    def on_step(*message) -> None:
        progress.put(message)

    if name == "rl":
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
    )
    free = pol.validation.get("eval", {}).get("0.005", {}).get("collision_free")
    return StageRow(f"train-policy {name}", pol.ref, pol.reused, pol.seconds, "collision-free τ=0.005", free)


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
    on_step: Progress | None = None,
) -> TrainSummary:
    """`estimator_ref`: use this estimator instead of training one (it must read the cores'
    image size, which is also the policies'). `precision`: every network's, trained and used."""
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

    def stage_progress(name: str, done: int, total: int = 7) -> None:
        if on_step:
            on_step("roboninja train", done, total, name)

    stage_progress("optimize-demos", 0)
    optimize = presets.optimize(preset)
    traj, sim, eval_sim = optimize.traj, optimize.sim, optimize.evaluation
    t0 = time.perf_counter()
    demos = optimize_demos.find_existing(store, cores_ds, traj, sim, eval_sim)
    reused = demos is not None
    if demos is None:
        [result] = optimize_demos.run(store, cores_ds.ref, traj, sim, demo_settings, [], on_step, eval_sim)
        demos = store.open(result.ref)
    stats = DemoSet(demos).summary()
    summary.stages.append(
        StageRow(
            "optimize-demos",
            demos.ref,
            reused,
            time.perf_counter() - t0,
            "mean cut",
            stats["mean_cut_geometric"],
        )
    )
    data_refs = {}
    for i, adaptive in enumerate((False, True)):  # adaptive last: it is `@latest`
        name = "adaptive" if adaptive else "non_adaptive"
        stage_progress(f"augment-tolerance {name}", 1 + i)
        result = augment_tolerance.run(store, demos.ref, cores_ds.ref, presets.augment(preset, adaptive))
        data_refs[name] = result.ref
        summary.stages.append(
            StageRow(
                f"augment-tolerance {name}",
                result.ref,
                result.reused,
                result.seconds,
                "tuples",
                result.tuples,
            )
        )
    stage_progress("train-estimator", 3)
    if given is not None:
        est = train_estimator.EstimatorSummary(given.ref, 0.0, True, given.attrs["metrics"])
    else:
        est = train_estimator.run(
            store,
            cores_ds.ref,
            train_estimator.with_overrides(presets.estimator(preset), None, None, precision),
            device=device,
            tensorboard=tensorboard,
            on_step=on_step,
        )
    summary.stages.append(
        StageRow(
            "train-estimator",
            est.ref,
            est.reused,
            est.seconds,
            "eval IoU k=5",
            est.metrics["eval"]["iou"]["5"],
        )
        if "eval" in est.metrics
        else StageRow("train-estimator", est.ref, est.reused, est.seconds, "eval IoU k=5", None)
    )
    jobs = {
        name: {
            "name": name,
            "root": str(store.root),
            "cores_ref": cores_ds.ref,
            "estimator_ref": est.ref,
            "data_ref": data_refs.get(name),
            "preset": preset,
            "precision": precision,
            "device": str(device),
            "tensorboard": tensorboard,
        }
        for name in ("non_adaptive", "rl", "adaptive")
    }
    side_by_side = demo_settings.workers >= 2 and device.type == "cpu"
    report = (lambda message: on_step(*message)) if on_step else None
    if side_by_side:
        stage_progress("train-policy non_adaptive + rl", 4)
        rows = {
            job["name"]: row
            for job, row in run_jobs(
                policy_job,
                [{**jobs["non_adaptive"], "threads": POLICY_THREADS}, jobs["rl"]],
                workers=2,
                on_progress=report,
            )
        }
        summary.stages += [rows["non_adaptive"], rows["rl"]]
    else:
        for i, name in enumerate(("non_adaptive", "rl")):
            stage_progress(f"train-policy {name}", 4 + i)
            [(_, row)] = run_jobs(policy_job, [jobs[name]], on_progress=report)
            summary.stages.append(row)
    stage_progress("train-policy adaptive", 6)  # last, on every core: it is `@latest`
    [(_, row)] = run_jobs(policy_job, [jobs["adaptive"]], on_progress=report)
    summary.stages.append(row)
    stage_progress("done", 7)
    summary.seconds = time.perf_counter() - t_all
    return summary

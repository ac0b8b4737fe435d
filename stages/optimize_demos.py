"""Stage optimize-demos: one optimized expert trajectory per train core → a `demos` version.

Resumable: every finished batch of demos is saved in a run area keyed by the run's inputs and
parameters; rerunning the same command (or `--resume`) only does what is missing, and the
dataset is committed once, when all demos are done. Several energy weights in one call give
one `demos` version each (the paper's Table II ablation).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ninja_cli.compute.executors import Executor, run_jobs
from ninja_cli.config import SceneConfig, to_params
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.demos import DemoSet, result_from_part, result_to_part, write_demos
from ninja_cli.errors import NinjaError
from ninja_cli.sim.config import SimConfig
from ninja_cli.store import Dataset, Store, writer
from ninja_cli.store.attrs import json_safe
from ninja_cli.store.runs import RunDir
from ninja_cli.trajopt import TrajOptConfig, run_job
from stages import Progress


@dataclass(frozen=True)
class RunSettings:
    executor: Executor = Executor.local
    workers: int = 1
    ray_address: str | None = None
    max_failures: int = 0
    batch: int = 4


@dataclass
class DemosSummary:
    ref: str
    energy_weight: float
    demos: int
    resumed: int  # demos found already done from an earlier, interrupted run
    mean_cut_geometric: float
    mean_initial_cut_geometric: float
    mean_cut_physical: float
    total_collisions: int
    mean_energy_total: float
    mean_energy_max: float
    failures: list[dict] = field(default_factory=list)
    seconds: float = 0.0


def discard_runs(store: Store) -> None:
    """Forget every interrupted optimize-demos run (for --no-resume)."""
    from ninja_cli.store.runs import RUNS_DIR

    for folder in (store.root / RUNS_DIR).glob("optimize-demos-*"):
        RunDir.remove_path(folder)


def _batches(items: list[int], size: int) -> list[list[int]]:
    return [items[i : i + size] for i in range(0, len(items), size)]


def run_one(
    store: Store,
    cores: CoreSet,
    traj: TrajOptConfig,
    sim: SimConfig,
    settings: RunSettings,
    scene: SceneConfig,
    on_step: Progress | None = None,
    eval_sim: SimConfig | None = None,
) -> DemosSummary:
    """Optimize (or finish optimizing) every train core's demo for one energy weight, then commit."""
    t0 = time.perf_counter()
    train = cores.train_indices()
    sim = dataclasses.replace(sim, batch=settings.batch, max_actions=max(sim.max_actions, traj.n_actions))
    if eval_sim is not None:
        eval_sim = dataclasses.replace(
            eval_sim, batch=settings.batch, max_actions=max(eval_sim.max_actions, traj.n_actions)
        )
    identity = {
        "cores": cores.dataset.as_parent(),
        "traj": to_params(traj),
        "sim": to_params(sim),
        "scene": to_params(scene),
    } | ({"eval_sim": to_params(eval_sim)} if eval_sim is not None else {})
    run = RunDir(store, "optimize-demos", identity)
    done = {int(k.removeprefix("demo_")) for k in run.done() if k.startswith("demo_")}
    pending = [i for i in train if i not in done]
    resumed = len(train) - len(pending)
    # smaller batches when there are fewer demos than workers × batch, so every worker has some
    size = min(settings.batch, max(1, math.ceil(len(pending) / settings.workers)))
    jobs = [
        {
            "core_indices": batch,
            "contours": [cores.contour(i) for i in batch],
            "sim_config": sim,
            "eval_config": eval_sim,
            "cfg": traj,
            "scene": scene,
        }
        for batch in _batches(pending, size)
    ]
    label = f"demos (η_e={traj.energy_weight:g})"
    if on_step:
        on_step(label, resumed, len(train))
    finished = resumed

    def batch_progress(message: tuple) -> None:
        cores_in_batch, it, iters, loss = message
        if on_step:
            on_step(f"  cores {cores_in_batch[0]}–{cores_in_batch[-1]}", it, iters, f"loss {loss:.4g}")

    for job, results in run_jobs(
        run_job,
        jobs,
        executor=settings.executor,
        workers=settings.workers,
        ray_address=settings.ray_address,
        on_progress=batch_progress,
    ):
        for result in results:
            arrays, meta = result_to_part(result)
            run.save_part(f"demo_{result.core_index:05d}", arrays, meta)
        finished += len(job["core_indices"])
        if on_step:
            on_step(label, finished, len(train))
    results = [result_from_part(*run.load_part(f"demo_{i:05d}")) for i in train]
    failures = [{"core_index": r.core_index, "reason": r.failed} for r in results if r.failed]
    if len(failures) > settings.max_failures:
        listed = "; ".join(f"core {f['core_index']}: {f['reason']}" for f in failures[:5])
        raise NinjaError(
            f"{len(failures)} demo(s) failed ({listed}); nothing committed, finished demos are kept in {run.path}. "
            f"Rerun with --max-failures {len(failures)} to commit without them"
        )
    good = [r for r in results if not r.failed]
    if not good:
        raise NinjaError("every demo failed; nothing to commit")
    params = {
        "traj": to_params(traj),
        "sim": to_params(sim),
        "eval_sim": to_params(eval_sim) if eval_sim is not None else None,
        "run": to_params(settings) | {"executor": settings.executor.value},
    }
    with writer(store, "demos", stage="optimize-demos", params=params, parents=[cores.dataset]) as w:
        write_demos(w, good, failures, scene)
    assert w.dataset is not None
    run.remove()
    stats = DemoSet(w.dataset).summary()
    return DemosSummary(
        ref=w.dataset.ref,
        energy_weight=traj.energy_weight,
        demos=stats["demos"],
        resumed=resumed,
        mean_cut_geometric=stats["mean_cut_geometric"],
        mean_initial_cut_geometric=stats["mean_initial_cut_geometric"],
        mean_cut_physical=stats["mean_cut_physical"],
        total_collisions=stats["total_collisions"],
        mean_energy_total=stats["mean_energy_total"],
        mean_energy_max=stats["mean_energy_max"],
        failures=failures,
        seconds=time.perf_counter() - t0,
    )


def _identity(params: dict) -> dict:
    """What makes two demos versions the same work: everything but how it was scheduled."""

    def unbatched(sim: dict | None) -> dict | None:
        return None if sim is None else {k: v for k, v in sim.items() if k != "batch"}

    return {
        "traj": params["traj"],
        "sim": unbatched(params["sim"]),
        "eval_sim": unbatched(params["eval_sim"]),
    }


def find_existing(
    store: Store, cores: Dataset, traj: TrajOptConfig, sim: SimConfig, eval_sim: SimConfig | None
) -> Dataset | None:
    """A committed demos version of these cores with these optimizer and simulator settings
    (whatever executor, workers or batch made it), so a pipeline can skip optimize-demos."""
    sim = dataclasses.replace(sim, max_actions=max(sim.max_actions, traj.n_actions))
    if eval_sim is not None:
        eval_sim = dataclasses.replace(eval_sim, max_actions=max(eval_sim.max_actions, traj.n_actions))
    want = json.loads(
        json.dumps(
            json_safe(
                _identity(
                    {
                        "traj": to_params(traj),
                        "sim": to_params(sim),
                        "eval_sim": to_params(eval_sim) if eval_sim is not None else None,
                    }
                )
            )
        )
    )
    return store.newest(
        "demos", lambda ds: _identity(ds.attrs["params"]) == want, parents=[cores.as_parent()]
    )


def run(
    store: Store,
    cores_ref: str,
    traj: TrajOptConfig,
    sim: SimConfig,
    settings: RunSettings,
    energy_weights: list[float],
    on_step: Progress | None = None,
    eval_sim: SimConfig | None = None,
) -> list[DemosSummary]:
    """One demos version per energy weight, in the order given. `eval_sim`: where the final
    paths' energy and physical cut are measured (default: the optimization's simulator)."""
    cores = CoreSet(store.open(cores_ref, expect_kind="cores", verify=True))
    scene = cores.scene
    weights = energy_weights or [traj.energy_weight]
    if any(not np.isfinite(w) or w < 0 for w in weights):
        raise NinjaError(f"--energy-weight values must be non-negative numbers, got {weights}")
    return [
        run_one(
            store, cores, dataclasses.replace(traj, energy_weight=w), sim, settings, scene, on_step, eval_sim
        )
        for w in weights
    ]

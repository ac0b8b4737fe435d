"""Simulator benchmarks: throughput against Taichi's own mpm99 example, backward/forward cost,
batching, checkpointed memory, 3D and compile times.

Every measurement runs in a fresh subprocess (`python -m ninja_cli.sim.bench TASK ARGS`), so
peak memory and cold/warm kernel caches are measured honestly and one Taichi runtime never
leaks into the next.
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ninja_cli import kinematics, presets
from ninja_cli.config import Preset, SceneConfig
from ninja_cli.errors import NinjaError
from ninja_cli.sim.config import SimConfig
from ninja_cli.sim.simulator import CuttingSim
from ninja_cli.sim.trajectories import straight

MPM99_DX = 1.0 / 128
REPEATS = 3  # each timing is the best of this many runs: the machine is shared and noisy


def _best_seconds(run: Callable[[], Any]) -> float:
    best = float("inf")
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t0)
    return best


def _mpm99_config() -> SimConfig:
    """Our scene at mpm99's resolution: dx = 1/128 and 16 particles per cell give ~9000 particles."""
    return SimConfig(dx=MPM99_DX, particles_per_axis=4, max_actions=20)


def _straight_poses(n: int, batch: int = 1) -> np.ndarray:
    start, _ = straight(SceneConfig())
    return np.stack([kinematics.poses_from_actions(start, np.zeros((n, 2)))] * batch)


def task_ours_forward(
    dim: int = 2, preset: str = "", n_actions: int = 10, batch: int = 1, arch: str = "cpu"
) -> dict[str, Any]:
    cfg = _mpm99_config() if not preset else presets.simulator(Preset(preset), dim)
    cfg = dataclasses.replace(cfg, batch=batch, max_actions=max(n_actions, 2), arch=arch)
    t0 = time.perf_counter()
    sim = CuttingSim(cfg)
    sim.load([None] * batch)
    sim.rollout(_straight_poses(1, batch))  # compiles (or loads from the offline cache)
    first = time.perf_counter() - t0
    poses = _straight_poses(n_actions, batch)
    seconds = _best_seconds(lambda: sim.rollout(poses))
    substeps = n_actions * cfg.substeps_per_action
    return {
        "particles": sim.n,
        "grid": list(cfg.grid_shape),
        "substeps": substeps,
        "seconds": seconds,
        "substeps_per_s": substeps / seconds,
        "particle_updates_per_s": sim.n * substeps / seconds,
        "seconds_per_action": seconds / n_actions,
        "first_call_s": first,
    }


def task_mpm99(substeps: int = 400, arch: str = "cpu") -> dict[str, Any]:
    """Taichi's shipped example, imported (its module runs ti.init) and stepped without its GUI."""
    import importlib.util

    from ninja_cli.sim import runtime

    runtime.check_arch(arch)  # a clear error, not Taichi's silent CPU fallback, without a GPU
    # its own ti.init(arch=ti.gpu) would probe GPU drivers (and crash) on a CPU-only machine
    os.environ["TI_ARCH"] = "cuda" if arch == "cuda" else "x64"
    ti = runtime.import_taichi()
    path = Path(ti.__file__).parent / "examples" / "simulation" / "mpm99.py"
    if not path.is_file():
        raise NinjaError(f"Taichi's mpm99 example is not in this install ({path})")
    spec = importlib.util.spec_from_file_location("mpm99", path)
    module = importlib.util.module_from_spec(spec)
    import contextlib

    with contextlib.redirect_stdout(sys.stderr):
        spec.loader.exec_module(module)
    module.initialize()
    for _ in range(20):
        module.substep()
    ti.sync()

    def run() -> None:
        for _ in range(substeps):
            module.substep()
        ti.sync()

    seconds = _best_seconds(run)
    return {
        "particles": module.n_particles,
        "grid": [module.n_grid, module.n_grid],
        "substeps": substeps,
        "seconds": seconds,
        "substeps_per_s": substeps / seconds,
        "particle_updates_per_s": module.n_particles * substeps / seconds,
    }


def task_gradient(
    preset: str = "tiny",
    n_actions: int = 10,
    dim: int = 2,
    batch: int = 1,
    arch: str = "cpu",
    adjoint: str = "auto",
    chunk_actions: int = 1,
) -> dict[str, Any]:
    """Forward (no-grad, fused) vs the gradient pass (forward with checkpoints, then backward);
    `chunk_actions` ≥ `n_actions` keeps the whole horizon (no recompute), as the teacher does."""
    cfg = dataclasses.replace(
        presets.simulator(Preset(preset), dim),
        max_actions=max(n_actions, 2),
        batch=batch,
        arch=arch,
        adjoint=adjoint,
        chunk_actions=min(chunk_actions, max(n_actions, 2)),
    )
    plain = CuttingSim(cfg)
    plain.load([None] * batch)
    plain.rollout(_straight_poses(1, batch))  # compile
    poses = _straight_poses(n_actions, batch)
    forward = _best_seconds(lambda: plain.rollout(poses))
    sim = CuttingSim(cfg, requires_grad=True)
    sim.load([None] * batch)
    sim.energy_and_grad(_straight_poses(2, batch), np.ones((batch, 2)))  # compile (2 chunks: both kernels)
    timings = []
    for _ in range(REPEATS):
        sim.energy_and_grad(poses, np.ones((batch, n_actions)))
        timings.append(sim.last_timing)
    timing = min(timings, key=lambda t: t["forward_s"] + t["backward_s"])
    return {
        "particles": sim.n,
        "n_actions": n_actions,
        "batch": batch,
        "forward_s": forward,
        "grad_forward_pass_s": timing["forward_s"],
        "backward_s": timing["backward_s"],
        "backward_over_forward": timing["backward_s"] / forward,
        "gradient_step_s": (timing["forward_s"] + timing["backward_s"]) / n_actions,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def task_compile(dim: int = 3, grad: bool = False, arch: str = "cpu") -> dict[str, Any]:
    """Time to build and run one action, or a 2-action gradient that needs every kernel
    (dominated by compiling or loading kernels)."""
    cfg = dataclasses.replace(presets.simulator(Preset.tiny, dim), max_actions=2, arch=arch)
    t0 = time.perf_counter()
    sim = CuttingSim(cfg, requires_grad=grad)
    sim.load([None])
    if grad:
        sim.energy_and_grad(_straight_poses(2), np.ones((1, 2)))
    else:
        sim.rollout(_straight_poses(1))
    return {"dim": dim, "grad": grad, "seconds": time.perf_counter() - t0}


TASKS: dict[str, Callable[..., dict[str, Any]]] = {
    "ours_forward": task_ours_forward,
    "mpm99": task_mpm99,
    "gradient": task_gradient,
    "compile": task_compile,
}


def run_task(
    name: str, timeout_s: float = 900, cache_dir: str | None = None, **kwargs: Any
) -> dict[str, Any]:
    """Run one task in a fresh interpreter and return its JSON result."""
    env = dict(os.environ)
    if cache_dir is not None:
        env["XDG_CACHE_HOME"] = cache_dir
    proc = subprocess.run(
        [sys.executable, "-m", "ninja_cli.sim.bench", name, json.dumps(kwargs)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env=env,
    )
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise NinjaError(f"benchmark task {name} failed: {last}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run_all(
    on_step: Callable[[str], None] | None = None, with_3d_grad: bool = False, arch: str = "cpu"
) -> dict[str, Any]:
    """The benchmark suite the `sim bench` command prints; ratios are measured in this run.
    Peak memory is the host process's (on a GPU it does not see device memory)."""
    say = on_step or (lambda _: None)
    results: dict[str, Any] = {"date": time.strftime("%Y-%m-%d"), "cpu_count": os.cpu_count(), "arch": arch}
    say("mpm99 example")
    mpm99 = run_task("mpm99", arch=arch)
    say("ours at mpm99's size")
    ours = run_task("ours_forward", arch=arch, n_actions=8)
    results["throughput_2d_f32"] = {
        "ours": ours,
        "mpm99": mpm99,
        "ratio_vs_mpm99": ours["particle_updates_per_s"] / mpm99["particle_updates_per_s"],
    }
    say("backward vs forward")
    grad10 = run_task("gradient", arch=arch, preset="quick", n_actions=10)
    results["backward_over_forward"] = grad10["backward_over_forward"]
    results["gradient_quick_10"] = grad10
    say("the teacher's gradient: hand-written adjoint vs Taichi's")
    teacher = {"preset": "tiny", "n_actions": 40, "batch": 6}
    hand = run_task("gradient", arch=arch, **teacher, chunk_actions=40)
    generated = run_task("gradient", arch=arch, **teacher, adjoint="generated")
    results["teacher_gradient"] = {
        "hand_whole_horizon": hand,
        "generated_chunked": generated,
        "iteration_per_demo_s": (hand["grad_forward_pass_s"] + hand["backward_s"]) / teacher["batch"],
        "hand_over_generated_time": hand["gradient_step_s"] / generated["gradient_step_s"],
    }
    say("batched scenes")
    one = run_task("ours_forward", arch=arch, preset="quick", n_actions=6, batch=1)
    eight = run_task("ours_forward", arch=arch, preset="quick", n_actions=6, batch=8)
    results["batch"] = {
        "one": one,
        "eight": eight,
        "batch8_over_batch1_time": eight["seconds_per_action"] / one["seconds_per_action"],
    }
    say("batched gradients")
    grad_batch8 = run_task("gradient", arch=arch, preset="quick", n_actions=6, batch=8)
    grad_batch1 = run_task("gradient", arch=arch, preset="quick", n_actions=6, batch=1)
    results["batch"]["gradient_batch8_over_batch1_time"] = (
        grad_batch8["gradient_step_s"] / grad_batch1["gradient_step_s"]
    )
    results["batch"]["gradient_one"], results["batch"]["gradient_eight"] = grad_batch1, grad_batch8
    say("checkpointed memory")
    grad60 = run_task("gradient", arch=arch, preset="quick", n_actions=60)
    results["memory"] = {
        "peak_rss_mb_10_actions": grad10["peak_rss_mb"],
        "peak_rss_mb_60_actions": grad60["peak_rss_mb"],
        "ratio_60_over_10": grad60["peak_rss_mb"] / grad10["peak_rss_mb"],
    }
    say("3D forward")
    results["throughput_3d_f32"] = {
        p: run_task("ours_forward", arch=arch, dim=3, preset=p, n_actions=3) for p in ("tiny", "quick")
    }
    say("compile times")
    with tempfile.TemporaryDirectory() as cold:
        compile_times = {
            "2d_forward_cold_s": run_task("compile", arch=arch, cache_dir=cold, dim=2)["seconds"],
            "2d_forward_warm_s": run_task("compile", arch=arch, cache_dir=cold, dim=2)["seconds"],
            "2d_backward_cold_s": run_task("compile", arch=arch, cache_dir=cold, dim=2, grad=True)["seconds"],
            "2d_backward_warm_s": run_task("compile", arch=arch, cache_dir=cold, dim=2, grad=True)["seconds"],
            "3d_forward_cold_s": run_task("compile", arch=arch, cache_dir=cold, dim=3)["seconds"],
            "3d_forward_warm_s": run_task("compile", arch=arch, cache_dir=cold, dim=3)["seconds"],
        }
        if with_3d_grad:
            say("3D backward compile (minutes)")
            compile_times["3d_backward_cold_s"] = run_task(
                "compile", arch=arch, timeout_s=1800, cache_dir=cold, dim=3, grad=True
            )["seconds"]
            compile_times["3d_backward_warm_s"] = run_task(
                "compile", arch=arch, cache_dir=cold, dim=3, grad=True
            )["seconds"]
    results["compile"] = compile_times
    return results


if __name__ == "__main__":
    task, args = sys.argv[1], json.loads(sys.argv[2]) if len(sys.argv) > 2 else {}
    try:
        print(json.dumps(TASKS[task](**args)))
    except NinjaError as e:  # the driver reports the last stderr line: make it the message
        print(e, file=sys.stderr)
        sys.exit(2)

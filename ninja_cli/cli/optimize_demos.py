"""`roboninja optimize-demos`: expert trajectories from the differentiable simulator."""

from __future__ import annotations

import dataclasses
from typing import Annotated

import typer
from rich.table import Table

from ninja_cli import presets
from ninja_cli.cli.console import emit_json, out, progress_bars, user_errors
from ninja_cli.cli.options import DataDir, JsonOut, open_store, replace_checked
from ninja_cli.compute.executors import Executor
from ninja_cli.config import Preset
from ninja_cli.errors import ConfigError


def optimize_demos(
    cores: Annotated[str, typer.Option(help="Cores dataset; one demo per train core.")] = "cores@latest",
    preset: Annotated[
        Preset,
        typer.Option(
            help="tiny (tests); quick (laptop: optimized on the tiny grid, measured on the quick one); "
            "paper (300 iterations on the paper grid)."
        ),
    ] = Preset.quick,
    iters: Annotated[int | None, typer.Option(help="Adam iterations. Default: the preset's.")] = None,
    warm_iters: Annotated[
        int | None,
        typer.Option(
            help="Iterations on the path's kinematic terms alone (no simulator, milliseconds each) "
            "before --iters: they move the path from the paper's initial design towards the core. "
            "Default: the preset's (quick 240, paper 0)."
        ),
    ] = None,
    blade_points: Annotated[
        int | None,
        typer.Option(
            help="Blade samples of the collision loss, tip to spine. Default: the preset's (quick 11, paper 5)."
        ),
    ] = None,
    lr: Annotated[float, typer.Option(help="Adam learning rate on the normalized actions.")] = 1e-2,
    collision_weight: Annotated[float, typer.Option(help="η_col.")] = 2e4,
    energy_weight: Annotated[
        list[float] | None,
        typer.Option(help="η_e; several values (--energy-weight 0 0.05 0.15) make one demos version each."),
    ] = None,
    dim: Annotated[int, typer.Option(help="Simulate in 2D (plane strain) or 3D.")] = 2,
    executor: Annotated[
        Executor, typer.Option(help="local worker processes, or a Ray cluster.")
    ] = Executor.local,
    workers: Annotated[int, typer.Option(help="Parallel workers (processes or Ray tasks).")] = 1,
    batch: Annotated[
        int | None, typer.Option(help="Demos per batched simulator. Default: the preset's.")
    ] = None,
    ray_address: Annotated[
        str | None, typer.Option(help="'auto' or host:port of a running cluster; default: start a local one.")
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume/--no-resume", help="Reuse demos an interrupted identical run finished.")
    ] = True,
    max_failures: Annotated[int, typer.Option(help="Commit even if up to this many demos fail.")] = 0,
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Optimize one expert cutting trajectory per train core on the differentiable simulator.

    Example: roboninja optimize-demos --preset quick --workers 2
    """
    from stages import optimize_demos as stage

    with user_errors():
        optimize = presets.optimize(preset)
        traj, sim, default_batch = optimize.traj, optimize.sim, optimize.batch
        eval_sim = optimize.evaluation if dim == 2 else None
        if dim not in (2, 3):
            raise ConfigError(f"--dim must be 2 or 3, got {dim}")
        if dim == 3:
            sim = dataclasses.replace(presets.simulator(preset, 3), max_actions=traj.n_actions)
        traj = replace_checked(
            traj,
            iters=iters,
            warm_iters=warm_iters,
            blade_points=blade_points,
            lr=lr,
            collision_weight=collision_weight,
        )
        if workers < 1 or (batch is not None and batch < 1) or max_failures < 0:
            raise ConfigError("--workers and --batch must be at least 1, --max-failures at least 0")
        settings = stage.RunSettings(executor, workers, ray_address, max_failures, batch or default_batch)
        store = open_store(data_dir)
        if not resume:
            stage.discard_runs(store)
        with progress_bars() as on_step:
            summaries = stage.run(
                store, cores, traj, sim, settings, list(energy_weight or []), on_step, eval_sim
            )
    if json_out:
        emit_json(summaries if len(summaries) > 1 else summaries[0])
        return
    table = Table("version", "η_e", "demos", "cut", "initial cut", "collisions", "energy", "max/step")
    for s in summaries:
        table.add_row(
            s.ref,
            f"{s.energy_weight:g}",
            str(s.demos),
            f"{s.mean_cut_geometric:.3f}",
            f"{s.mean_initial_cut_geometric:.3f}",
            str(s.total_collisions),
            f"{s.mean_energy_total:.2f}",
            f"{s.mean_energy_max:.2f}",
        )
    out.print(table)
    for s in summaries:
        if s.failures:
            out.print(f"{s.ref}: {len(s.failures)} demo(s) failed and were left out: {s.failures}")

"""The `train` command: every stage from cores to deployable models."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from ninja_cli import presets
from ninja_cli.cli.console import emit_json, out, progress_bars, user_errors
from ninja_cli.cli.options import (
    DataDir,
    DeviceOpt,
    JsonOut,
    PrecisionOpt,
    PresetOpt,
    TensorboardOpt,
    check_output_folder,
    comma_items,
    open_store,
)
from ninja_cli.compute.executors import Executor
from ninja_cli.config import Precision, Preset
from ninja_cli.errors import ConfigError


def train(
    preset: PresetOpt = Preset.quick,
    cores: Annotated[str, typer.Option(help="Cores to train on.")] = "cores@latest",
    workers: Annotated[
        int,
        typer.Option(
            help="Cores to use. With 2 or more on the CPU, the estimator and then the RL baseline"
            " train on one core while optimize-demos runs on the others (Ray tasks with --executor"
            " ray); the non-adaptive and adaptive policies then train on whichever core is free first."
        ),
    ] = 1,
    executor: Annotated[
        Executor, typer.Option(help="Where optimize-demos runs: local processes or Ray.")
    ] = Executor.local,
    ray_address: Annotated[
        str | None, typer.Option(help="'auto' or host:port of a running Ray cluster.")
    ] = None,
    estimator: Annotated[
        str | None,
        typer.Option(help="Use this estimator instead of training one (same image size as the cores)."),
    ] = None,
    evaluate_ahead: Annotated[
        str | None,
        typer.Option(
            help="Comma list of envs (geometric, mpm). With --workers 2 or more, a core that would"
            " only wait for the other chain runs the episodes of the methods already trained that"
            " `roboninja evaluate --env ENVS --collision RULES --preset P --workers N` (its other"
            " options at their defaults, N this --workers) needs; that evaluate then resumes them."
        ),
    ] = None,
    evaluate_collision: Annotated[
        str, typer.Option(help="The collision rules of --evaluate-ahead: blade, tip or a comma list.")
    ] = "blade",
    tensorboard: TensorboardOpt = None,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = Precision.auto,
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Run every stage from cores to deployable models, skipping stages already done.

    optimize-demos → augment-tolerance (non-adaptive + adaptive) → train-policy (non-adaptive), and
    train-estimator → train-policy (the RL baseline); the adaptive policy last. A second identical
    call does no work.

    Example: roboninja gen-cores --preset quick && roboninja train --preset quick --workers 2
    --evaluate-ahead geometric,mpm --evaluate-collision tip,blade
    """
    from ninja_cli.learning.nets.training import resolve_device
    from stages import evaluate, optimize_demos
    from stages import train as stage

    with user_errors():
        check_output_folder(tensorboard, "--tensorboard")
        if workers < 1:
            raise ConfigError("--workers must be at least 1")
        ahead = None
        if evaluate_ahead is not None:
            envs = comma_items(evaluate_ahead, "--evaluate-ahead")
            rules = comma_items(evaluate_collision, "--evaluate-collision")
            bad = [e for e in envs if e not in evaluate.ENVS] + [
                r for r in rules if r not in evaluate.COLLISION_RULES
            ]
            if bad:
                raise ConfigError(
                    f"unknown {bad[0]!r}: --evaluate-ahead takes {', '.join(evaluate.ENVS)}, "
                    f"--evaluate-collision takes {', '.join(evaluate.COLLISION_RULES)}"
                )
            if workers < 2:
                raise ConfigError(
                    "--evaluate-ahead fills a core's wait for the other chain: it needs --workers 2 or more"
                )
            ahead = stage.EvaluateAhead(tuple(envs), tuple(rules), workers)
        batch = presets.optimize(preset).batch
        settings = optimize_demos.RunSettings(executor, workers, ray_address, 0, batch)
        with progress_bars() as on_step:
            summary = stage.run(
                open_store(data_dir),
                cores,
                preset,
                settings,
                device=resolve_device(device),
                precision=precision,
                estimator_ref=estimator,
                tensorboard=tensorboard,
                ahead=ahead,
                on_step=on_step,
            )
    if json_out:
        emit_json(summary)
        return
    table = Table("stage", "version", "", "time", "headline")
    for row in summary.stages:
        if row.value is None:
            headline = f"{row.metric}: no such split"
        elif row.metric == "tuples":
            headline = f"{int(row.value)} tuples"
        else:
            headline = f"{row.metric} {row.value:.3f}"
        table.add_row(row.stage, row.ref, "reused" if row.reused else "new", f"{row.seconds:.0f} s", headline)
    out.print(table)
    out.print(f"{summary.cores} → deployable models in {summary.seconds:.0f} s")
    if ahead is not None:
        out.print(
            f"evaluation episodes run ahead: {summary.ahead_episodes} (`roboninja evaluate` resumes"
            f" them); {summary.ahead_idle_s:.0f} s of the wait found none left to run"
        )
    for note in summary.notes:
        out.print(note)

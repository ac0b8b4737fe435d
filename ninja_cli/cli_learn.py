"""The learning stages: `augment-tolerance`, `train-estimator`, `train-policy` and `train`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from ninja_cli.config import Preset
from ninja_cli.console import emit_json, out, progress_bars, user_errors
from ninja_cli.errors import ConfigError
from ninja_cli.executors import Executor
from ninja_cli.options import DataDir, JsonOut, open_store, replace_checked

PresetOpt = Annotated[Preset, typer.Option(help="tiny (tests), quick (laptop, minutes), paper (GPU scale).")]
DeviceOpt = Annotated[str, typer.Option(help="auto (CUDA when present), cpu or cuda.")]
ResumeOpt = Annotated[
    bool,
    typer.Option(
        "--resume/--no-resume", help="Continue an interrupted identical training from its checkpoint."
    ),
]
EpochsOpt = Annotated[int | None, typer.Option(help="Training epochs. Default: the preset's.")]
TensorboardOpt = Annotated[
    Path | None,
    typer.Option(help="Also write TensorBoard event files of the loss curves here (local only)."),
]


def augment_tolerance(
    demos: Annotated[str, typer.Option(help="Demos dataset to augment.")] = "demos@latest",
    cores: Annotated[
        str | None, typer.Option(help="Cores the demos were optimized on. Default: the demos' own parent.")
    ] = None,
    preset: PresetOpt = Preset.quick,
    tolerance_range: Annotated[float, typer.Option(help="τ ~ U[0, range], scene units.")] = 0.02,
    funnel_std: Annotated[
        float, typer.Option(help="σ of the direction/blade-angle noise, radians (the original: 0.04).")
    ] = 0.25,
    samples_per_step: Annotated[int, typer.Option(help="Tuples drawn per demo step.")] = 32,
    last_iterations: Annotated[
        int | None,
        typer.Option(
            help="Draw paths from the optimizer's last N iterations. Default: the preset's (quick 10, paper 50)."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Random seed; same seed, same tuples.")] = 0,
    non_adaptive: Annotated[
        bool, typer.Option("--non-adaptive", help="Write the non-adaptive baseline's data (τ = 0, no noise).")
    ] = False,
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Turn expert demos into tolerance-augmented (τ, s*, a, ŝ) tuples → a `policy-data` version.

    Example: roboninja augment-tolerance --demos demos@latest --samples-per-step 32
    """
    from stages import augment_tolerance as stage
    from stages.train import augment_preset

    with user_errors():
        config = replace_checked(
            augment_preset(preset, not non_adaptive),
            tolerance_range=tolerance_range,
            funnel_std=funnel_std,
            samples_per_step=samples_per_step,
            last_iterations=last_iterations,
            seed=seed,
        )
        summary = stage.run(open_store(data_dir), demos, cores, config)
    if json_out:
        emit_json(summary)
        return
    verb = "reused" if summary.reused else "committed"
    out.print(
        f"{verb} [bold]{summary.ref}[/bold]: {summary.tuples} {summary.kind} tuples from {summary.demos} demos"
    )


def train_estimator(
    cores: Annotated[
        str, typer.Option(help="Cores to learn from (train split) and measure on (eval, OOD).")
    ] = "cores@latest",
    preset: PresetOpt = Preset.quick,
    epochs: EpochsOpt = None,
    extra_cores: Annotated[
        int | None,
        typer.Option(help="Fresh train-distribution cores added to the train split. Default: the preset's."),
    ] = None,
    resume: ResumeOpt = True,
    tensorboard: TensorboardOpt = None,
    device: DeviceOpt = "auto",
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Train the U-Net state estimator (sparse collision points → core mask) → an `estimator` version.

    Example: roboninja train-estimator --preset quick --extra-cores 1000
    """
    from ninja_cli.nets.training import resolve_device
    from stages import train_estimator as stage

    with user_errors():
        settings = _checked(lambda: stage.with_overrides(stage.preset_settings(preset), epochs, extra_cores))
        with progress_bars() as on_step:
            summary = stage.run(
                open_store(data_dir),
                cores,
                settings,
                device=resolve_device(device),
                resume=resume,
                tensorboard=tensorboard,
                on_step=on_step,
            )
    if json_out:
        emit_json({"ref": summary.ref, "seconds": summary.seconds, "metrics": summary.metrics})
        return
    table = Table("split", *(f"IoU k={k}" for k in ("0", "3", "5", "9")), "front error k=5 (mm)")
    for split in ("eval", "ood"):
        for name, metrics in (
            (split, summary.metrics.get(split)),
            (f"{split} prior", summary.metrics["prior"].get(split)),
        ):
            if metrics:
                table.add_row(
                    name,
                    *(f"{metrics['iou'][k]:.3f}" for k in ("0", "3", "5", "9")),
                    f"{metrics['front_error_mm']['5']:.2f}",
                )
    out.print(table)
    out.print(
        f"{'reused' if summary.reused else 'committed'} [bold]{summary.ref}[/bold] in {summary.seconds:.0f} s"
    )


def train_policy(
    data: Annotated[
        str, typer.Option(help="policy-data version (adaptive or non-adaptive).")
    ] = "policy-data@latest",
    preset: PresetOpt = Preset.quick,
    epochs: EpochsOpt = None,
    resume: ResumeOpt = True,
    tensorboard: TensorboardOpt = None,
    device: DeviceOpt = "auto",
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Train the cutting policy on policy-data → a `policy` version, then validate it by rollouts.

    Example: roboninja train-policy --data policy-data@v1 --preset quick
    """
    from ninja_cli.nets.training import resolve_device
    from stages import train_policy as stage

    with user_errors():
        settings = _checked(lambda: stage.with_overrides(stage.preset_settings(preset), epochs))
        with progress_bars() as on_step:
            summary = stage.run(
                open_store(data_dir),
                data,
                settings,
                device=resolve_device(device),
                resume=resume,
                tensorboard=tensorboard,
                on_step=on_step,
            )
    if json_out:
        emit_json(
            {
                "ref": summary.ref,
                "seconds": summary.seconds,
                "kind": summary.kind,
                "validation": summary.validation,
            }
        )
        return
    table = Table("split", "τ", "collision-free", "cut (geometric)", "clearance (mm)")
    for split, by_tau in summary.validation.items():
        for tau, m in by_tau.items():
            table.add_row(
                split,
                tau,
                f"{m['collision_free']:.2f}",
                f"{m['cut_geometric']:.3f}",
                f"{m['mean_clearance_mm']:.2f}",
            )
    out.print(table)
    out.print(
        f"{'reused' if summary.reused else 'committed'} [bold]{summary.ref}[/bold] ({summary.kind}) in {summary.seconds:.0f} s"
    )


def train(
    preset: PresetOpt = Preset.quick,
    cores: Annotated[str, typer.Option(help="Cores to train on.")] = "cores@latest",
    workers: Annotated[
        int, typer.Option(help="Parallel optimize-demos workers (processes or Ray tasks).")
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
    tensorboard: TensorboardOpt = None,
    device: DeviceOpt = "auto",
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Run every stage from cores to deployable models, skipping stages already done.

    optimize-demos → augment-tolerance (adaptive + non-adaptive) → train-estimator → train-policy
    (adaptive + non-adaptive). A second identical call does no work.

    Example: roboninja gen-cores --preset quick && roboninja train --preset quick --workers 2
    """
    from ninja_cli.nets.training import resolve_device
    from stages import optimize_demos
    from stages import train as stage

    with user_errors():
        if workers < 1:
            raise ConfigError("--workers must be at least 1")
        _, _, batch = optimize_demos.optimize_preset(preset)
        settings = optimize_demos.RunSettings(executor, workers, ray_address, 0, batch)
        with progress_bars() as on_step:
            summary = stage.run(
                open_store(data_dir),
                cores,
                preset,
                settings,
                device=resolve_device(device),
                estimator_ref=estimator,
                tensorboard=tensorboard,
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


def _checked(make):
    """Build settings, turning their range checks into one-line user errors."""
    try:
        return make()
    except ValueError as e:
        raise ConfigError(str(e)) from None

"""The `train-estimator` command: cores → a U-Net state estimator."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from ninja_cli import presets
from ninja_cli.cli.console import emit_json, out, progress_bars, user_errors
from ninja_cli.cli.options import (
    DataDir,
    DeviceOpt,
    EpochsOpt,
    JsonOut,
    PrecisionOpt,
    PresetOpt,
    ResumeOpt,
    TensorboardOpt,
    check_output_folder,
    checked,
    open_store,
)
from ninja_cli.config import Precision, Preset


def train_estimator(
    cores: Annotated[
        str, typer.Option(help="Cores to learn from (train split) and measure on (eval, OOD).")
    ] = "cores@latest",
    preset: PresetOpt = Preset.quick,
    epochs: EpochsOpt = None,
    extra_cores: Annotated[
        int | None,
        typer.Option(help="Fresh cores added to the train split. Default: the preset's."),
    ] = None,
    shapes: Annotated[
        str | None,
        typer.Option(
            help="The extra cores' family: spline3 (the train split's generator) or broad (one in "
            "four of them a 5-6-knot spline, blob or 5-8-gon; no OOD generator). Default: the preset's."
        ),
    ] = None,
    core_weight: Annotated[
        float | None,
        typer.Option(
            help="BCE weight of core pixels: above 1 the mask (P(core) ≥ 1 − S_thr) covers more of"
            " what the net is unsure of, so a path along it cuts into the core less. Default: the preset's."
        ),
    ] = None,
    contacts: Annotated[
        str | None,
        typer.Option(
            help="Where the samples' collision points come from: contour (spread over the part of"
            " the contour a knife can touch) or rollout (half of the samples from where rolled-out"
            " cuts, each following another core's front, met the core). Default: the preset's."
        ),
    ] = None,
    resume: ResumeOpt = True,
    tensorboard: TensorboardOpt = None,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = Precision.auto,
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Train the U-Net state estimator (sparse collision points → core mask) → an `estimator` version.

    Example: roboninja train-estimator --preset quick --extra-cores 1000
    """
    from ninja_cli.learning.nets.training import resolve_device
    from stages import train_estimator as stage

    with user_errors():
        check_output_folder(tensorboard, "--tensorboard")
        settings = checked(
            lambda: stage.with_overrides(
                presets.estimator(preset), epochs, extra_cores, precision, shapes, core_weight, contacts
            )
        )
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
    table = Table(
        "split", *(f"IoU k={k}" for k in ("0", "3", "5", "9")), "front error k=5 (mm)", "under-cover k=5 (mm)"
    )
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
                    # versions trained before the under-cover metric have none
                    f"{metrics['under_cover_mm']['5']:.2f}" if "under_cover_mm" in metrics else "—",
                )
    out.print(table)
    out.print(
        f"{'reused' if summary.reused else 'committed'} [bold]{summary.ref}[/bold] in {summary.seconds:.0f} s"
    )

"""The `gen-cores` command: procedural in-distribution and OOD cores → a `cores` version."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from ninja_cli import presets
from ninja_cli.cli.console import emit_json, out, progress_bars, user_errors
from ninja_cli.cli.options import SEED_MAX, DataDir, JsonOut, open_store, replace_checked
from ninja_cli.config import Preset, SceneConfig


def print_cores_summary(summary, verb: str) -> None:
    table = Table("split/category", "cores")
    for key, count in summary.counts.items():
        table.add_row(key, str(count))
    out.print(table)
    out.print(
        f"{verb} [bold]{summary.ref}[/bold] ({summary.n_cores} cores, hash {summary.content_hash[:12]})"
    )
    if summary.exported_meshes:
        out.print(
            f"wrote {len(summary.exported_meshes)} STL meshes to {Path(summary.exported_meshes[0]).parent}"
        )


def gen_cores(
    preset: Annotated[
        Preset, typer.Option(help="Size: tiny (tests), quick (laptop), paper (300/50/50).")
    ] = Preset.quick,
    n_train: Annotated[
        int | None, typer.Option(help="Train cores (in-distribution). Default: the preset's.")
    ] = None,
    n_eval: Annotated[
        int | None, typer.Option(help="Eval cores (in-distribution). Default: the preset's.")
    ] = None,
    n_ood: Annotated[
        int | None, typer.Option(help="OOD cores, spread over 5 categories. Default: the preset's.")
    ] = None,
    seed: Annotated[
        int | None, typer.Option(help="Random seed; same seed, same cores.", min=0, max=SEED_MAX)
    ] = None,
    resolution: Annotated[int | None, typer.Option(help="Mask/SDF image size in pixels.")] = None,
    contour_samples: Annotated[
        int | None, typer.Option(help="Points along spline and ellipse contours.")
    ] = None,
    export_meshes: Annotated[
        Path | None,
        typer.Option("--export-meshes", help="Also write one STL per core (mm) into this folder."),
    ] = None,
    meters_per_unit: Annotated[float, typer.Option(help="Real-world scale for exported meshes.")] = 0.5,
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Generate train/eval spline cores and the 5 OOD categories into a new `cores` version.

    Example: roboninja gen-cores --preset quick --export-meshes meshes/
    """
    from stages import gen_cores as stage

    with user_errors():
        config = presets.cores(preset)
        config = replace_checked(
            config,
            n_train=n_train,
            n_eval=n_eval,
            n_ood=n_ood,
            seed=seed,
            contour_samples=contour_samples,
        )
        config = replace_checked(config, image=replace_checked(config.image, resolution=resolution))
        scene = replace_checked(SceneConfig(), meters_per_unit=meters_per_unit)
        with progress_bars() as on_step:
            summary = stage.run(open_store(data_dir), config, scene, mesh_dir=export_meshes, on_step=on_step)
    if json_out:
        emit_json(summary)
    else:
        print_cores_summary(summary, "committed")

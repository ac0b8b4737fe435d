"""The `import-cores` command: your own contours and meshes → a `cores` version."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ninja_cli import presets
from ninja_cli.cli.console import emit_json, progress_bars, user_errors
from ninja_cli.cli.gen_cores import print_cores_summary
from ninja_cli.cli.options import DataDir, JsonOut, open_store, replace_checked
from ninja_cli.config import Placement, Preset, SceneConfig, Units


def import_cores(
    files: Annotated[
        list[Path], typer.Argument(help="Contours (.csv/.json of x,y) or meshes (.stl/.obj/.ply).")
    ],
    units: Annotated[Units, typer.Option(help="Units of the coordinates in the files.")] = Units.scene,
    place: Annotated[
        Placement,
        typer.Option(help="as-is: keep coordinates; board: bottom on the board, back at x=0.5525."),
    ] = Placement.as_is,
    section_z: Annotated[
        float | None,
        typer.Option(help="Height of the mesh cross-section, in the file's units. Default: mid-height."),
    ] = None,
    preset: Annotated[Preset, typer.Option(help="Image resolution of the preset to match.")] = Preset.quick,
    resolution: Annotated[
        int | None, typer.Option(help="Mask/SDF image size (overrides the preset).")
    ] = None,
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Import your own cores into a new `cores` version (split `custom`); all files or none.

    Example: roboninja import-cores avocado_seed.stl --units mm --place board
    """
    from stages import import_cores as stage

    with user_errors():
        image = replace_checked(presets.cores(preset).image, resolution=resolution)
        with progress_bars() as on_step:
            summary = stage.run(
                open_store(data_dir),
                files,
                SceneConfig(),
                image,
                units=units,
                placement=place,
                section_z=section_z,
                on_step=lambda done, total: on_step("rasterizing", done, total),
            )
    if json_out:
        emit_json(summary)
    else:
        print_cores_summary(summary, "imported")

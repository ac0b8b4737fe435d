"""The `roboninja` command line: one command per pipeline stage, plus `data`.

Examples:
    roboninja gen-cores --preset quick
    roboninja data show cores@latest --plot cores.png
    roboninja import-cores my_core.csv --units mm --place board
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, TypeVar

import typer
from rich.table import Table

from ninja_cli import __version__
from ninja_cli.cli_data import app as data_app
from ninja_cli.cli_sim import app as sim_app
from ninja_cli.config import Preset, SceneConfig, cores_preset
from ninja_cli.console import emit_json, out, progress_bars, state, user_errors
from ninja_cli.errors import ConfigError
from ninja_cli.executors import Executor
from ninja_cli.geometry.io import Placement, Units
from ninja_cli.options import DataDir, JsonOut, open_store

if TYPE_CHECKING:
    pass

C = TypeVar("C")

app = typer.Typer(
    help="RoboNinja: learn to cut the soft part of an object away from its hidden rigid core.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
app.add_typer(data_app, name="data")
app.add_typer(sim_app, name="sim")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"roboninja {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks for expected errors too.")] = False,
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit."),
    ] = False,
) -> None:
    """Stages read and write versioned datasets under --data-dir (default ./data)."""
    state.debug = debug


def _replace(config, **changes):
    """`dataclasses.replace` with the config's own range checks turned into user errors."""
    try:
        return dataclasses.replace(config, **{k: v for k, v in changes.items() if v is not None})
    except ValueError as e:
        raise ConfigError(str(e)) from None


def _print_cores_summary(summary, verb: str) -> None:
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


@app.command("gen-cores")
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
    seed: Annotated[int | None, typer.Option(help="Random seed; same seed, same cores.")] = None,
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
        config = cores_preset(preset)
        config = _replace(
            config,
            n_train=n_train,
            n_eval=n_eval,
            n_ood=n_ood,
            seed=seed,
            contour_samples=contour_samples,
        )
        config = _replace(config, image=_replace(config.image, resolution=resolution))
        scene = _replace(SceneConfig(), meters_per_unit=meters_per_unit)
        with progress_bars() as on_step:
            summary = stage.run(open_store(data_dir), config, scene, mesh_dir=export_meshes, on_step=on_step)
    if json_out:
        emit_json(summary)
    else:
        _print_cores_summary(summary, "committed")


@app.command("import-cores")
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
        image = _replace(cores_preset(preset).image, resolution=resolution)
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
        _print_cores_summary(summary, "imported")


@app.command("optimize-demos")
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
    from ninja_cli.sim.config import sim_preset
    from stages import optimize_demos as stage

    with user_errors():
        traj, sim, default_batch = stage.optimize_preset(preset)
        eval_sim = stage.evaluation_preset(preset) if dim == 2 else None
        if dim not in (2, 3):
            raise ConfigError(f"--dim must be 2 or 3, got {dim}")
        if dim == 3:
            sim = dataclasses.replace(sim_preset(preset, 3), max_actions=traj.n_actions)
        traj = _replace(traj, iters=iters, lr=lr, collision_weight=collision_weight)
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


def _expand_multi_value_options(
    argv: list[str], options: tuple[str, ...] = ("--energy-weight",)
) -> list[str]:
    """Let `--energy-weight 0 0.05 0.15` mean three values, as the paper's ablation reads."""
    out_args: list[str] = []
    i = 0
    while i < len(argv):
        out_args.append(argv[i])
        if argv[i] in options:
            j = i + 1
            values = []
            while j < len(argv) and not argv[j].startswith("--"):
                values.append(argv[j])
                j += 1
            for k, value in enumerate(values):
                if k:
                    out_args.append(argv[i])
                out_args.append(value)
            i = j
            continue
        i += 1
    return out_args


def main() -> None:
    """Console-script entry point."""
    import sys

    app(args=_expand_multi_value_options(sys.argv[1:]))

"""The `augment-tolerance` command: expert demos → tolerance-augmented policy data."""

from __future__ import annotations

from typing import Annotated

import typer

from ninja_cli import presets
from ninja_cli.cli.console import emit_json, out, user_errors
from ninja_cli.cli.options import SEED_MAX, DataDir, JsonOut, PresetOpt, open_store, replace_checked
from ninja_cli.config import Preset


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
    seed: Annotated[int, typer.Option(help="Random seed; same seed, same tuples.", min=0, max=SEED_MAX)] = 0,
    non_adaptive: Annotated[
        bool,
        typer.Option(
            "--non-adaptive", help="Write the non-adaptive baseline's data (τ = 0, the same funnel noise)."
        ),
    ] = False,
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Turn expert demos into tolerance-augmented (τ, s*, a, ŝ) tuples → a `policy-data` version.

    Example: roboninja augment-tolerance --demos demos@latest --samples-per-step 32
    """
    from stages import augment_tolerance as stage

    with user_errors():
        config = replace_checked(
            presets.augment(preset, not non_adaptive),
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

"""The learning stages: `augment-tolerance`, `train-estimator`, `train-policy` and `train`."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from ninja_cli.config import Precision, Preset
from ninja_cli.console import emit_json, out, progress_bars, user_errors
from ninja_cli.errors import ConfigError
from ninja_cli.executors import Executor
from ninja_cli.options import DataDir, JsonOut, PrecisionOpt, open_store, replace_checked

if TYPE_CHECKING:  # torch and the store load only when a command runs
    import torch

    from ninja_cli.store import Store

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
    from ninja_cli.nets.training import resolve_device
    from stages import train_estimator as stage

    with user_errors():
        settings = _checked(
            lambda: stage.with_overrides(
                stage.preset_settings(preset), epochs, extra_cores, precision, shapes, core_weight, contacts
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


class PolicyKind(str, Enum):
    """Which policy train-policy makes: from policy-data (the two supervised kinds) or by RL."""

    adaptive = "adaptive"
    non_adaptive = "non_adaptive"
    rl = "rl"


def train_policy(
    data: Annotated[
        str | None,
        typer.Option(
            help="policy-data version (adaptive or non-adaptive). Default: the newest, of --kind if given."
        ),
    ] = None,
    kind: Annotated[
        PolicyKind | None,
        typer.Option(
            help="adaptive / non_adaptive: learn from policy-data; rl: the SAC baseline, on cores + estimator. "
            "Default: the data's kind."
        ),
    ] = None,
    cores: Annotated[
        str | None, typer.Option(help="--kind rl: cores to learn on (train split). Default: cores@latest.")
    ] = None,
    estimator: Annotated[
        str | None,
        typer.Option(
            help="--kind rl: estimator the policy reads the core through. Default: estimator@latest."
        ),
    ] = None,
    seed: Annotated[
        int | None,
        typer.Option(
            help="Random seed. adaptive / non_adaptive: initial weights and batch order (train one"
            " policy per seed to measure their spread). --kind rl: the first seed (paper: 3 seeds"
            " from it, the best kept). Default: 0."
        ),
    ] = None,
    preset: PresetOpt = Preset.quick,
    epochs: EpochsOpt = None,
    resume: ResumeOpt = True,
    tensorboard: TensorboardOpt = None,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = Precision.auto,
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Train a cutting policy → a `policy` version, then validate it by rollouts.

    From policy-data (adaptive or non-adaptive, by imitation), or with --kind rl the paper's RL
    baseline (SAC in the geometric scene, validated in the closed loop on held-out train cores).

    Example: roboninja train-policy --data policy-data@v1 --preset quick
    Example: roboninja train-policy --kind rl --cores cores@v1 --estimator estimator@v1
    """
    from ninja_cli.nets.training import resolve_device

    with user_errors():
        if kind is PolicyKind.rl:
            given = [
                name
                for name, value in (("--data", data), ("--epochs", epochs), ("--tensorboard", tensorboard))
                if value is not None
            ]
            if given:
                verb = "apply" if len(given) > 1 else "applies"
                raise ConfigError(
                    f"{', '.join(given)} {verb} to the adaptive and non_adaptive kinds, not to --kind rl"
                )
            _train_rl(
                cores,
                estimator,
                seed,
                preset,
                resolve_device(device),
                precision,
                open_store(data_dir),
                json_out,
            )
            return
        given = [
            name for name, value in (("--cores", cores), ("--estimator", estimator)) if value is not None
        ]
        if given:
            verb = "apply" if len(given) > 1 else "applies"
            raise ConfigError(f"{', '.join(given)} {verb} to --kind rl only")
        from stages import train_policy as stage

        store = open_store(data_dir)
        data_ref = _policy_data(store, data, kind.value if kind else None)
        settings = _checked(
            lambda: stage.with_overrides(stage.preset_settings(preset), epochs, precision, seed)
        )
        with progress_bars() as on_step:
            summary = stage.run(
                store,
                data_ref,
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


def _policy_data(store: Store, data: str | None, kind: str | None) -> str:
    """The policy-data ref to learn from: `data` (which must be of `kind`, if given), else the
    newest version of `kind`, else policy-data@latest."""
    from ninja_cli.errors import NinjaError
    from ninja_cli.store.refs import Ref

    if data is not None:
        ds = store.open(data, expect_kind="policy-data")
        if kind is not None and ds.attrs["kind"] != kind:
            raise NinjaError(
                f"{ds.ref} holds {ds.attrs['kind']} data, not {kind}; pass --data with {kind} data"
            )
        return ds.ref
    if kind is None:
        return "policy-data@latest"
    for version in reversed(store.versions("policy-data")):
        ds = store.open(Ref("policy-data", version=version))
        if ds.attrs["kind"] == kind:
            return ds.ref
    flag = " --non-adaptive" if kind == PolicyKind.non_adaptive.value else ""
    raise NinjaError(f"the store has no {kind} policy-data; make it with `roboninja augment-tolerance{flag}`")


def _train_rl(
    cores: str | None,
    estimator: str | None,
    seed: int | None,
    preset: Preset,
    device: torch.device,
    precision: Precision,
    store: Store,
    json_out: bool,
) -> None:
    """train-policy --kind rl: the SAC baseline, its closed-loop validation printed per split."""
    from stages import train_rl as stage

    settings = stage.with_seed(stage.preset_settings(preset), seed)
    with progress_bars() as on_step:
        summary = stage.run(
            store,
            cores or "cores@latest",
            estimator or "estimator@latest",
            settings,
            device=device,
            precision=precision,
            on_step=on_step,
        )
    if json_out:
        emit_json(
            {
                "ref": summary.ref,
                "seconds": summary.seconds,
                "kind": stage.KIND,
                "reused": summary.reused,
                "validation": summary.validation,
                "training": summary.training,
            }
        )
        return
    table = Table("split", "episodes", "completion", "cut mass", "collision ratio", "collisions")
    for split, m in summary.validation.items():
        table.add_row(
            split,
            str(m["episodes"]),
            f"{m['completion']:.2f}",
            f"{m['cut_mass']:.3f}",
            f"{m['collision_ratio']:.3f}",
            f"{m['collisions']:.1f}",
        )
    out.print(table)
    t = summary.training
    out.print(
        f"{'reused' if summary.reused else 'committed'} [bold]{summary.ref}[/bold] (rl): SAC, "
        f"{t['steps']} steps × {len(t['seeds'])} seed(s) in {t['seconds']:.0f} s, kept seed {t['kept_seed']}"
    )


def train(
    preset: PresetOpt = Preset.quick,
    cores: Annotated[str, typer.Option(help="Cores to train on.")] = "cores@latest",
    workers: Annotated[
        int,
        typer.Option(
            help="Parallel optimize-demos workers (processes or Ray tasks). With 2 or more, the"
            " non-adaptive and RL policies also train side by side, one core each."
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
    tensorboard: TensorboardOpt = None,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = Precision.auto,
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Run every stage from cores to deployable models, skipping stages already done.

    optimize-demos → augment-tolerance (non-adaptive + adaptive) → train-estimator → train-policy
    (non-adaptive, the RL baseline, adaptive). A second identical call does no work.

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
                precision=precision,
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

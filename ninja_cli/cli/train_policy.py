"""The `train-policy` command: the adaptive and non-adaptive policies, and the RL baseline."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from ninja_cli import presets
from ninja_cli.cli.console import emit_json, out, progress_bars, user_errors
from ninja_cli.cli.options import (
    SEED_MAX,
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
from ninja_cli.errors import ConfigError

if TYPE_CHECKING:  # torch and the store load only when a command runs
    import torch

    from ninja_cli.store import Store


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
            " from it, the best kept). Default: 0.",
            min=0,
            max=SEED_MAX,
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
    from ninja_cli.learning.nets.training import resolve_device

    with user_errors():
        check_output_folder(tensorboard, "--tensorboard")
        if kind is PolicyKind.rl:
            given = [name for name, value in (("--data", data), ("--epochs", epochs)) if value is not None]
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
                resume,
                tensorboard,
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
        settings = checked(lambda: stage.with_overrides(presets.policy(preset), epochs, precision, seed))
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

    if data is not None:
        ds = store.open(data, expect_kind="policy-data")
        if kind is not None and ds.attrs["kind"] != kind:
            raise NinjaError(
                f"{ds.ref} holds {ds.attrs['kind']} data, not {kind}; pass --data with {kind} data"
            )
        return ds.ref
    if kind is None:
        return "policy-data@latest"
    ds = store.newest("policy-data", kind=kind)
    if ds is not None:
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
    resume: bool,
    tensorboard: Path | None,
) -> None:
    """train-policy --kind rl: the SAC baseline, its closed-loop validation printed per split."""
    from stages import train_rl as stage

    settings = stage.with_seed(presets.rl(preset), seed)
    with progress_bars() as on_step:
        summary = stage.run(
            store,
            cores or "cores@latest",
            estimator or "estimator@latest",
            settings,
            device=device,
            precision=precision,
            resume=resume,
            tensorboard=tensorboard,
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

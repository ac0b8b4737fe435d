"""Options shared by every command, so each one spells them the same way."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, TypeVar

import typer

from ninja_cli.config import Precision, Preset
from ninja_cli.errors import ConfigError

if TYPE_CHECKING:
    from ninja_cli.store import Store

C = TypeVar("C")

DataDir = Annotated[
    Path | None,
    typer.Option(
        "--data-dir",
        envvar="ROBONINJA_DATA",
        help="Dataset store root. Default: $ROBONINJA_DATA, else ./data.",
        show_default=False,
    ),
]
JsonOut = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON on stdout.")]
PrecisionOpt = Annotated[
    Precision,
    typer.Option(
        help="Network arithmetic: auto (bf16 only where this machine has bf16 units and it measures "
        "faster; float32 otherwise), fp32, or bf16 (emulated, ~20-40x slower, on CPUs without bf16 units)."
    ),
]


def open_store(data_dir: Path | None) -> Store:
    from ninja_cli.store import Store  # zarr is heavy; the Pi's `sensor serve` never needs it

    return Store(data_dir if data_dir is not None else Path("data"))


def replace_checked(config: C, **changes: object) -> C:
    """`dataclasses.replace` of the options given (None = keep), range errors as user errors."""
    try:
        return dataclasses.replace(config, **{k: v for k, v in changes.items() if v is not None})
    except ValueError as e:
        raise ConfigError(str(e)) from None


SEED_MAX = 2**32 - 1  # numpy's and gymnasium's seeds are unsigned 32-bit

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


def check_output_folder(path: Path | None, option: str) -> None:
    """Refuse a folder option that could not be written, before the work that ends by writing it
    (an evaluation's report was refused only after the whole evaluation ran)."""
    if path is None:
        return
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{option} {path}: exists and is not a folder")
    existing = next(p for p in (path, *path.parents) if p.exists())
    if not existing.is_dir():
        raise ConfigError(f"{option} {path}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"{option} {path}: {existing} is not writable")


def checked(make):
    """Build settings, turning their range checks into one-line user errors."""
    try:
        return make()
    except ValueError as e:
        raise ConfigError(str(e)) from None


def comma_items(text: str, option: str) -> list[str]:
    """A comma list option's items, in order, without repeats."""
    items = list(dict.fromkeys(t.strip() for t in text.split(",") if t.strip()))
    if not items:
        raise ConfigError(f"{option} needs at least one value")
    return items

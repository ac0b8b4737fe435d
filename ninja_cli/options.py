"""Options shared by every command, so each one spells them the same way."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ninja_cli.store import Store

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


def open_store(data_dir: Path | None) -> Store:
    return Store(data_dir if data_dir is not None else Path("data"))

"""Output for the CLI: data on stdout (human or `--json`), progress and errors on stderr."""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections.abc import Callable, Iterator
from typing import Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from ninja_cli.errors import NinjaError

out = Console()
err = Console(stderr=True)
EXIT_USER_ERROR = 2


class _State:
    debug = False


state = _State()


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """Turn expected failures into one line on stderr and exit code 2; bugs stay loud."""
    try:
        yield
    except NinjaError as e:
        if state.debug:
            err.print_exception()
        err.print(f"[red]error:[/red] {e}", soft_wrap=True, highlight=False, markup=True)
        raise typer.Exit(code=EXIT_USER_ERROR) from None


def fail(message: str) -> None:
    """Report a failure that is not an exception (e.g. verify found problems) and exit 2."""
    err.print(f"[red]error:[/red] {message}", soft_wrap=True, highlight=False)
    raise typer.Exit(code=EXIT_USER_ERROR)


def _json_default(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


def emit_json(obj: Any) -> None:
    """Print machine-readable output, and nothing else, on stdout (dataclasses become objects)."""
    typer.echo(json.dumps(obj, indent=2, default=_json_default))


@contextlib.contextmanager
def progress_bars() -> Iterator[Callable[[str, int, int], None]]:
    """Yield `on_step(label, done, total, info="")`; one bar per label, on stderr, gone when done."""
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=err,
        transient=True,
    ) as progress:
        tasks: dict[str, Any] = {}

        def on_step(label: str, done: int, total: int, info: str = "") -> None:
            if label not in tasks:
                tasks[label] = progress.add_task(label, total=total)
            description = f"{label} {info}" if info else label
            progress.update(tasks[label], completed=done, total=total, description=description)

        yield on_step

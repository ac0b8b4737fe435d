"""The `roboninja` command line: one command per pipeline stage, plus `data` and `sim`.

Each command lives in the module of this package named like its stage in `stages/`
(`train-estimator` in `train_estimator.py`), the groups in `data`, `sim` and `sensor`; shared
options and output are in `options` and `console`. This module only assembles them.

Examples:
    roboninja gen-cores --preset quick
    roboninja train --preset quick --workers 2
    roboninja evaluate --preset quick --workers 2
    roboninja data show estimator@latest --plot estimator.png
"""

from __future__ import annotations

import sys
from typing import Annotated, Any

import typer
from rich.markup import escape
from typer.core import TyperGroup

from ninja_cli import __version__
from ninja_cli.cli import (
    augment_tolerance,
    deploy,
    evaluate,
    gen_cores,
    import_cores,
    optimize_demos,
    train,
    train_estimator,
    train_policy,
)
from ninja_cli.cli.console import err, state
from ninja_cli.cli.data import app as data_app
from ninja_cli.cli.sensor import app as sensor_app
from ninja_cli.cli.sim import app as sim_app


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


class _Commands(TyperGroup):
    """The root group: expands multi-value options before click parses them, so the console
    script, `python -m ninja_cli` and typer's CliRunner read them alike."""

    def parse_args(self, ctx, args: list[str]) -> list[str]:
        return super().parse_args(ctx, _expand_multi_value_options(args))

    def main(self, *args: Any, standalone_mode: bool = True, **kwargs: Any) -> Any:
        """Usage errors (a bad choice, a value out of range) as one line, like every other error,
        instead of click's six-line box."""
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            code = super().main(*args, standalone_mode=False, **kwargs)
        except typer.TyperException as e:
            if type(e).__name__ != "NoArgsIsHelpError":  # typer has printed the help already
                ctx = getattr(e, "ctx", None)
                hint = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
                message = e.format_message().replace("Value error, ", "")
                err.print(f"[red]error:[/red] {escape(message)}{hint}", soft_wrap=True, highlight=False)
            sys.exit(e.exit_code)
        except typer.Abort:
            err.print("Aborted.")
            sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)


app = typer.Typer(
    cls=_Commands,
    help="RoboNinja: learn to cut the soft part of an object away from its hidden rigid core.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
app.add_typer(data_app, name="data")
app.add_typer(sim_app, name="sim")
app.add_typer(sensor_app, name="sensor")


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


app.command("gen-cores")(gen_cores.gen_cores)
app.command("import-cores")(import_cores.import_cores)
app.command("optimize-demos")(optimize_demos.optimize_demos)
app.command("augment-tolerance")(augment_tolerance.augment_tolerance)
app.command("train-estimator")(train_estimator.train_estimator)
app.command("train-policy")(train_policy.train_policy)
app.command("train")(train.train)
app.command("evaluate")(evaluate.evaluate)
app.command("deploy")(deploy.deploy)


def main() -> None:
    """Console-script entry point."""
    app()

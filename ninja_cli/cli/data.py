"""`roboninja data …`: list, inspect, verify and trace dataset versions."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table
from rich.tree import Tree

from ninja_cli.cli.console import emit_json, fail, out, user_errors
from ninja_cli.cli.options import DataDir, JsonOut, open_store
from ninja_cli.errors import CorruptDataError, NinjaError, StoreError

app = typer.Typer(help="Inspect the versioned dataset store.", no_args_is_help=True)


def _size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


@app.command("ls")
def ls(data_dir: DataDir = None, json_out: JsonOut = False) -> None:
    """List every dataset version with its size, creation time and parents.

    Example: roboninja data ls --data-dir data
    """
    with user_errors():
        from ninja_cli.store.inspect import list_versions

        rows = list_versions(open_store(data_dir))
    if json_out:
        emit_json(rows)
        return
    table = Table("ref", "stage", "size", "created", "hash", "parents")
    for r in rows:
        if r.error:
            table.add_row(r.ref, "[red]unreadable[/red]", "", "", "", r.error)
        else:
            table.add_row(
                r.ref,
                r.stage,
                _size(r.size_bytes),
                r.created,
                r.content_hash[:12],
                ", ".join(r.parents) or "—",
            )
    out.print(table if rows else "no datasets yet (run `roboninja gen-cores`)")


@app.command("show")
def show(
    ref: Annotated[str, typer.Argument(help="kind@vN, kind@latest or kind@<hash-prefix>.")],
    plot: Annotated[Path | None, typer.Option("--plot", help="Draw the dataset into this PNG file.")] = None,
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Show a version's attributes and arrays; --plot draws kinds that can draw themselves.

    Example: roboninja data show cores@latest --plot cores.png
    """
    with user_errors():
        ds = open_store(data_dir).open(ref)
        from ninja_cli.store.inspect import describe

        info = describe(ds)
        if plot is not None:
            from ninja_cli.report.plots import PLOTTERS, missing_cores  # matplotlib only when asked for

            if ds.kind not in PLOTTERS:
                raise NinjaError(
                    f"{ds.ref}: '{ds.kind}' datasets cannot be plotted (plottable: {', '.join(PLOTTERS)})"
                )
            if plot.suffix.lower() != ".png":
                raise NinjaError(f"--plot {plot}: give a .png file name")
            try:
                info["plot"] = str(PLOTTERS[ds.kind](ds, plot))
                info["plot_note"] = missing_cores(ds)
            except NinjaError:
                raise
            except OSError as e:
                raise NinjaError(f"--plot {plot}: cannot write it ({e.strerror})") from e
            except Exception as e:  # undecodable chunks surface as assorted codec errors
                raise CorruptDataError(
                    f"{ds.ref}: cannot read its arrays ({type(e).__name__}); run `roboninja data verify {ds.ref}`"
                ) from e
    if json_out:
        emit_json(info)
        return
    attrs = info["attrs"]
    out.print(f"[bold]{info['ref']}[/bold]  {info['path']}  ({_size(info['size_bytes'])})")
    for key in ("stage", "created", "package_version", "content_hash"):
        out.print(f"  {key}: {attrs.get(key)}")
    out.print(f"  schema: {attrs['schema']['name']}/{attrs['schema']['version']}")
    parents = ", ".join(f"{p['kind']}@v{p['version']}" for p in attrs["parents"]) or "—"
    out.print(f"  parents: {parents}")
    if "exported_from" in attrs:
        source = attrs["exported_from"]
        made_from = ", ".join(f"{p['ref']} ({p['hash'][:12]})" for p in source.get("parents", [])) or "—"
        out.print(
            f"  exported from: {source.get('ref')} ({str(source.get('content_hash'))[:12]}), made from {made_from}"
        )
    out.print(f"  params: {attrs['params']}", soft_wrap=True)
    table = Table("array", "shape", "dtype", "chunks")
    weights = {p: a for p, a in info["arrays"].items() if p.startswith("weights/")}
    for path, a in info["arrays"].items():
        if path not in weights:
            table.add_row(path, str(tuple(a["shape"])), a["dtype"], str(tuple(a["chunks"])))
    if weights:  # a model: one row for its tensors rather than a hundred
        count = sum(math.prod(a["shape"]) for a in weights.values())
        table.add_row("weights/…", f"{len(weights)} tensors", f"{count:,} values", "")
    out.print(table)
    if "plot" in info:
        out.print(f"plot written to {info['plot']}")
    if info.get("plot_note"):
        out.print(f"note: {info['plot_note']}")


@app.command("verify")
def verify(
    ref: Annotated[str | None, typer.Argument(help="One version to check; default: every version.")] = None,
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Recompute content hashes and report exactly which array differs. Exit 2 on any problem.

    Example: roboninja data verify cores@v1
    """
    with user_errors():
        store = open_store(data_dir)
        if ref is None:
            targets = [(k, v) for k in store.kinds() for v in store.versions(k)]
            if not targets:
                raise StoreError(f"{store.root}: no datasets to verify")
        else:
            from ninja_cli.store import parse_ref

            targets = [store.resolve(parse_ref(ref))]
        from ninja_cli.store.inspect import verify_version

        results = [verify_version(store, k, v) for k, v in targets]
    bad = [r for r in results if not r.ok]
    if json_out:
        emit_json({"ok": not bad, "results": results})
    else:
        for r in results:
            out.print(f"{'[green]ok[/green]  ' if r.ok else '[red]BAD[/red] '} {r.ref}")
    if bad:
        fail("; ".join(f"{r.ref}: {p}" for r in bad for p in r.problems))


def _tree(node: dict[str, Any], tree: Tree) -> None:
    for parent in node["parents"]:
        label = f"{parent['ref']} [dim]{parent['hash'][:12]}[/dim]"
        if parent.get("error"):
            label += f" [red]({parent['error']})[/red]"
        _tree(parent, tree.add(label))


@app.command("lineage")
def lineage_cmd(
    ref: Annotated[str, typer.Argument(help="The version whose ancestry to show.")],
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Show the tree of parent datasets a version was made from.

    Example: roboninja data lineage demos@latest
    """
    with user_errors():
        store = open_store(data_dir)
        from ninja_cli.store.inspect import lineage

        root = lineage(store, store.open(ref))
    if json_out:
        emit_json(root)
        return
    tree = Tree(f"[bold]{root['ref']}[/bold] [dim]{root['hash'][:12]}[/dim] ({root['stage']})")
    _tree(root, tree)
    out.print(tree)


@app.command("export")
def export_cmd(
    ref: Annotated[str, typer.Argument(help="An estimator or policy version.")],
    folder: Annotated[
        Path, typer.Argument(help="Folder to write model.safetensors, config.json and README.md into.")
    ],
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Write a model as a Hugging Face model folder: `from_pretrained` (or, for the RL policy,
    `load_sac`) loads it without the store; README.md is its model card.

    Example: roboninja data export policy@latest my_policy/
    """
    from ninja_cli.datasets.models import export

    with user_errors():
        written = export(open_store(data_dir).open(ref), folder)
    if json_out:
        emit_json({"ref": ref, "files": [str(p) for p in written]})
    else:
        out.print(f"wrote {', '.join(str(p) for p in written)}")


@app.command("import")
def import_cmd(
    folder: Annotated[Path, typer.Argument(help="A folder written by `roboninja data export`.")],
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Commit an exported model folder as a new version, keeping the export's lineage.

    Example: roboninja data import my_policy/
    """
    from stages import import_model

    with user_errors():
        ds = import_model.run(open_store(data_dir), folder)
    if json_out:
        emit_json({"ref": ds.ref, "content_hash": ds.content_hash})
    else:
        out.print(f"imported [bold]{ds.ref}[/bold] from {folder}")

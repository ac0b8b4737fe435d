"""`roboninja evaluate`: the closed loop, every method, Table I, the report and the ablations."""

from __future__ import annotations

import json
from multiprocessing.pool import Pool
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from ninja_cli import presets
from ninja_cli.cli.console import emit_json, out, progress_bars, user_errors
from ninja_cli.cli.options import (
    DataDir,
    JsonOut,
    PrecisionOpt,
    check_output_folder,
    comma_items,
    open_store,
    replace_checked,
)
from ninja_cli.compute.executors import Executor
from ninja_cli.config import CORE_THRESHOLD, Precision, Preset
from ninja_cli.errors import ConfigError


def _loop(
    threshold: float | None,
    retract_steps: int | None,
    tolerance_increment: float | None,
    max_moves: int | None,
):
    from ninja_cli.evaluation.closed_loop import LoopConfig

    return replace_checked(
        LoopConfig(),
        threshold=threshold,
        retract_steps=retract_steps,
        tolerance_increment=tolerance_increment,
        max_moves=max_moves,
    )


def evaluate(
    preset: Annotated[
        Preset, typer.Option(help="Sizes the MPM grid: tiny (tests), quick (default), paper (GPU scale).")
    ] = Preset.quick,
    methods: Annotated[
        str, typer.Option(help="all, or a comma list of roboninja, non_adaptive, greedy, nn, rl.")
    ] = "all",
    env: Annotated[
        str,
        typer.Option(
            help="mpm (physics: energy and physical cut), geometric (fast, no energy), or a comma "
            "list: one evaluation and one Table I per env."
        ),
    ] = "mpm",
    cores: Annotated[
        str, typer.Option(help="Cores to evaluate on (imported ones too, with --split custom).")
    ] = "cores@latest",
    split: Annotated[str, typer.Option(help="Comma list of splits: eval, ood, custom.")] = "eval,ood",
    estimator: Annotated[str, typer.Option(help="State estimator version.")] = "estimator@latest",
    policy: Annotated[
        str | None, typer.Option(help="RoboNinja's (adaptive) policy. Default: the latest adaptive one.")
    ] = None,
    workers: Annotated[int, typer.Option(help="Parallel workers (processes or Ray tasks).")] = 1,
    executor: Annotated[Executor, typer.Option(help="local processes or Ray.")] = Executor.local,
    ray_address: Annotated[
        str | None, typer.Option(help="'auto' or host:port of a running Ray cluster.")
    ] = None,
    batch: Annotated[
        int | None,
        typer.Option(help="Episodes per job, run in lockstep. Default: all (geometric), ≤ 4 (mpm)."),
    ] = None,
    threshold: Annotated[
        float | None, typer.Option(help=f"S_thr, the estimator's mask threshold ({CORE_THRESHOLD}).")
    ] = None,
    retract_steps: Annotated[
        int | None, typer.Option(help="R_dis, moves retracted after a collision (8).")
    ] = None,
    tolerance_increment: Annotated[
        float | None, typer.Option(help="τ+, tolerance raise after a collision (0.005).")
    ] = None,
    max_moves: Annotated[
        int | None, typer.Option(help="Step cap per episode, retractions included (300).")
    ] = None,
    report: Annotated[
        Path | None,
        typer.Option(help="Also write a static HTML report (tables, figures, one page per episode) here."),
    ] = None,
    ablate: Annotated[
        str | None,
        typer.Option(
            help="Instead of Table I, sweep one parameter of RoboNinja: threshold, tolerance-increment or retract-steps."
        ),
    ] = None,
    collision: Annotated[
        str,
        typer.Option(
            help="Collision rule: blade (the whole swept blade meets the core; realistic), tip "
            "(the tip at the end of a move is in the core: the paper's Table I), or a comma list."
        ),
    ] = "blade",
    limit: Annotated[
        int | None,
        typer.Option(
            help="At most this many cores per split, spread over its categories (0: all). Default: "
            "10 in the MPM env at --preset quick (the quick set), all otherwise."
        ),
    ] = None,
    precision: PrecisionOpt = Precision.auto,
    data_dir: DataDir = None,
    json_out: JsonOut = False,
) -> None:
    """Run the methods in the closed loop on the eval and OOD cores → an `evaluation` version and Table I.

    Each episode: collision points → estimator → mask → distance image → method → next pose;
    on a collision the knife retracts R_dis moves and (RoboNinja) raises its tolerance. Table I
    is printed and written as Markdown, CSV and JSON under <data-dir>/tables/. Interrupted runs
    resume: rerun the same command.

    Examples: roboninja evaluate --preset quick --workers 2 --report report/
              roboninja evaluate --env geometric,mpm --collision tip,blade --workers 2
    """
    from stages import ablate as ablation
    from stages import evaluate as stage

    with user_errors():
        check_output_folder(report, "--report")
        if workers < 1:
            raise ConfigError("--workers must be at least 1")
        if batch is not None and batch < 1:
            raise ConfigError("--batch must be at least 1")
        splits = comma_items(split, "--split")
        envs, rules = comma_items(env, "--env"), comma_items(collision, "--collision")
        bad = [e for e in envs if e not in stage.ENVS] + [r for r in rules if r not in stage.COLLISION_RULES]
        if bad:
            raise ConfigError(
                f"unknown {bad[0]!r}: --env takes {', '.join(stage.ENVS)}, "
                f"--collision takes {', '.join(stage.COLLISION_RULES)}"
            )
        if limit is not None and limit < 0:
            raise ConfigError("--limit must be ≥ 0 (0: every core)")
        loop = _loop(threshold, retract_steps, tolerance_increment, max_moves)
        settings = stage.RunSettings(executor, workers, ray_address, batch)
        store = open_store(data_dir)

        def request(each_env: str, rule: str, chosen: list[str]) -> stage.EvaluationRequest:
            return stage.EvaluationRequest(
                cores,
                chosen,
                splits,
                each_env,
                preset,
                estimator=estimator,
                policy=policy,
                loop=loop,
                precision=precision,
                collision=rule,
                limit=presets.evaluation_cores(each_env, preset) if limit is None else limit,
            )

        if ablate is not None:
            if ablate not in ablation.ABLATIONS:
                raise ConfigError(f"--ablate must be one of {', '.join(ablation.ABLATIONS)}, got {ablate!r}")
            if len(envs) > 1 or len(rules) > 1:
                raise ConfigError("--ablate sweeps one env and one collision rule at a time")
            with progress_bars() as on_step:
                result = ablation.ablate(
                    store, ablate, request(envs[0], rules[0], ["roboninja"]), settings, on_step=on_step
                )
            _report_ablation(result, store.root / "tables", json_out)
            return
        chosen = stage.parse_methods(methods)
        requests = [request(each_env, rule, chosen) for each_env in envs for rule in rules]
        with progress_bars() as on_step:
            summaries = stage.run_many(store, requests, settings, on_step=on_step)
        done = []
        for summary in summaries:
            tables = _write_tables(summary, store.root / "tables")
            if not json_out:
                _print_summary(summary, tables)
            done.append((summary, tables))
        index = _write_reports(store, [s for s, _ in done], report, workers) if report is not None else None
    if json_out:
        blocks = [_json_block(summary, tables) for summary, tables in done]
        if len(blocks) == 1:
            emit_json(blocks[0] | {"report": str(index) if index else None})
        else:
            emit_json({"evaluations": blocks, "report": str(index) if index else None})
        return
    if index is not None:
        out.print(f"report: {index}")


def _json_block(summary, tables: list[Path]) -> dict:
    from ninja_cli.evaluation.episode_metrics import TABLE_KEYS as keys

    return {
        "ref": summary.ref,
        "seconds": summary.seconds,
        "env": summary.env,
        "collision": summary.collision,
        "episodes": summary.episodes,
        "resumed": summary.resumed,
        "reused": summary.reused,
        "models": summary.models,
        "table": {
            m: {s: {k: v[k] for k in keys} | {"ci": v.get("ci")} for s, v in by.items()}
            for m, by in summary.table.items()
        },
        "tables": [str(p) for p in tables],
    }


def _print_summary(summary, tables: list[Path]) -> None:
    _print_table(
        summary.table,
        summary.splits,
        f"Table I ({summary.env} env, {summary.collision} collisions, {summary.ref})",
    )
    out.print(f"tables: {', '.join(str(p) for p in tables)}")
    resumed = f", {summary.resumed} episodes resumed" if summary.resumed else ""
    out.print(
        f"{'reused' if summary.reused else 'committed'} [bold]{summary.ref}[/bold]: "
        f"{summary.episodes} episodes in {summary.seconds:.0f} s{resumed}"
    )


SHORT = ("Complete ↑", "Cut ↑", "Collide ↓", "Eng ↓", "Eng max ↓")


def _print_table(table: dict, splits: list[str], title: str) -> None:
    """The paper's layout (splits side by side) where the terminal is wide enough, else one
    block per split."""
    from ninja_cli.report.table import COLUMNS, SPLIT_LABELS, cell_with_interval, label

    groups = [splits] if out.width >= 40 + 52 * len(splits) else [[s] for s in splits]
    for group in groups:
        names = ", ".join(
            f"{SPLIT_LABELS.get(s, s)} ({'/'.join(map(str, sorted({int(b[s]['episodes']) for b in table.values()})))} cores)"
            for s in group
        )
        view = Table(title=f"{title}: {names}", title_justify="left")
        view.add_column("Method")
        for s in group:
            prefix = f"{s} " if len(group) > 1 else ""
            for name in SHORT:
                view.add_column(prefix + name, justify="right")
        for method, by_split in table.items():
            view.add_row(
                label(method), *(cell_with_interval(by_split[s], k, "\n") for s in group for k, _ in COLUMNS)
            )
        out.print(view)


def _write_tables(summary, folder: Path) -> list[Path]:
    from ninja_cli.report.table import write_tables

    stem = summary.ref.replace("@", "-")
    return write_tables(
        summary.table,
        summary.splits,
        folder,
        stem,
        f"Table I ({summary.env} env, {summary.collision} collisions, {summary.ref})",
    )


def _write_reports(store, summaries: list, folder: Path, workers: int) -> Path:
    """One evaluation: its report in `folder`. Several: one report each in `folder/<env>-<rule>/`
    and an index page linking them, so `--env geometric,mpm --collision tip,blade` keeps all four."""
    if len(summaries) == 1:
        return _write_report(store, summaries[0].ref, folder, workers)
    import contextlib
    import html

    from ninja_cli.compute.workers import spawn_pool

    links = []
    with spawn_pool(workers) if workers > 1 else contextlib.nullcontext() as pool:  # one start-up for all
        for summary in summaries:
            name = f"{summary.env}-{summary.collision}"
            page = _write_report(store, summary.ref, folder / name, workers, pool)
            links.append(
                f'<li><a href="{name}/{page.name}">{html.escape(summary.ref)}</a>: {summary.env} env, '
                f"{summary.collision} collisions</li>"
            )
    index = folder / "index.html"
    index.write_text(
        "<!doctype html><meta charset='utf-8'><title>roboninja evaluations</title>"
        "<h1>Evaluations</h1><ul>" + "".join(links) + "</ul>\n"
    )
    return index


def _write_report(store, ref: str, folder: Path, workers: int, pool: Pool | None = None) -> Path:
    from ninja_cli.report.ablation_plot import ablation_figure
    from ninja_cli.report.html_report import write_report
    from ninja_cli.report.plots import parent_cores
    from stages.ablate import ABLATIONS

    ds = store.open(ref, expect_kind="evaluation")
    cores = parent_cores(ds)
    assert cores is not None  # its cores were just read
    # the ablation figures of this env made so far (`--ablate`) join the report
    figures = (ablation_figure(store.root / "tables", p, ds.attrs["env"]) for p in ABLATIONS)
    ablations = sorted(f for f in figures if f.is_file())
    with progress_bars() as on_step:
        return write_report(
            ds,
            cores,
            folder,
            ablations,
            on_step=lambda done, total: on_step("report", done, total),
            workers=workers,
            pool=pool,
        )


def _report_ablation(result, folder: Path, json_out: bool) -> None:
    from ninja_cli.report.ablation_plot import ablation_figure, plot_ablation

    figure = ablation_figure(folder, result.parameter, result.env)
    folder.mkdir(parents=True, exist_ok=True)
    plot_ablation(result.parameter, result.values, result.results, result.splits, figure, result.default)
    data = figure.with_suffix(".json")
    data.write_text(
        json.dumps(
            {
                "parameter": result.parameter,
                "values": result.values,
                "env": result.env,
                "results": result.results,
            },
            indent=2,
        )
    )
    if json_out:
        emit_json(result.__dict__ | {"figure": str(figure), "data": str(data)})
        return
    view = Table(title=f"RoboNinja against {result.parameter} ({result.env} env)", title_justify="left")
    view.add_column(result.parameter, justify="right")
    for s in result.splits:
        view.add_column(f"{s} cut mass", justify="right")
        view.add_column(f"{s} collision", justify="right")
        view.add_column(f"{s} completion", justify="right")
    for value, cells in zip(result.values, result.results, strict=True):
        view.add_row(
            f"{value:g}",
            *(
                f"{cells[s][k]:.3f}"
                for s in result.splits
                for k in ("cut_mass", "collision_ratio", "completion")
            ),
        )
    out.print(view)
    out.print(f"figure: {figure}\ndata: {data} ({result.seconds:.0f} s)")

"""A static HTML report of an `evaluation` dataset: Table I, figures, and one page per episode.

Static on purpose: plain files with relative links and inline CSS, no scripts and nothing
fetched, so a report opens offline, from an archive or a CI artifact, in any browser.

Layout of `out/`: `index.html`, `figures/` (the summary and any extra figures), and
`episodes/<method>-<core>.html` beside its figure, `.svg`.
"""

from __future__ import annotations

import html
import json
import math
import re
import shutil
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from multiprocessing.pool import Pool
from pathlib import Path
from urllib.parse import quote

import numpy as np

from ninja_cli.compute.workers import spawn_pool
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.errors import NinjaError
from ninja_cli.report.episode_plots import (
    COLUMN_PX,
    RETRACT,
    EpisodeRecord,
    Evaluation,
    plot_episode,
    plot_summary,
    table_value,
)
from ninja_cli.report.table import COLUMNS, SPLIT_LABELS, cell, label
from ninja_cli.store.store import Dataset, Store

HIGHER_IS_BETTER = frozenset({"completion", "cut_mass"})  # Table I's ↑ columns; the rest are ↓
SUMMARY = "summary.png"
FIGURE = ".svg"  # an episode figure's suffix (plot_episode writes SVG)
SPLIT_ORDER = ("eval", "ood")  # the paper's in-distribution | OOD, then any other split

CSS = (
    "body { font: 14px/1.45 system-ui, sans-serif; margin: 1.5em auto; padding: 0 1em; color: #222;"
    f" max-width: {COLUMN_PX}px; }}"
    + """
h1 { font-size: 1.4em; } h2 { font-size: 1.15em; margin-top: 1.6em; }
table { border-collapse: collapse; margin: 0.5em 0; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; }
th { background: #f2f2f2; } td.text, th.text { text-align: left; }
tbody tr:nth-child(even) { background: #fafafa; }
td.best { font-weight: bold; }
tr.collision td { background: #fde2e2; } tr.retract td { color: #a33; }
tr.uncounted td { color: #999; font-style: italic; }
.outcome-complete { color: #1a7f37; } .outcome-failed { color: #b35900; }
img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figure { margin: 1em 0; } figcaption { color: #555; font-size: 0.9em; }
nav { margin: 0.5em 0; } nav a, nav span { margin-right: 1.2em; }
.meta { color: #555; } details { margin: 1em 0; } summary { cursor: pointer; font-weight: bold; }
pre { background: #f6f6f6; padding: 0.6em; overflow-x: auto; }
"""
)


def _e(value: object) -> str:
    return html.escape(str(value), quote=True)


def _href(*parts: str) -> str:
    """A relative URL to a file we named, escaped for an attribute."""
    return _e("/".join(quote(p) for p in parts))


def _page(title: str, body: str) -> str:
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
        f"<title>{_e(title)}</title>\n<style>{CSS}</style>\n</head>\n<body>\n{body}\n</body>\n</html>\n"
    )


def _ordered_splits(splits: Iterable[str]) -> list[str]:
    present = list(dict.fromkeys(splits))
    return [s for s in SPLIT_ORDER if s in present] + [s for s in present if s not in SPLIT_ORDER]


def table_one_html(table: Mapping[str, Mapping[str, Mapping[str, float]]], methods: Sequence[str]) -> str:
    """Table I: a row per method, the five metrics per split side by side, the best in bold."""
    methods = [m for m in methods if m in table] + [m for m in table if m not in methods]
    splits = _ordered_splits(s for m in methods for s in table[m])
    top = ['<th class="text" rowspan="2">Method</th>']
    for split in splits:
        counts = sorted({int(table[m][split].get("episodes", 0)) for m in methods if split in table[m]})
        n = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}–{counts[-1]}"
        top.append(f'<th colspan="{len(COLUMNS)}">{_e(SPLIT_LABELS.get(split, split))} (n = {n})</th>')
    sub = [f"<th>{_e(heading)}</th>" for _ in splits for _, heading in COLUMNS]
    best: dict[tuple[str, str], float] = {}
    for split in splits:
        for metric, _ in COLUMNS:
            finite = [v for m in methods if math.isfinite(v := table_value(table, m, split, metric))]
            if len(finite) > 1:
                best[split, metric] = max(finite) if metric in HIGHER_IS_BETTER else min(finite)
    rows = []
    for m in methods:
        cells = [f'<th class="text">{_e(label(m))}</th>']
        for split in splits:
            for metric, _ in COLUMNS:
                value = table_value(table, m, split, metric)
                mark = ' class="best"' if best.get((split, metric)) == value else ""
                cells.append(f"<td{mark}>{_e(cell(value))}</td>")
        rows.append(f"<tr>{''.join(cells)}</tr>")
    return (
        '<table class="table-i">\n<thead>\n'
        f"<tr>{''.join(top)}</tr>\n<tr>{''.join(sub)}</tr>\n</thead>\n"
        f"<tbody>\n{chr(10).join(rows)}\n</tbody>\n</table>"
    )


def _page_names(ev: Evaluation) -> list[str]:
    """`<method>-<core>` per episode, made file-safe and unique."""
    names: list[str] = []
    for e in range(len(ev)):
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{ev.method(e)}-{int(ev.core_index[e])}")
        names.append(name if name not in names else f"{name}-{e}")
    return names


def _outcome_cell(outcome: str) -> str:
    kind = "complete" if outcome == "complete" else "failed"
    return f'<td class="text outcome-{kind}">{_e(outcome)}</td>'


def _moves_table(episode: EpisodeRecord) -> str:
    """Every executed move; collisions shaded, retractions red, moves past `stop` greyed."""
    head = "".join(
        f"<th>{_e(h)}</th>" for h in ("#", "move", "x", "y", "θ (rad)", "collision", "contact", "energy", "τ")
    )
    rows = []
    for k, (x, y, theta) in enumerate(episode.poses):
        hit, retract = bool(episode.collision[k]), episode.move[k] == RETRACT
        contact = episode.contact[k]
        marks = (("collision", hit), ("retract", retract), ("uncounted", k >= episode.stop))
        tau = float(episode.tolerance[k])
        cells = (
            str(k + 1),
            "retract" if retract else "forward",
            f"{x:.4f}",
            f"{y:.4f}",
            f"{theta:.3f}",
            "yes" if hit else "",
            f"({contact[0]:.4f}, {contact[1]:.4f})" if hit and np.isfinite(contact).all() else "",
            cell(float(episode.energy[k])),
            f"{tau:.4f}" if math.isfinite(tau) else "–",
        )
        classes = " ".join(name for name, on in marks if on)
        rows.append(f'<tr class="{classes}">' + "".join(f"<td>{_e(c)}</td>" for c in cells) + "</tr>")
    return f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n{chr(10).join(rows)}\n</tbody>\n</table>"


def _nav(e: int, names: list[str]) -> str:
    """Back to the index, and to the neighbouring episodes in the index's order."""
    previous = f'<a href="{_href(names[e - 1] + ".html")}">← previous</a>' if e else "<span>← previous</span>"
    following = (
        f'<a href="{_href(names[e + 1] + ".html")}">next →</a>'
        if e + 1 < len(names)
        else "<span>next →</span>"
    )
    return f'<nav><a href="../index.html">index</a>{previous}{following}</nav>'


def _episode_page(ev: Evaluation, episode: EpisodeRecord, cores: CoreSet, names: list[str]) -> str:
    e, name = episode.index, names[episode.index]
    title = f"{label(episode.method)} · core {episode.core_index}"
    facts = {
        "split": SPLIT_LABELS.get(episode.split, episode.split),
        "category": cores.category(episode.core_index),
        "outcome": episode.outcome,
        "moves counted": f"{episode.stop} of {len(episode.move)}",
    }
    facts.update({k: f"{v:.4g}" if math.isfinite(v) else "–" for k, v in episode.metrics.items()})
    summary = "".join(f'<tr><th class="text">{_e(k)}</th><td>{_e(v)}</td></tr>' for k, v in facts.items())
    nav = _nav(e, names)
    body = (
        f"{nav}\n<h1>{_e(title)}</h1>\n"
        f'<p class="meta">episode {e + 1} of {len(ev)} in {_e(ev.dataset.ref)} ({_e(ev.env)} env)</p>\n'
        f"<table>{summary}</table>\n"
        f'<figure><img src="{_href(name + FIGURE)}" alt="{_e(f"iterations of {title}")}">'
        "<figcaption>One panel per iteration: true core (grey), the estimate in use (brown), forward "
        "path (blue; earlier iterations lighter), retraction (red), contacts (×).</figcaption></figure>\n"
        f"<details><summary>Per-move table ({len(episode.move)} moves; collisions shaded, moves the "
        f"metrics do not count in italics)</summary>\n{_moves_table(episode)}\n</details>\n{nav}"
    )
    return _page(title, body)


def _episodes_table(ev: Evaluation, cores: CoreSet, names: list[str]) -> str:
    text_columns = ("method", "core", "split", "category", "outcome")
    head = "".join(f'<th class="text">{h}</th>' for h in text_columns)
    head += "".join(f"<th>{h}</th>" for h in ("cut mass", "collisions", "moves"))
    rows = []
    for e, name in enumerate(names):
        metrics, core, split = ev.metrics(e), int(ev.core_index[e]), ev.split(e)
        rows.append(
            f'<tr><td class="text"><a href="{_href("episodes", name + ".html")}">{_e(label(ev.method(e)))}</a></td>'
            f'<td class="text">{core}</td><td class="text">{_e(SPLIT_LABELS.get(split, split))}</td>'
            f'<td class="text">{_e(cores.category(core))}</td>{_outcome_cell(ev.outcome(e))}'
            f"<td>{cell(metrics['cut_mass'])}</td>"
            f"<td>{int(metrics['collisions'])}</td><td>{int(metrics['moves'])}</td></tr>"
        )
    return f'<table class="episodes">\n<thead><tr>{head}</tr></thead>\n<tbody>\n{chr(10).join(rows)}\n</tbody>\n</table>'


def _copy_figures(extra: Sequence[Path], folder: Path) -> list[str]:
    """Copy extra figures in under file-safe, unique names; the names, in order."""
    names: list[str] = []
    for k, source in enumerate(extra):
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", source.name)
        if name in names or name == SUMMARY:
            name = f"{k}-{name}"
        shutil.copyfile(source, folder / name)
        names.append(name)
    return names


def _index_page(ev: Evaluation, cores: CoreSet, names: list[str], extra: list[str]) -> str:
    ds, attrs = ev.dataset, ev.dataset.attrs
    extras = "".join(
        f'<figure><img src="{_href("figures", n)}" alt="{_e(n)}"><figcaption>{_e(n)}</figcaption></figure>\n'
        for n in extra
    )
    body = (
        f"<h1>Evaluation {_e(ds.ref)}</h1>\n"
        f'<p class="meta">{_e(ev.env)} env · {len(ev)} episodes · {len(ev.methods)} methods · '
        f"cores {_e(cores.dataset.ref)} · created {_e(attrs.get('created', ''))} · roboninja "
        f"{_e(attrs.get('package_version', ''))} · content hash {_e(ds.content_hash[:12])}</p>\n"
        f"<h2>Table I</h2>\n{table_one_html(ev.table, ev.methods)}\n"
        f'<figure><img src="{_href("figures", SUMMARY)}" alt="completion and cut mass per method">'
        "<figcaption>Completion and cut mass per method and split.</figcaption></figure>\n"
        + (f"<h2>Further figures</h2>\n{extras}" if extra else "")
        + f"<h2>Episodes</h2>\n{_episodes_table(ev, cores, names)}\n"
        f"<details><summary>Settings</summary><pre>{_e(json.dumps(attrs.get('settings', {}), indent=2))}</pre>"
        "</details>"
    )
    return _page(f"Evaluation {ds.ref}", body)


PAGES_PER_JOB = 25  # episode figures one worker draws per job: progress stays live, and opening
# the datasets again (per job) costs far less than 25 figures


def _draw_figures(
    ev: Evaluation, cores: CoreSet, paths: list[Path], workers: int, pool: Pool | None = None
) -> Iterator[int]:
    """Draw episode e's figure into paths[e]; yield how many were drawn as they finish. `pool`:
    workers already started (several reports share one), else `workers` are started here."""
    if (workers <= 1 and pool is None) or len(paths) <= PAGES_PER_JOB:
        for e, path in enumerate(paths):
            plot_episode(ev, e, cores, path)
            yield 1
        return
    at = _located(ev.dataset), _located(cores.dataset)
    jobs = [
        (*at, [(e, str(paths[e])) for e in range(k, min(k + PAGES_PER_JOB, len(paths)))])
        for k in range(0, len(paths), PAGES_PER_JOB)
    ]
    if pool is not None:
        yield from pool.imap_unordered(_draw_job, jobs)
        return
    with spawn_pool(min(workers, len(jobs))) as own:
        yield from own.imap_unordered(_draw_job, jobs)


def _located(ds: Dataset) -> tuple[str, str]:
    return str(ds.path.parent.parent), ds.ref  # (store root, ref)


def _draw_job(job: tuple[tuple[str, str], tuple[str, str], list[tuple[int, str]]]) -> int:
    """A worker's share of the figures; it opens the datasets itself from their locations."""
    (ev_root, ev_ref), (cores_root, cores_ref), figures = job
    ev, cores = Evaluation(Store(ev_root).open(ev_ref)), CoreSet(Store(cores_root).open(cores_ref))
    for e, path in figures:
        plot_episode(ev, e, cores, Path(path))
    return len(figures)


def write_report(
    ds: Dataset,
    cores: CoreSet,
    out: Path,
    extra_figures: Sequence[Path] = (),
    on_step: Callable[[int, int], None] | None = None,
    workers: int = 1,
    pool: Pool | None = None,
) -> Path:
    """Write the report into `out` (created if needed; an earlier report's files are
    overwritten) and return its index.html. `on_step(done, total)` counts the figures drawn.
    `workers` > 1 draws the episode figures in that many processes (a geometric-env table
    at 50 + 50 cores has 500 of them), or `pool`'s workers draw them."""
    missing = [str(p) for p in extra_figures if not Path(p).is_file()]
    if missing:
        raise NinjaError(f"extra figure(s) not found: {', '.join(missing)}")
    ev = Evaluation(ds)
    figures, pages = out / "figures", out / "episodes"
    try:
        figures.mkdir(parents=True, exist_ok=True)
        pages.mkdir(exist_ok=True)
    except OSError as e:
        raise NinjaError(f"cannot create report folder {out}: {e.strerror}") from None
    total = len(ev) + 1
    plot_summary(ev, figures / SUMMARY)
    if on_step:
        on_step(1, total)
    names = _page_names(ev)
    done = 1
    for drawn in _draw_figures(ev, cores, [pages / f"{name}{FIGURE}" for name in names], workers, pool):
        done += drawn
        if on_step:
            on_step(done, total)
    for e, name in enumerate(names):
        (pages / f"{name}.html").write_text(_episode_page(ev, ev.episode(e), cores, names), encoding="utf-8")
    extra = _copy_figures([Path(p) for p in extra_figures], figures)
    index = out / "index.html"
    index.write_text(_index_page(ev, cores, names, extra), encoding="utf-8")
    return index

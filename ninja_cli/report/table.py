"""Table I (paper §V): the methods' metrics per split, as the terminal, Markdown, CSV and JSON read them."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

LABELS = {
    "roboninja": "RoboNinja",
    "non_adaptive": "Non-adaptive",
    "greedy": "Greedy",
    "nn": "NN",
    "rl": "RL",
}
SPLIT_LABELS = {"eval": "In-distribution", "ood": "Out-of-distribution", "custom": "Custom"}
COLUMNS = (
    ("completion", "Completion ↑"),
    ("cut_mass", "Cut Mass ↑"),
    ("collision_ratio", "Collision ↓"),
    ("energy_mean", "Avg Eng ↓"),
    ("energy_max", "Max Eng ↓"),
)
Table = dict[str, dict[str, dict[str, float]]]  # method → split → metric → value


def cell(value: float) -> str:
    """Three decimals like the paper; '–' where a metric does not exist (no energy)."""
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.3f}"


def interval(block: dict, key: str) -> tuple[float, float] | None:
    """The 95% bootstrap interval of a cell; None where the metric does not exist, or for an
    evaluation made before intervals were recorded."""
    bounds = (block.get("ci") or {}).get(key)
    return (float(bounds[0]), float(bounds[1])) if bounds else None


def cell_with_interval(block: dict, key: str, separator: str = " ") -> str:
    """'0.796 [0.731, 0.852]': the mean and its interval, as docs/benchmarks.md prints Table I."""
    bounds = interval(block, key)
    value = cell(block[key])
    return value if bounds is None else f"{value}{separator}[{bounds[0]:.2f}, {bounds[1]:.2f}]"


def label(method: str) -> str:
    return LABELS.get(method, method)


def header(splits: list[str]) -> list[str]:
    return ["Method", *(f"{SPLIT_LABELS.get(s, s)} {name}" for s in splits for _, name in COLUMNS)]


def rows(table: Table, splits: list[str]) -> list[list[str]]:
    return [
        [label(m), *(cell_with_interval(table[m][s], key) for s in splits for key, _ in COLUMNS)]
        for m in table
    ]


def to_markdown(table: Table, splits: list[str], title: str = "") -> str:
    head = header(splits)
    lines = [f"**{title}**", ""] if title else []
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows(table, splits)]
    episodes = {s: sorted({int(table[m][s]["episodes"]) for m in table}) for s in splits}
    lines += [
        "",
        "Episodes per method: "
        + ", ".join(f"{SPLIT_LABELS.get(s, s)} {'/'.join(map(str, e))}" for s, e in episodes.items())
        + ". In brackets: 95% bootstrap intervals over episodes.",
    ]
    return "\n".join(lines) + "\n"


def to_csv(table: Table, splits: list[str]) -> str:
    buffer = io.StringIO()
    w = csv.writer(buffer)
    bounds = [f"{k}_{end}" for k, _ in COLUMNS for end in ("lo", "hi")]
    w.writerow(["method", "split", *(k for k, _ in COLUMNS), "cut_physical", "episodes", *bounds])
    for m, by_split in table.items():
        for s in splits:
            v = by_split[s]
            limits = [interval(v, k) or (float("nan"), float("nan")) for k, _ in COLUMNS]
            w.writerow(
                [
                    m,
                    s,
                    *(v[k] for k, _ in COLUMNS),
                    v.get("cut_physical", float("nan")),
                    v["episodes"],
                    *(x for pair in limits for x in pair),
                ]
            )
    return buffer.getvalue()


def write_tables(table: Table, splits: list[str], folder: Path, stem: str, title: str = "") -> list[Path]:
    """`stem`.md, .csv and .json in `folder`; returns the paths."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / f"{stem}.{ext}" for ext in ("md", "csv", "json")]
    paths[0].write_text(to_markdown(table, splits, title))
    paths[1].write_text(to_csv(table, splits))
    paths[2].write_text(json.dumps(table, indent=2))
    return paths

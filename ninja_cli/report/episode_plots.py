"""Pictures of evaluation episodes: the paper's Fig. 6/7 (one panel per iteration of the
collide → retract → re-plan loop) and a bar-chart summary of Table I.

An *iteration* is the run of moves from the start, or from the end of a retraction, up to and
including the next collision, plus the retraction moves that follow it; the last one runs to
the end of the episode. During an iteration the knife plans with one core estimate: the last
one made before its first move.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import ListedColormap
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Polygon, Rectangle

from ninja_cli import kinematics
from ninja_cli.config import ImageConfig, SceneConfig
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.report.table import SPLIT_LABELS, label
from ninja_cli.store.store import Dataset

MEAT, MEAT_EDGE, TRUE_CORE, ESTIMATE = "#f7e0cc", "#b07850", "#9a9a9a", "#8b4513"
FORWARD_PATH, EARLIER_PATH, RETRACT_PATH, CONTACT = "#2b6cb0", "#9dbbe0", "#d62728", "black"
BLADE = "0.3"  # the blade where the iteration's forward path ends
COLUMN_PX = 1200  # the report pages' content width (html_report's CSS): a figure no wider is
# shown at its own pixels, so its text at the size drawn here, ≥ 10 px
PANEL_DPI, MAX_COLUMNS = 100, 5
PANEL_INCHES = COLUMN_PX / PANEL_DPI / MAX_COLUMNS  # 240 px: a full row fills the column
TITLE_PT, LEGEND_PT, SUPTITLE_PT = 8.0, 8.0, 9.5  # 11, 11 and 13 px at PANEL_DPI
SUMMARY_DPI = 100
FORWARD, RETRACT = 0, 1  # data/move's codes, as closed_loop's (importing it would pull in torch)


def table_value(table: Mapping[str, Any], method: str, split: str, metric: str) -> float:
    """One cell of attrs["table"] as a float: NaN where it is missing or null (JSON has no NaN)."""
    value = table.get(method, {}).get(split, {}).get(metric)
    return math.nan if value is None else float(value)


def _config(cls: type, params: Mapping[str, Any]) -> Any:
    """A frozen config rebuilt from JSON attrs, where tuples come back as lists."""
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in params.items()})


@dataclass(frozen=True)
class EpisodeRecord:
    """A stored episode (closed_loop.Episode's arrays) with what it was: method, core, split.

    Read whole: episodes are short (tens to a few hundred moves).
    """

    index: int
    method: str
    split: str
    outcome: str
    core_index: int
    start: np.ndarray  # (3,) the pose before the first move
    poses: np.ndarray  # (T, 3) the pose each move reached
    move: np.ndarray  # (T,) 0 forward, 1 retract
    collision: np.ndarray  # (T,) bool
    contact: np.ndarray  # (T, 2) NaN on moves without collision
    energy: np.ndarray  # (T,)
    tolerance: np.ndarray  # (T,)
    stop: int  # moves the metrics count
    metrics: dict[str, float]
    masks: np.ndarray  # (k, R, R) bool: the estimates made during this episode, in order
    mask_moves: np.ndarray  # (k,) the move after which each was made (-1: before the first)


@dataclass(frozen=True)
class Iteration:
    """Rows [start, stop) of an episode; `retract_from` is the first retraction row (== stop: none)."""

    start: int
    stop: int
    retract_from: int
    collided: bool


class Evaluation:
    """Read access to a committed `evaluation` dataset; per-move arrays are read per episode."""

    def __init__(self, ds: Dataset) -> None:
        g, attrs = ds.group, ds.attrs
        self.dataset = ds
        self.scene: SceneConfig = _config(SceneConfig, attrs["scene"])
        self.image: ImageConfig = _config(ImageConfig, attrs["image"])
        self.methods: list[str] = attrs["methods"]
        self.splits: list[str] = attrs["splits"]
        self.outcomes: list[str] = attrs["outcomes"]
        self.metric_names: list[str] = attrs["metric_names"]
        self.table: dict[str, dict[str, dict[str, float]]] = attrs["table"]
        self.env: str = attrs["env"]
        self.ends = g["meta/episode_ends"][:]
        self.core_index = g["meta/core_index"][:]
        self._method = g["meta/method"][:]
        self._split = g["meta/split"][:]
        self._outcome = g["meta/outcome"][:]
        self._stop = g["meta/stop"][:]
        self._metrics = g["meta/metrics"][:]
        self._estimate_episode = g["estimate/episode"][:]
        self._estimate_move = g["estimate/move"][:]
        self._group = g

    def __len__(self) -> int:
        return len(self.ends)

    def method(self, e: int) -> str:
        return self.methods[int(self._method[e])]

    def split(self, e: int) -> str:
        return self.splits[int(self._split[e])]

    def outcome(self, e: int) -> str:
        return self.outcomes[int(self._outcome[e])]

    def metrics(self, e: int) -> dict[str, float]:
        return dict(zip(self.metric_names, self._metrics[e].tolist(), strict=True))

    def episode(self, e: int) -> EpisodeRecord:
        if not 0 <= e < len(self):
            raise IndexError(f"{self.dataset.ref} has {len(self)} episodes, no index {e}")
        g = self._group
        rows = slice(int(self.ends[e - 1]) if e else 0, int(self.ends[e]))
        mine = np.flatnonzero(self._estimate_episode == e)
        order = mine[np.argsort(self._estimate_move[mine], kind="stable")]
        return EpisodeRecord(
            index=e,
            method=self.method(e),
            split=self.split(e),
            outcome=self.outcome(e),
            core_index=int(self.core_index[e]),
            start=kinematics.start_pose(self.scene),
            poses=g["data/pose"][rows],
            move=g["data/move"][rows],
            collision=g["data/collision"][rows],
            contact=g["data/contact"][rows],
            energy=g["data/energy"][rows],
            tolerance=g["data/tolerance"][rows],
            stop=int(self._stop[e]),
            metrics=self.metrics(e),
            masks=g["estimate/mask"].oindex[order] if len(order) else np.zeros((0, 1, 1), bool),
            mask_moves=self._estimate_move[order],
        )


def iterations(move: np.ndarray, collision: np.ndarray) -> list[Iteration]:
    """Split an episode's rows into iterations (see the module docstring)."""
    n = len(move)
    found, start = [], 0
    for k in range(n):
        next_forward = k + 1 == n or move[k + 1] == FORWARD
        ends_retraction = move[k] == RETRACT and next_forward
        unretracted_collision = move[k] == FORWARD and bool(collision[k]) and next_forward
        if ends_retraction or unretracted_collision or k + 1 == n:
            back = np.flatnonzero(move[start : k + 1] == RETRACT)
            retract_from = start + int(back[0]) if len(back) else k + 1
            found.append(Iteration(start, k + 1, retract_from, bool(np.any(collision[start : k + 1]))))
            start = k + 1
    return found


def _estimate_for(episode: EpisodeRecord, it: Iteration) -> np.ndarray | None:
    """The last estimate made before the iteration's first move (None: the method keeps none)."""
    made = np.flatnonzero(episode.mask_moves < it.start)
    return episode.masks[made[-1]] if len(made) else None


def _pose_before(episode: EpisodeRecord, row: int) -> np.ndarray:
    return episode.start if row == 0 else episode.poses[row - 1]


def _view(scene: SceneConfig) -> tuple[tuple[float, float], tuple[float, float]]:
    """A panel's x and y limits: the block, a margin left of it, up to the knife's spine at the start."""
    x_view = (scene.meat_lower[0] - 0.02, scene.meat_upper[0] + 0.01)
    return x_view, (0.0, scene.knife_start[1] + scene.blade_height)


def _draw_iteration(
    ax: plt.Axes, episode: EpisodeRecord, its: list[Iteration], i: int, ev: Evaluation, cores: CoreSet
) -> None:
    scene, image, it = ev.scene, ev.image, its[i]
    (x0, y0), (x1, y1) = scene.meat_lower, scene.meat_upper
    # add_artist, not add_patch: the limits are set below, and updating them from a core's
    # hundreds of vertices was a sixth of a page's drawing time
    ax.add_artist(Rectangle((x0, y0), x1 - x0, y1 - y0, fc=MEAT, ec=MEAT_EDGE, lw=1.0, zorder=0))
    ax.add_artist(Polygon(cores.contour(episode.core_index), closed=True, color=TRUE_CORE, lw=0, zorder=1))
    estimate = _estimate_for(episode, it)
    if estimate is not None and estimate.any():
        ax.imshow(
            np.ma.masked_where(~estimate, np.ones(estimate.shape)),
            extent=(*image.x_range, *image.y_range),  # row 0 at the top, as ImageConfig says
            origin="upper",
            cmap=ListedColormap([ESTIMATE]),
            alpha=0.45,
            interpolation="nearest",
            zorder=2,
        )
    for earlier in its[:i]:
        path = np.vstack(
            [_pose_before(episode, earlier.start), episode.poses[earlier.start : earlier.retract_from]]
        )
        ax.plot(path[:, 0], path[:, 1], color=EARLIER_PATH, lw=1.2, zorder=3)
    forward = np.vstack([_pose_before(episode, it.start), episode.poses[it.start : it.retract_from]])
    ax.plot(forward[:, 0], forward[:, 1], color=FORWARD_PATH, lw=1.6, zorder=4)
    tip, spine = np.asarray(kinematics.blade_points(forward[-1][None], 2, scene.blade_height))[0]
    ax.plot([tip[0], spine[0]], [tip[1], spine[1]], color=BLADE, lw=1.2, alpha=0.8, zorder=3)
    if it.retract_from < it.stop:
        back = np.vstack([_pose_before(episode, it.retract_from), episode.poses[it.retract_from : it.stop]])
        ax.plot(back[:, 0], back[:, 1], color=RETRACT_PATH, lw=1.6, zorder=5)
    contacts = episode.contact[: it.stop][episode.collision[: it.stop]]
    contacts = contacts[np.all(np.isfinite(contacts), axis=1)]
    ax.plot(contacts[:, 0], contacts[:, 1], "x", color=CONTACT, ms=6, mew=1.5, zorder=6)
    xlim, ylim = _view(scene)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ending = "collision" if it.collided else "end"
    ax.set_title(f"iteration {i + 1} ({it.stop - it.start} moves, {ending})", fontsize=TITLE_PT)


LEGEND = [
    Patch(color=TRUE_CORE, label="true core"),
    Patch(color=ESTIMATE, alpha=0.45, label="estimated core"),
    Line2D([], [], color=FORWARD_PATH, lw=1.6, label="forward path"),
    Line2D([], [], color=EARLIER_PATH, lw=1.2, label="earlier forward path"),
    Line2D([], [], color=RETRACT_PATH, lw=1.6, label="retraction"),
    Line2D([], [], color=CONTACT, marker="x", ls="", label="contact"),
]


def panel_grid(n: int) -> tuple[int, int]:
    """(rows, columns) for n panels: one row up to MAX_COLUMNS, then rows as evenly filled as can be."""
    rows = max(1, math.ceil(n / MAX_COLUMNS))
    return rows, max(1, math.ceil(n / rows))


def plot_episode(ev: Evaluation, e: int, cores: CoreSet, path: Path) -> Path:
    """Fig. 6/7 for episode `e`: one panel per iteration, at most MAX_COLUMNS to a row.

    The layout is fixed, in inches, not tight_layout (a seventh of a page's drawing time): each
    panel's frame has the scene's aspect, so set_aspect("equal") leaves it where it is put, and
    each row's titles get their own band above it, clear of the row before.
    """
    episode = ev.episode(e)
    its = iterations(episode.move, episode.collision) or [Iteration(0, 0, 0, False)]
    rows, cols = panel_grid(len(its))
    wide = max(cols, 2)  # one panel alone is narrower than the figure's title and legend
    ncol = len(LEGEND) if wide >= 3 else math.ceil(len(LEGEND) / 2)
    (left, right), (low, high) = _view(ev.scene)
    aspect = (high - low) / (right - left)
    gap = 0.12  # between neighbouring frames
    frame_w = PANEL_INCHES - gap
    frame_h = frame_w * aspect
    title_h = (1.3 * TITLE_PT + 10) / 72  # a line, matplotlib's title pad (6 pt) and 4 pt to spare
    suptitle_h = (2 * 1.3 * SUPTITLE_PT + 10) / 72
    legend_h = (math.ceil(len(LEGEND) / ncol) * 1.7 * LEGEND_PT + 10) / 72
    width, height = PANEL_INCHES * wide, suptitle_h + rows * (title_h + frame_h) + legend_h
    fig = plt.figure(figsize=(width, height))
    x0 = (width - PANEL_INCHES * cols + gap) / 2
    for k in range(len(its)):
        row, col = divmod(k, cols)
        bottom = height - suptitle_h - (row + 1) * (title_h + frame_h)
        ax = fig.add_axes(
            ((x0 + col * PANEL_INCHES) / width, bottom / height, frame_w / width, frame_h / height)
        )
        _draw_iteration(ax, episode, its, k, ev, cores)
    metrics = episode.metrics
    fig.suptitle(
        f"{label(episode.method)} · core {episode.core_index} ({episode.split}, {cores.category(episode.core_index)})"
        f" · {episode.outcome}\ncut mass {metrics.get('cut_mass', math.nan):.2f},"
        f" {int(np.sum(episode.collision))} collisions, {len(episode.move)} moves",
        fontsize=SUPTITLE_PT,
        y=1 - 4 / 72 / height,
    )
    fig.legend(
        handles=LEGEND,
        loc="lower center",
        ncol=ncol,
        fontsize=LEGEND_PT,
        frameon=False,
        handlelength=1.5,
        columnspacing=1.2,
        borderaxespad=0.2,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=PANEL_DPI)
    plt.close(fig)
    return path


def plot_summary(ev: Evaluation, path: Path) -> Path:
    """Completion and cut mass per method, one bar per split: Table I at a glance, no wider than
    the report's column, with the splits' legend below the panels, clear of the bars."""
    splits = [s for s in ev.splits if any(s in ev.table.get(m, {}) for m in ev.methods)]
    methods = [m for m in ev.methods if m in ev.table]
    width = min(COLUMN_PX / SUMMARY_DPI, max(6.5, 2.4 * len(methods)))
    fig, axes = plt.subplots(1, 2, figsize=(width, 3.6), squeeze=False, layout="constrained")
    bar_width = 0.8 / max(1, len(splits))
    x = np.arange(len(methods))
    for ax, metric, title in zip(
        axes[0], ("completion", "cut_mass"), ("completion", "cut mass"), strict=True
    ):
        for k, split in enumerate(splits):
            values = [table_value(ev.table, m, split, metric) for m in methods]
            bars = ax.bar(x + (k - (len(splits) - 1) / 2) * bar_width, values, bar_width, color=f"C{k}")
            bars.set_label(SPLIT_LABELS.get(split, split))
            ax.bar_label(bars, fmt="%.2f", fontsize=7.5, padding=1)
        ax.set_xticks(x, [label(m) for m in methods], rotation=20)
        ax.set_ylim(0, 1.1)
        ax.set_title(title, fontsize=10)
        ax.tick_params(labelsize=8)
        ax.grid(axis="y", alpha=0.3)
    fig.legend(
        handles=axes[0][0].containers, loc="outside lower center", ncol=len(splits), fontsize=8, frameon=False
    )
    fig.suptitle(f"{ev.dataset.ref} ({ev.env} env)", fontsize=11)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=SUMMARY_DPI)
    plt.close(fig)
    return path

"""Pictures of evaluation episodes: the paper's Fig. 6/7 (one panel per iteration of the
collide → retract → re-plan loop, as SVG written here) and a bar-chart summary of Table I
(matplotlib).

An *iteration* is the run of moves from the start, or from the end of a retraction, up to and
including the next collision, plus the retraction moves that follow it; the last one runs to
the end of the episode. During an iteration the knife plans with one core estimate: the last
one made before its first move.
"""

from __future__ import annotations

import functools
import html
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ninja_cli import kinematics
from ninja_cli.config import ImageConfig, SceneConfig
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.report.table import SPLIT_LABELS, label
from ninja_cli.store.store import Dataset

MEAT, MEAT_EDGE, TRUE_CORE, ESTIMATE = "#f7e0cc", "#b07850", "#9a9a9a", "#8b4513"
FORWARD_PATH, EARLIER_PATH, RETRACT_PATH, CONTACT = "#2b6cb0", "#9dbbe0", "#d62728", "black"
BLADE = "#4d4d4d"  # the blade where the iteration's forward path ends
COLUMN_PX = 1200  # the report pages' content width (html_report's CSS): a figure no wider is
# shown at its own pixels, so its text at the size drawn here, ≥ 10 px
MAX_COLUMNS = 5
PANEL_PX, GAP_PX = COLUMN_PX // MAX_COLUMNS, 12  # a full row fills the column; between frames
TITLE_PX, LEGEND_PX, SUPTITLE_PX = 11, 11, 13
FONT = "DejaVu Sans, Verdana, sans-serif"
TEXT_EM = 0.6  # an estimated character's width, in em (see _text_width)
TITLE_PAD_PX, TITLE_BAND_PX = 8, 28  # a panel title's baseline above its frame; the band above a row
SUPTITLE_TOP_PX, SUPTITLE_BAND_PX = 19, 48  # the first line's baseline; the band for both lines
LEGEND_ROW_PX, LEGEND_BOTTOM_PX = 19, 8  # between the legend's baselines; the last one above the bottom
CROSS_PX = 8.3  # a contact marker's size
# strokes as matplotlib drew them at 100 dpi (1 pt = 1.39 px)
MEAT_STYLE = f'fill="{MEAT}" stroke="{MEAT_EDGE}" stroke-width="1.4"'
ESTIMATE_STYLE = f'fill="{ESTIMATE}" fill-opacity="0.45"'
_PATH = 'fill="none" stroke-linejoin="round" stroke-width'
EARLIER_STYLE = f'{_PATH}="1.7" stroke="{EARLIER_PATH}"'
FORWARD_STYLE = f'{_PATH}="2.2" stroke="{FORWARD_PATH}"'
RETRACT_STYLE = f'{_PATH}="2.2" stroke="{RETRACT_PATH}"'
BLADE_STYLE = f'{_PATH}="1.7" stroke="{BLADE}" stroke-opacity="0.8"'
CONTACT_STYLE = f'fill="none" stroke-width="2.1" stroke="{CONTACT}"'
FRAME_STYLE = 'fill="none" stroke="black" stroke-width="1.1"'
SUMMARY_DPI = 100
MOVE_ARRAYS = ("pose", "move", "collision", "contact", "energy", "tolerance")  # data/, one row a move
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
    """Read access to a committed `evaluation` dataset; the estimated masks are read per episode."""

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

    @functools.cached_property
    def _moves(self) -> dict[str, np.ndarray]:
        """The per-move arrays, read whole on first use, read-only: 58 bytes a move (3 MB for a
        50 + 50 geometric table), where reading each episode's slices took longer than drawing
        its figure."""
        arrays = {name: self._group[f"data/{name}"][:] for name in MOVE_ARRAYS}
        for array in arrays.values():
            array.setflags(write=False)
        return arrays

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
        g, moves = self._group, self._moves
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
            poses=moves["pose"][rows],
            move=moves["move"][rows],
            collision=moves["collision"][rows],
            contact=moves["contact"][rows],
            energy=moves["energy"][rows],
            tolerance=moves["tolerance"][rows],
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


def _text_width(text: str, px: float) -> float:
    """A text's width estimated from its length: DejaVu Sans (the font asked for) averages ~0.5 em
    a character in these labels; TEXT_EM allows for a wider fallback font."""
    return len(text) * px * TEXT_EM


def _points(xy: np.ndarray) -> str:
    return " ".join(f"{x:.1f},{y:.1f}" for x, y in xy.tolist())


class _Frame:
    """Scene metres to a panel frame's pixels (origin top left, y down), with equal aspect, so
    the scene's view fills the frame exactly."""

    def __init__(self, scene: SceneConfig) -> None:
        (self.left, right), (low, self.high) = _view(scene)
        self.width = PANEL_PX - GAP_PX
        self.scale = self.width / (right - self.left)
        self.height = (self.high - low) * self.scale

    def px(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, float)
        return np.column_stack([(xy[:, 0] - self.left) * self.scale, (self.high - xy[:, 1]) * self.scale])

    def polyline(self, xy: np.ndarray, style: str) -> str:
        return f'<polyline points="{_points(self.px(xy))}" {style}/>'

    def mask(self, mask: np.ndarray, image: ImageConfig) -> str:
        """A boolean image (row 0 at the top) as one path of rectangles: each row's runs of True,
        merged down the rows while a run keeps its columns."""
        edges = np.diff(np.pad(mask, ((0, 0), (1, 1))).astype(np.int8), axis=1)
        rows, starts = np.nonzero(edges == 1)
        ends = np.nonzero(edges == -1)[1]
        order = np.lexsort((rows, ends, starts))
        rows, starts, ends = rows[order], starts[order], ends[order]
        new = np.ones(len(rows), bool)
        new[1:] = (starts[1:] != starts[:-1]) | (ends[1:] != ends[:-1]) | (rows[1:] != rows[:-1] + 1)
        first = np.flatnonzero(new)
        last = np.r_[first[1:], len(rows)] - 1
        # every rectangle's corners from one list of pixel edges, so neighbours share theirs
        # exactly and no seam shows between them
        n_rows, n_cols = mask.shape
        x = ((np.linspace(*image.x_range, n_cols + 1) - self.left) * self.scale).tolist()
        y = ((self.high - np.linspace(image.y_range[1], image.y_range[0], n_rows + 1)) * self.scale).tolist()
        runs = np.column_stack([starts[first], ends[first], rows[first], rows[last] + 1]).tolist()
        d = "".join(
            f"M{x[c0]:.1f},{y[r0]:.1f}H{x[c1]:.1f}V{y[r1]:.1f}H{x[c0]:.1f}z" for c0, c1, r0, r1 in runs
        )
        return f'<path d="{d}" {ESTIMATE_STYLE}/>'


def _panel(frame: _Frame, episode: EpisodeRecord, its: list[Iteration], i: int, ev: Evaluation) -> str:
    """What iteration i's frame shows, in the frame's pixels."""
    scene, it = ev.scene, its[i]
    (x0, y0), (x1, y1) = frame.px(np.array([scene.meat_lower, scene.meat_upper]))
    parts = [
        f'<rect x="{x0:.1f}" y="{y1:.1f}" width="{x1 - x0:.1f}" height="{y0 - y1:.1f}" {MEAT_STYLE}/>',
        '<use xlink:href="#core"/>',
    ]
    estimate = _estimate_for(episode, it)
    if estimate is not None and estimate.any():
        parts.append(frame.mask(estimate, ev.image))
    for earlier in its[:i]:
        path = np.vstack(
            [_pose_before(episode, earlier.start), episode.poses[earlier.start : earlier.retract_from]]
        )
        parts.append(frame.polyline(path, EARLIER_STYLE))
    forward = np.vstack([_pose_before(episode, it.start), episode.poses[it.start : it.retract_from]])
    parts.append(
        frame.polyline(np.asarray(kinematics.blade_points(forward[-1], 2, scene.blade_height)), BLADE_STYLE)
    )
    parts.append(frame.polyline(forward, FORWARD_STYLE))
    if it.retract_from < it.stop:
        back = np.vstack([_pose_before(episode, it.retract_from), episode.poses[it.retract_from : it.stop]])
        parts.append(frame.polyline(back, RETRACT_STYLE))
    contacts = episode.contact[: it.stop][episode.collision[: it.stop]]
    contacts = contacts[np.all(np.isfinite(contacts), axis=1)]
    if len(contacts):
        crosses = "".join(_cross(x, y) for x, y in frame.px(contacts).tolist())
        parts.append(f'<path d="{crosses}" {CONTACT_STYLE}/>')
    return "".join(parts)


def _cross(x: float, y: float) -> str:
    r, s = CROSS_PX / 2, CROSS_PX
    return f"M{x - r:.1f},{y - r:.1f}l{s:.1f},{s:.1f}m0,{-s:.1f}l{-s:.1f},{s:.1f}"


def _text(x: float, y: float, px: int, text: str, kind: str, anchor: str = "middle") -> str:
    """A text at baseline y, its size in px on the element itself, its content escaped."""
    return (
        f'<text class="{kind}" x="{x:.1f}" y="{y:.1f}" font-size="{px}px" text-anchor="{anchor}">'
        f"{html.escape(text)}</text>"
    )


Key = Callable[[float, float, float], str]  # a legend entry's handle at (left, middle, length)


def _patch(style: str) -> Key:
    side = 0.7 * LEGEND_PX
    return lambda x, y, w: (
        f'<rect x="{x:.1f}" y="{y - side / 2:.1f}" width="{w:.1f}" height="{side:.1f}" {style}/>'
    )


def _line(style: str) -> Key:
    return lambda x, y, w: f'<path d="M{x:.1f},{y:.1f}h{w:.1f}" {style}/>'


def _marker(x: float, y: float, w: float) -> str:
    return f'<path d="{_cross(x + w / 2, y)}" {CONTACT_STYLE}/>'


LEGEND: tuple[tuple[str, Key], ...] = (
    ("true core", _patch(f'fill="{TRUE_CORE}"')),
    ("estimated core", _patch(ESTIMATE_STYLE)),
    ("forward path", _line(FORWARD_STYLE)),
    ("earlier forward path", _line(EARLIER_STYLE)),
    ("retraction", _line(RETRACT_STYLE)),
    ("contact", _marker),
)


def _legend(width: int, height: int, ncol: int) -> str:
    """The keys in `ncol` columns filled top to bottom, as matplotlib's legend, centred at the
    bottom; a column as wide as its widest entry."""
    rows = math.ceil(len(LEGEND) / ncol)
    handle, pad, spacing = 1.5 * LEGEND_PX, 0.8 * LEGEND_PX, 1.2 * LEGEND_PX
    columns = [LEGEND[c * rows : (c + 1) * rows] for c in range(ncol)]
    widths = [max(handle + pad + _text_width(name, LEGEND_PX) for name, _ in column) for column in columns]
    x = (width - sum(widths) - spacing * (ncol - 1)) / 2
    parts = []
    for column, column_width in zip(columns, widths, strict=True):
        for r, (name, key) in enumerate(column):
            baseline = height - LEGEND_BOTTOM_PX - (rows - 1 - r) * LEGEND_ROW_PX
            parts.append(key(x, baseline - 0.35 * LEGEND_PX, handle))
            parts.append(_text(x + handle + pad, baseline, LEGEND_PX, name, "legend", anchor="start"))
        x += column_width + spacing
    return "".join(parts)


def panel_grid(n: int) -> tuple[int, int]:
    """(rows, columns) for n panels: one row up to MAX_COLUMNS, then rows as evenly filled as can be."""
    rows = max(1, math.ceil(n / MAX_COLUMNS))
    return rows, max(1, math.ceil(n / rows))


def plot_episode(ev: Evaluation, e: int, cores: CoreSet, path: Path) -> Path:
    """Fig. 6/7 for episode `e`, written to `path` as SVG: one panel per iteration, at most
    MAX_COLUMNS to a row.

    Hand-written SVG, not matplotlib, which took ~0.3 s a figure (a report draws hundreds). The
    layout is fixed, in pixels: each frame has the scene's aspect, each row's titles their own
    band above it, clear of the row before, and a full row fills the report's COLUMN_PX, where
    the page shows the figure at its own pixels.
    """
    episode = ev.episode(e)
    its = iterations(episode.move, episode.collision) or [Iteration(0, 0, 0, False)]
    rows, cols = panel_grid(len(its))
    wide = max(cols, 2)  # one panel alone is narrower than the figure's title and legend
    ncol = len(LEGEND) if wide >= 3 else math.ceil(len(LEGEND) / 2)
    frame = _Frame(ev.scene)
    band = TITLE_BAND_PX + frame.height
    legend_h = math.ceil(len(LEGEND) / ncol) * LEGEND_ROW_PX + LEGEND_BOTTOM_PX + 8  # 8: clear of the frames
    width, height = PANEL_PX * wide, math.ceil(SUPTITLE_BAND_PX + rows * band + legend_h)
    metrics, core = episode.metrics, episode.core_index
    lines = (
        f"{label(episode.method)} · core {core} ({episode.split}, {cores.category(core)}) · {episode.outcome}",
        f"cut mass {metrics.get('cut_mass', math.nan):.2f}, {int(np.sum(episode.collision))} collisions,"
        f" {len(episode.move)} moves",
    )
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" xmlns:xlink="http://www.w3.org/1999/xlink"'
        f' width="{width}" height="{height}" viewBox="0 0 {width} {height}" font-family="{FONT}">',
        f'<defs><clipPath id="frame"><rect width="{frame.width:.1f}" height="{frame.height:.1f}"/></clipPath>'
        f'<polygon id="core" points="{_points(frame.px(cores.contour(core)))}" fill="{TRUE_CORE}"/></defs>',
        f'<rect width="{width}" height="{height}" fill="white"/>',
        *(
            _text(width / 2, SUPTITLE_TOP_PX + k * 1.3 * SUPTITLE_PX, SUPTITLE_PX, line, "suptitle")
            for k, line in enumerate(lines)
        ),
    ]
    x0 = (width - PANEL_PX * cols + GAP_PX) / 2
    for k, it in enumerate(its):
        row, col = divmod(k, cols)
        title = f"iteration {k + 1} ({it.stop - it.start} moves, {'collision' if it.collided else 'end'})"
        parts.append(
            f'<g class="panel" transform="translate({x0 + col * PANEL_PX:.1f},'
            f'{SUPTITLE_BAND_PX + row * band + TITLE_BAND_PX:.1f})">'
            + _text(frame.width / 2, -TITLE_PAD_PX, TITLE_PX, title, "title")
            + f'<g clip-path="url(#frame)">{_panel(frame, episode, its, k, ev)}</g>'
            f'<rect class="frame" width="{frame.width:.1f}" height="{frame.height:.1f}" {FRAME_STYLE}/></g>'
        )
    parts += [_legend(width, height, ncol), "</svg>\n"]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(parts), encoding="utf-8")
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

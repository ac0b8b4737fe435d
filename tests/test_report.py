"""The evaluation report: episode figures, Table I, and the static HTML opened in a real browser.

The browser tests drive Debian's `chromium` through Playwright (Playwright's own browser
download is not reachable here). Without chromium they are skipped, unless
ROBONINJA_REQUIRE_BROWSER is set (as .ci/run does), where a missing browser fails.

Legibility is measured on each figure as drawn: matplotlib's own (every text it draws, its
font size at the figure's dpi) and the episode figures' SVG (every <text>, its size in px, its
box estimated from its length and checked against chromium's layout in the browser tests). Each
text is taken at the pixel size the report shows it (scaled by the width the page displays the
image at over its width in pixels), and its box against the others and the other panels' frames.
"""

from __future__ import annotations

import os
import re
import shutil
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from itertools import combinations, count
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
import shapely
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.text import Text
from matplotlib.transforms import Bbox

from ninja_cli import kinematics, presets
from ninja_cli.config import Preset, SceneConfig
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.evaluation.closed_loop import OUTCOMES
from ninja_cli.evaluation.episode_metrics import METRIC_NAMES
from ninja_cli.geometry.raster import rasterize
from ninja_cli.report import html_report
from ninja_cli.report.ablation_plot import plot_ablation
from ninja_cli.report.episode_plots import (
    COLUMN_PX,
    CONTACT,
    EARLIER_PATH,
    ESTIMATE,
    FORWARD_PATH,
    PANEL_PX,
    RETRACT_PATH,
    Evaluation,
    iterations,
    panel_grid,
    plot_episode,
    plot_summary,
)
from ninja_cli.report.html_report import table_one_html, write_report
from ninja_cli.report.plots import parent_cores
from ninja_cli.store import Dataset, Store, writer
from stages import gen_cores

METHODS = ["roboninja", "non_adaptive"]
RETRACT_MOVES = 3
MIN_TEXT_PX = 10  # issue #19: every figure's text at 100% zoom in a 1400 px window
WINDOW = {"width": 1400, "height": 900}
HITS = {"non_adaptive": 3, "greedy": 1, "nn": 7, "rl": 12}  # collisions, and so iterations, per episode
SVG = "{http://www.w3.org/2000/svg}"
EM_PER_CHARACTER = 0.6  # an SVG text's estimated width per character, in em: DejaVu Sans averages
# ~0.5 on these labels; the browser test checks chromium's layout stays inside the estimate
ASCENT, DESCENT = 0.95, 0.25  # em above and below the baseline (DejaVu Sans: 0.93, 0.24)


@dataclass
class Script:
    """One scripted episode, built move by move."""

    pose: np.ndarray
    poses: list[np.ndarray]
    moves: list[int]
    collisions: list[bool]
    contacts: list[np.ndarray]

    def forward(self, n: int, dx: float, dy: float, theta: float) -> None:
        for _ in range(n):
            self.pose = self.pose + np.array([dx, dy, 0.0])
            self.pose[2] = theta
            self._add(0, False)

    def collide(self, contour: np.ndarray, retract: bool = True) -> None:
        """A forward move that meets the core at the contour point nearest the tip, then retract."""
        self.forward(1, 0.0, -0.004, self.pose[2])
        self.collisions[-1] = True
        self.contacts[-1] = contour[np.argmin(np.linalg.norm(contour - self.pose[:2], axis=1))]
        for back in self.poses[-RETRACT_MOVES - 1 : -1][::-1] if retract else ():
            self.pose = back.copy()
            self._add(1, False)

    def _add(self, move: int, collision: bool) -> None:
        self.poses.append(self.pose.copy())
        self.moves.append(move)
        self.collisions.append(collision)
        self.contacts.append(np.full(2, np.nan))


def scripted_episode(
    scene: SceneConfig, contour: np.ndarray, adaptive: bool, hits: int = 3
) -> tuple[Script, str]:
    """Adaptive: two collisions, then down to the board beside the core. Non-adaptive: the
    same straight cut hits the core `hits` times and gives up on the last, unretracted."""
    script = Script(kinematics.start_pose(scene), [], [], [], [])
    top = float(contour[:, 1].max())
    reach = max(1, int((scene.knife_start[1] - top) / scene.step_length) - 1)
    if adaptive:
        script.forward(reach, 0.0, -scene.step_length, 0.0)
        script.collide(contour)
        script.forward(4, -0.002, -0.003, 0.1)
        script.collide(contour)
        script.forward(8, -0.003, -0.002, 0.5)
        while script.pose[1] > scene.meat_lower[1]:
            script.forward(1, 0.0, -scene.step_length, 0.0)
        return script, "complete"
    script.forward(reach, 0.0, -scene.step_length, 0.0)
    for k in range(hits):
        script.collide(contour, retract=k < hits - 1)
        if k < hits - 1:
            script.forward(RETRACT_MOVES - 1, 0.0, -scene.step_length, 0.0)
    return script, "collisions"


def estimates(contour: np.ndarray, cores: CoreSet, n_collisions: int) -> np.ndarray:
    """A wide guess before the first move, shrinking towards the true core after each collision."""
    core = shapely.Polygon(contour)
    masks = []
    for k in range(n_collisions + 1):
        guess = core.buffer(0.03 / (k + 1))
        masks.append(rasterize(np.asarray(guess.exterior.coords), cores.image)[0].astype(bool))
    return np.stack(masks)


def table_of(
    metrics: np.ndarray,
    method_codes: np.ndarray,
    split_codes: np.ndarray,
    splits: list[str],
    methods: list[str],
) -> dict:
    """attrs["table"] as the evaluate stage writes it, null where a mean is NaN (JSON has no NaN)."""
    table: dict[str, dict[str, dict]] = {}
    for m, method in enumerate(methods):
        table[method] = {}
        for s, split in enumerate(splits):
            chosen = (method_codes == m) & (split_codes == s)
            means = {
                name: float(np.mean(metrics[chosen, METRIC_NAMES.index(name)])) for name in METRIC_NAMES[:5]
            }
            cells = {k: v if np.isfinite(v) else None for k, v in means.items()}
            table[method][split] = cells | {"episodes": int(chosen.sum())}
    return table


def write_evaluation(store: Store, cores: CoreSet, methods: list[str] = METHODS) -> Dataset:
    """`methods` × (2 eval + 2 OOD cores), written through the store like the evaluate stage: the
    first adapts, the others hit the core HITS[method] times."""
    scene = cores.scene
    picks = [("eval", i) for i in cores.indices("eval")[:2]] + [("ood", i) for i in cores.indices("ood")[:2]]
    splits = ["eval", "ood"]
    rows: dict[str, list] = {k: [] for k in ("pose", "action", "move", "collision", "contact")}
    meta: dict[str, list] = {k: [] for k in ("ends", "core", "split", "method", "outcome", "stop", "metrics")}
    est_masks, est_episode, est_move = [], [], []
    for m, method in enumerate(methods):
        for split, core in picks:
            e = len(meta["ends"])
            contour = cores.contour(core)
            script, outcome = scripted_episode(scene, contour, adaptive=m == 0, hits=HITS.get(method, 3))
            n = len(script.moves)
            collided = np.flatnonzero(script.collisions)
            rows["pose"] += script.poses
            path = np.vstack([kinematics.start_pose(scene), script.poses])
            rows["action"] += kinematics.actions_from_poses(path).tolist()
            rows["move"] += script.moves
            rows["collision"] += script.collisions
            rows["contact"] += script.contacts
            stop = n if outcome == "complete" else int(collided[-1])
            cut = 0.85 if outcome == "complete" else 0.3
            metrics = [float(outcome == "complete"), cut, len(collided) / stop, np.nan, np.nan, np.nan]
            meta["ends"].append(len(rows["move"]))
            meta["core"].append(core)
            meta["split"].append(splits.index(split))
            meta["method"].append(m)
            meta["outcome"].append(OUTCOMES.index(outcome))
            meta["stop"].append(stop)
            meta["metrics"].append([*metrics, len(collided), n])
            est_masks.append(estimates(contour, cores, len(collided)))
            est_episode += [e] * (len(collided) + 1)
            est_move += [-1, *collided.tolist()]
    metrics = np.array(meta["metrics"])
    table = table_of(metrics, np.array(meta["method"]), np.array(meta["split"]), splits, methods)
    n_moves = len(rows["move"])
    with writer(store, "evaluation", stage="test", params={}, parents=[cores.dataset]) as w:
        w.array("data/pose", np.array(rows["pose"]))
        w.array("data/action", np.array(rows["action"]))
        w.array("data/move", np.array(rows["move"], np.int8))
        w.array("data/collision", np.array(rows["collision"], bool))
        w.array("data/contact", np.array(rows["contact"]))
        w.array("data/energy", np.full(n_moves, np.nan))
        w.array("data/tolerance", np.where(np.array(rows["move"]) == 0, 0.005, np.nan))
        w.array("meta/episode_ends", np.array(meta["ends"], np.int64))
        w.array("meta/core_index", np.array(meta["core"], np.int64))
        w.array("meta/split", np.array(meta["split"], np.int8))
        w.array("meta/method", np.array(meta["method"], np.int8))
        w.array("meta/outcome", np.array(meta["outcome"], np.int8))
        w.array("meta/stop", np.array(meta["stop"], np.int64))
        w.array("meta/metrics", metrics)
        w.array("estimate/mask", np.concatenate(est_masks))
        w.array("estimate/episode", np.array(est_episode, np.int64))
        w.array("estimate/move", np.array(est_move, np.int64))
        w.attrs.update(
            methods=methods,
            outcomes=OUTCOMES,
            splits=splits,
            metric_names=METRIC_NAMES,
            env="geometric",
            table=table,
            image=asdict(cores.image),
            scene=asdict(scene),
            settings={"retract_moves": RETRACT_MOVES},
        )
    assert w.dataset is not None
    return w.dataset


class Label(NamedTuple):
    """A text as drawn: its size in px at the figure's own pixels, its box, the panel it belongs to."""

    text: str
    px: float
    box: Bbox
    owner: object  # an Axes or a panel's number; None: the figure's own


@dataclass(frozen=True)
class Drawn:
    """A saved figure at its own pixels: the texts drawn, and the frames of its panels."""

    width: int  # px, as saved
    height: int
    texts: list[Label]
    frames: list[tuple[object, Bbox]]  # a panel (its owner key) and its frame

    @property
    def smallest_text_px(self) -> float:
        return min(label.px for label in self.texts)


@contextmanager
def saved_figures() -> Iterator[dict[str, Drawn]]:
    """Every figure matplotlib saves inside the block, by file name, as `Drawn`."""
    found: dict[str, Drawn] = {}
    save = Figure.savefig

    def savefig(fig: Figure, path: Path, *args: object, dpi: float, **kwargs: object) -> None:
        save(fig, path, *args, dpi=dpi, **kwargs)
        found[Path(path).name] = drawn(fig, dpi)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Figure, "savefig", savefig)
        yield found


def drawn(fig: Figure, dpi: float) -> Drawn:
    """Draw `fig` (closed or not) at `dpi` and note each text as it draws (an empty or hidden
    one draws nothing, and a tick outside the view is never drawn)."""
    texts: list[Text] = []
    draw_text = Text.draw

    def draw(text: Text, renderer) -> None:
        if text.get_visible() and text.get_text().strip():
            texts.append(text)
        draw_text(text, renderer)

    FigureCanvasAgg(fig)  # pyplot's close left it a canvas that cannot draw
    fig.set_dpi(dpi)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Text, "draw", draw)
        fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    width, height = fig.canvas.get_width_height()
    owner = {id(t): ax for ax in fig.axes for t in ax.findobj(Text)}  # a tick label's .axes is None
    labels = [
        Label(t.get_text(), t.get_fontsize() * dpi / 72, t.get_window_extent(renderer), owner.get(id(t)))
        for t in texts
    ]
    frames: list[tuple[object, Bbox]] = [(ax, ax.get_window_extent(renderer)) for ax in fig.axes if ax.axison]
    return Drawn(width, height, labels, frames)


def _translate(element: ET.Element, at: tuple[float, float]) -> tuple[float, float]:
    """`at` moved by the element's transform: a translation, the only one the reader follows."""
    transform = element.get("transform")
    if transform is None:
        return at
    found = re.fullmatch(r"translate\(\s*([-\d.]+)[\s,]+([-\d.]+)\s*\)", transform)
    assert found, f"cannot read transform {transform!r}"
    return at[0] + float(found[1]), at[1] + float(found[2])


def _svg_label(text: ET.Element, x: float, y: float, owner: int | None) -> Label:
    """A <text> placed at (x, y) by its parents: its size, and its box from its length."""
    assert not len(text), "a <text> with children (tspans) is not measured"
    size = re.fullmatch(r"(\d+(?:\.\d+)?)px", text.get("font-size", ""))
    assert size, f"{text.text!r} has no font-size in px"
    px, content = float(size[1]), text.text or ""
    wide = len(content) * px * EM_PER_CHARACTER
    anchor = {"start": 0.0, "middle": 0.5, "end": 1.0}[text.get("text-anchor", "start")]
    left, baseline = x + float(text.get("x", 0)) - anchor * wide, y + float(text.get("y", 0))
    return Label(
        content,
        px,
        Bbox.from_extents(left, baseline - ASCENT * px, left + wide, baseline + DESCENT * px),
        owner,
    )


def read_svg(path: Path) -> Drawn:
    """An SVG figure as `Drawn`: each <text>'s box estimated from its font size (px, on the
    element), anchor and length; each panel (a <g class="panel">) owns the texts and the
    frame (a <rect class="frame">) inside it."""
    root = ET.parse(path).getroot()
    assert root.tag == f"{SVG}svg", root.tag
    width, height = int(root.get("width", "")), int(root.get("height", ""))
    assert root.get("viewBox") == f"0 0 {width} {height}", "user units must be the image's pixels"
    texts: list[Label] = []
    frames: list[tuple[object, Bbox]] = []
    panels = count()

    def walk(element: ET.Element, at: tuple[float, float], owner: int | None) -> None:
        x, y = at = _translate(element, at)
        if element.tag == f"{SVG}g" and element.get("class") == "panel":
            owner = next(panels)
        if element.tag == f"{SVG}text":
            texts.append(_svg_label(element, x, y, owner))
        if element.tag == f"{SVG}rect" and element.get("class") == "frame":
            x0, y0 = x + float(element.get("x", 0)), y + float(element.get("y", 0))
            size = float(element.get("width", "")), float(element.get("height", ""))
            frames.append((owner, Bbox.from_bounds(x0, y0, *size)))
        for child in element:
            if child.tag != f"{SVG}defs":
                walk(child, at, owner)

    walk(root, (0.0, 0.0), None)
    return Drawn(width, height, texts, frames)


def legibility_problems(figure: Drawn, shown_px: float) -> list[str]:
    """What keeps `figure`, shown `shown_px` wide, from being read: text under MIN_TEXT_PX, text
    cut off at the figure's edge, text over another panel's frame, texts over each other."""
    scale = shown_px / figure.width
    problems = []
    boxes = [(label, label.box.padded(-1)) for label in figure.texts]  # touching is not overlapping
    for label, box in boxes:
        name, px = repr(label.text), label.px * scale
        if px < MIN_TEXT_PX:
            problems.append(f"{name} is {px:.1f} px")
        if box.x0 < 0 or box.y0 < 0 or box.x1 > figure.width or box.y1 > figure.height:
            problems.append(f"{name} runs off the figure")
        problems += [
            f"{name} lies on another panel"
            for owner, frame in figure.frames
            if owner != label.owner and box.overlaps(frame)
        ]
    for (a, box_a), (b, box_b) in combinations(boxes, 2):
        if box_a.overlaps(box_b):
            problems.append(f"{a.text!r} overlaps {b.text!r}")
    return problems


@dataclass(frozen=True)
class Report:
    dataset: Dataset
    cores: CoreSet
    index: Path
    steps: list[tuple[int, int]]
    figures: dict[str, Drawn]  # by file name: the summary, the ablation figure and the episodes' SVG


def draw_ablation(path: Path) -> Path:
    """A τ+ sweep's figure, its results shaped as stages.ablate returns them."""
    values = [0.0, 0.005, 0.01, 0.015, 0.02]
    results = [
        {
            split: {"cut_mass": 0.9 - 0.1 * k - d, "collision_ratio": 0.1 + 0.02 * k + d}
            for split, d in (("eval", 0), ("ood", 0.05))
        }
        for k in range(len(values))
    ]
    return plot_ablation("tolerance-increment", values, results, ["eval", "ood"], path, default=0.005)


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Report:
    """One synthetic evaluation dataset over a tiny cores version, and its report with an
    ablation figure."""
    root = tmp_path_factory.mktemp("report")
    store = Store(root / "data")
    gen_cores.run(store, presets.cores(Preset.tiny), SceneConfig())
    cores = CoreSet(store.open("cores@latest"))
    ds = write_evaluation(store, cores)
    found = parent_cores(ds)
    assert found is not None
    extra = root / "ablation tolerance.png"
    steps: list[tuple[int, int]] = []
    with saved_figures() as figures:
        draw_ablation(extra)
        figures["ablation_tolerance.png"] = figures.pop(extra.name)  # the name the report copies it to
        index = write_report(ds, found, root / "report", [extra], on_step=lambda d, t: steps.append((d, t)))
    figures.update({path.name: read_svg(path) for path in (index.parent / "episodes").glob("*.svg")})
    return Report(ds, found, index, steps, figures)


@pytest.fixture(scope="module")
def five_methods(report: Report) -> Evaluation:
    """Table I's five methods, episodes of 1 to 12 iterations: the widest figures a report draws."""
    store = Store(report.dataset.path.parent.parent)
    return Evaluation(write_evaluation(store, report.cores, ["roboninja", *HITS]))


def test_iterations_end_after_each_retraction_and_the_last_runs_to_the_end() -> None:
    """Forward moves up to a collision plus the retraction after it make one iteration."""
    move = np.array([0, 0, 1, 1, 0, 0, 1, 0, 0, 0])
    collision = np.array([0, 1, 0, 0, 0, 1, 0, 0, 0, 0], bool)
    found = [(it.start, it.stop, it.retract_from, it.collided) for it in iterations(move, collision)]
    assert found == [(0, 4, 2, True), (4, 7, 6, True), (7, 10, 10, False)]


def test_a_collision_without_retraction_still_ends_its_iteration() -> None:
    """A method that gives up after a collision (outcome 'collisions') ends on that move."""
    found = [(it.start, it.stop) for it in iterations(np.zeros(5, np.int8), np.array([0, 1, 0, 0, 1], bool))]
    assert found == [(0, 2), (2, 5)]


def test_many_iterations_wrap_into_evenly_filled_rows() -> None:
    """Up to five panels in one row (the report's column); more wrap, seven as 4 + 3 rather
    than 5 + 2."""
    assert [panel_grid(n) for n in (1, 5, 6, 7, 12, 13)] == [(1, 1), (1, 5), (2, 3), (2, 4), (3, 4), (3, 5)]


def test_table_one_puts_splits_side_by_side_escapes_names_and_marks_the_best() -> None:
    """Rows are methods, in-distribution before OOD, text escaped, best value per column bold."""
    cell = {"completion": 0.5, "cut_mass": 0.4, "collision_ratio": 0.1, "energy_mean": 1.0, "energy_max": 2.0}
    table = {
        "<b>x</b>&": {"ood": dict(cell, episodes=3), "eval": dict(cell, completion=1.0, episodes=3)},
        "greedy": {"eval": dict(cell, episodes=3), "ood": dict(cell, collision_ratio=0.05, episodes=3)},
    }
    text = table_one_html(table, ["greedy", "<b>x</b>&"])
    assert "&lt;b&gt;x&lt;/b&gt;&amp;" in text and "<b>" not in text
    assert text.index("In-distribution (n = 3)") < text.index("Out-of-distribution (n = 3)")
    assert text.index("Greedy") < text.index("&lt;b&gt;")
    assert '<td class="best">1.000</td>' in text and '<td class="best">0.050</td>' in text


def test_episode_figure_has_one_panel_per_iteration(report: Report, tmp_path: Path) -> None:
    """The adaptive episode collides twice and retracts after each: three panels of 240 px side
    by side, each on the true core and its estimate, with the earlier iterations' forward paths,
    its own forward path, a retraction where one follows, and the contacts so far."""
    ev = Evaluation(report.dataset)
    episode = ev.episode(0)
    assert len(iterations(episode.move, episode.collision)) == 3
    path = plot_episode(ev, 0, report.cores, tmp_path / "e.svg")
    figure = read_svg(path)
    assert figure.width == 3 * PANEL_PX
    assert figure.height > PANEL_PX
    assert len(figure.frames) == 3
    panels = ET.parse(path).getroot().findall(f".//{SVG}g[@class='panel']")
    for k, panel in enumerate(panels):
        shown = [e for e in panel.iter() if e.get("class") != "frame"]
        fills, strokes = [e.get("fill") for e in shown], [e.get("stroke") for e in shown]
        assert [e.tag for e in shown].count(f"{SVG}use") == 1, "the true core"
        assert fills.count(ESTIMATE) == 1
        assert strokes.count(EARLIER_PATH) == k
        assert strokes.count(FORWARD_PATH) == 1
        assert strokes.count(RETRACT_PATH) == (k < 2)
        (crosses,) = [e.get("d", "") for e in shown if e.get("stroke") == CONTACT]
        assert crosses.count("M") == min(k + 1, 2)


def test_episode_figure_escapes_its_text(report: Report, tmp_path: Path) -> None:
    """A method's name goes into the SVG as text: markup in it is escaped, and shown as written."""
    store = Store(report.dataset.path.parent.parent)
    ev = Evaluation(write_evaluation(store, report.cores, ["<b>ninja</b> & co", "non_adaptive"]))
    figure = read_svg(plot_episode(ev, 0, report.cores, tmp_path / "e.svg"))
    assert figure.texts[0].text.startswith("<b>ninja</b> & co · core ")


EPISODE_OF = {1: 8, 3: 0, 7: 12, 12: 16}  # iterations → an episode of five_methods with as many
FIGURES = [
    "summary",
    "summary of five methods",
    "ablation",
    *(f"episode of {n} iterations" for n in EPISODE_OF),
]


def draw(figure: str, report: Report, five_methods: Evaluation, folder: Path) -> Path:
    """Draw one of FIGURES into `folder`, as the report draws it."""
    if figure == "summary":
        return plot_summary(Evaluation(report.dataset), folder / "s.png")
    if figure == "summary of five methods":
        return plot_summary(five_methods, folder / "s.png")
    if figure == "ablation":
        return draw_ablation(folder / "a.png")
    return plot_episode(five_methods, EPISODE_OF[int(figure.split()[2])], report.cores, folder / "e.svg")


@pytest.mark.parametrize("figure", FIGURES)
def test_report_figures_fit_the_page_and_read_at_100_percent(
    figure: str, report: Report, five_methods: Evaluation, tmp_path: Path
) -> None:
    """Each figure fits the report's column, so the browser shows it at its own pixels (the
    browser test checks that), and there every text is ≥ 10 px and clear of the others and of
    other panels' frames (on main before issue #19 the summary of five methods was 1540 px wide
    with 6 pt labels, 7 px on the page, and the episode legend 9.7 px)."""
    with saved_figures() as saved:
        path = draw(figure, report, five_methods, tmp_path)
    if figure.startswith("episode"):
        assert not saved, "an episode figure is SVG written by hand, not by matplotlib"
        drawn_figure = read_svg(path)
        assert len(drawn_figure.frames) == int(figure.split()[2])
    else:
        (drawn_figure,) = saved.values()
    assert drawn_figure.width <= COLUMN_PX
    assert legibility_problems(drawn_figure, drawn_figure.width) == []


def test_the_legibility_check_sees_small_clipped_and_overlapping_text() -> None:
    """The check itself, on a figure with each fault: a 6 pt label, a title running off the
    edge, a second row's title on the first row's frame, and two labels on each other."""
    fig = Figure(figsize=(4, 4))
    top, bottom = fig.add_axes((0.1, 0.55, 0.8, 0.35)), fig.add_axes((0.1, 0.1, 0.8, 0.44))
    top.set_title("a title far too long to fit in a figure four inches wide", fontsize=12)
    bottom.set_title("on the frame above", fontsize=10)
    bottom.text(0.5, 0.5, "tiny", fontsize=6)
    bottom.text(0.2, 0.2, "here", fontsize=10)
    bottom.text(0.21, 0.2, "there", fontsize=10)
    problems = legibility_problems(drawn(fig, 100), 400)
    assert "'tiny' is 8.3 px" in problems
    assert any("runs off the figure" in p for p in problems)
    assert "'on the frame above' lies on another panel" in problems
    assert "'here' overlaps 'there'" in problems
    assert not any(p.startswith("'tiny' is") for p in legibility_problems(drawn(fig, 100), 800))  # shown 2×


FAULTY_SVG = """<svg xmlns="http://www.w3.org/2000/svg" width="400" height="300" viewBox="0 0 400 300">
<g class="panel" transform="translate(10,40)">
<text x="90" y="-8" font-size="11px" text-anchor="middle">a title far too long to fit in a figure 400 px wide</text>
<rect class="frame" width="180" height="100"/></g>
<g class="panel" transform="translate(210, 40)">
<text x="-30" y="50" font-size="11px">on the left</text>
<text x="50" y="30" font-size="8px">tiny</text>
<text x="50" y="80" font-size="11px">here</text><text x="60" y="80" font-size="11px">there</text>
<rect class="frame" width="180" height="100"/></g>
</svg>"""


def test_the_svg_reader_sees_small_clipped_and_overlapping_text(tmp_path: Path) -> None:
    """The same check on the SVG reader's estimates: an 8 px label, a title running off the
    edge, a label on the neighbouring panel's frame, two labels on each other; and a figure it
    cannot measure is refused, not passed."""
    path = tmp_path / "faulty.svg"
    path.write_text(FAULTY_SVG)
    figure = read_svg(path)
    assert len(figure.frames) == 2 and figure.smallest_text_px == 8
    problems = legibility_problems(figure, 400)
    assert "'tiny' is 8.0 px" in problems
    assert "'a title far too long to fit in a figure 400 px wide' runs off the figure" in problems
    assert "'on the left' lies on another panel" in problems
    assert "'here' overlaps 'there'" in problems
    assert len(problems) == 4
    assert legibility_problems(figure, 800) == [p for p in problems if not p.startswith("'tiny' is")]
    unreadable = {
        'font-size="8px"': ('font-size="8"', "'tiny' has no font-size in px"),
        "translate(210, 40)": ("scale(2)", "cannot read transform 'scale(2)'"),
    }
    for readable, (fault, message) in unreadable.items():
        path.write_text(FAULTY_SVG.replace(readable, fault))
        with pytest.raises(AssertionError, match=re.escape(message)):
            read_svg(path)


def test_report_counts_its_progress(report: Report) -> None:
    """on_step sees every figure, ending at total."""
    total = len(Evaluation(report.dataset)) + 1
    assert report.steps == [(k, total) for k in range(1, total + 1)]


def test_figures_drawn_by_workers_are_the_ones_drawn_here(
    report: Report, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two worker processes, one figure per job: the same files, byte for byte, and every
    figure counted once."""
    monkeypatch.setattr(html_report, "PAGES_PER_JOB", 1)
    steps: list[tuple[int, int]] = []
    write_report(report.dataset, report.cores, tmp_path, on_step=lambda d, t: steps.append((d, t)), workers=2)
    here = sorted((report.index.parent / "episodes").glob("*.svg"))
    assert len(here) == len(Evaluation(report.dataset)) > 1
    for figure in here:
        assert (tmp_path / "episodes" / figure.name).read_bytes() == figure.read_bytes(), figure.name
    assert [d for d, _ in steps] == list(range(1, len(here) + 2))
    # one pool handed in serves several reports (`roboninja evaluate` with several envs or rules)
    from ninja_cli.compute.workers import spawn_pool

    with spawn_pool(2) as pool:
        for name in ("a", "b"):
            write_report(report.dataset, report.cores, tmp_path / name, workers=2, pool=pool)
    for name in ("a", "b"):
        for figure in here:
            assert (tmp_path / name / "episodes" / figure.name).read_bytes() == figure.read_bytes()


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    """Headless Debian chromium under Playwright; skipped when absent unless CI requires it."""
    executable = shutil.which("chromium")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        reason = "playwright is not installed (pip install -e '.[dev]')"
    else:
        reason = "" if executable else "no `chromium` on PATH (apt-get install chromium)"
    if reason:
        if os.environ.get("ROBONINJA_REQUIRE_BROWSER"):
            pytest.fail(f"{reason}, but ROBONINJA_REQUIRE_BROWSER is set")
        pytest.skip(reason)
    with sync_playwright() as p:
        launched = p.chromium.launch(executable_path=executable, headless=True)
        yield launched
        launched.close()


def _open_and_check(page, url: str) -> None:
    """Load `url` and require every image on it to have decoded."""
    response = page.goto(url)
    assert response is not None and response.ok, url
    images = page.eval_on_selector_all("img", "imgs => imgs.map(i => [i.src, i.complete && i.naturalWidth])")
    assert images, f"{url} shows no figure"
    broken = [src for src, width in images if not width]
    assert not broken, f"{url}: images did not load: {broken}"


def _keep_screenshot(page, folder: Path, name: str) -> None:
    """A full-page screenshot in `folder`, copied to $ROBONINJA_TEST_ARTIFACTS where CI sets it."""
    shot = folder / name
    page.screenshot(path=str(shot), full_page=True)
    if os.environ.get("ROBONINJA_TEST_ARTIFACTS"):
        artifacts = Path(os.environ["ROBONINJA_TEST_ARTIFACTS"])
        artifacts.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot, artifacts / shot.name)


def _links(page) -> list[tuple[str, str]]:
    return page.eval_on_selector_all("a[href]", "as => as.map(a => [a.getAttribute('href'), a.href])")


def test_report_opens_offline_in_a_browser_and_every_link_and_image_loads(
    report: Report, browser, tmp_path: Path
) -> None:
    """index.html and its pages load from file://, relative links only, all images decode."""
    page = browser.new_page(viewport=WINDOW)
    requests: list[str] = []
    page.on("request", lambda r: requests.append(r.url))
    index_url = report.index.as_uri()
    _open_and_check(page, index_url)
    assert page.locator("script").count() == 0
    header = page.locator("table.table-i thead").inner_text()
    assert header.index("In-distribution") < header.index("Out-of-distribution")
    assert page.locator("table.table-i tbody tr").count() == len(METHODS)
    assert page.locator("table.episodes tbody tr").count() == 8
    assert page.locator("img[src='figures/ablation_tolerance.png']").count() == 1
    _keep_screenshot(page, tmp_path, "report-index.png")
    index_links = _links(page)
    assert len(index_links) == 8
    for raw, url in index_links:
        assert "://" not in raw and not raw.startswith("/"), raw
        _open_and_check(page, url)
    _open_and_check(page, index_links[1][1])
    assert page.locator("details").first.evaluate("d => d.open") is False
    assert page.locator("details tbody tr").count() > 0
    episode_links = _links(page)
    assert {raw for raw, _ in episode_links} >= {"../index.html"}
    assert len({raw for raw, _ in episode_links}) == 3  # index, previous, next
    for raw, url in episode_links:
        assert "://" not in raw and not raw.startswith("/"), raw
        _open_and_check(page, url)
    assert all(u.startswith("file://") for u in requests), [
        u for u in requests if not u.startswith("file://")
    ]
    page.close()


def test_report_figures_read_at_100_percent_in_a_1400_px_window(
    report: Report, browser, tmp_path: Path
) -> None:
    """In a 1400 px window every image of every page shows its smallest text at ≥ 10 px: the
    figure's smallest font (measured in matplotlib, or read from the SVG) × the width chromium
    shows it at over its own. The content column is the COLUMN_PX the figures are sized for."""
    page = browser.new_page(viewport=WINDOW)
    pages = [report.index, *sorted((report.index.parent / "episodes").glob("*.html"))]
    seen = set()
    for path in pages:
        _open_and_check(page, path.as_uri())
        assert page.evaluate("getComputedStyle(document.body).width") == f"{COLUMN_PX}px"
        shown = page.eval_on_selector_all(
            "img", "imgs => imgs.map(i => [i.getAttribute('src'), i.naturalWidth, i.clientWidth])"
        )
        for src, natural, width in shown:
            figure = report.figures[Path(src).name]
            assert natural == figure.width, src
            px = figure.smallest_text_px * width / natural
            assert px >= MIN_TEXT_PX, (
                f"{path.name}: {src} is shown {width} of {natural} px wide, its text {px:.1f} px"
            )
            seen.add(Path(src).name)
        if path in pages[:2]:  # the index and an episode's page, to look at
            _keep_screenshot(page, tmp_path, f"report-{path.stem}-1400.png")
    assert seen == set(report.figures)
    page.close()


def test_episode_figures_lay_out_their_text_inside_the_estimated_boxes(report: Report, browser) -> None:
    """read_svg estimates each text's box from its length, and the legibility check trusts the
    estimate: chromium, with the fonts it finds, lays out every text of every episode figure
    inside its estimated box (half a pixel of rounding allowed)."""
    page = browser.new_page(viewport=WINDOW)
    figures = sorted((report.index.parent / "episodes").glob("*.svg"))
    assert figures
    for path in figures:
        page.goto(path.as_uri())
        laid_out = page.eval_on_selector_all(
            "text",
            "ts => ts.map(t => { const r = t.getBoundingClientRect();"
            " return [t.textContent, r.left, r.top, r.right, r.bottom]; })",
        )
        estimated = report.figures[path.name].texts
        assert [text for text, *_ in laid_out] == [label.text for label in estimated], path.name
        for (text, left, top, right, bottom), label in zip(laid_out, estimated, strict=True):
            box = label.box.padded(0.5)
            inside = box.x0 <= left and right <= box.x1 and box.y0 <= top and bottom <= box.y1
            assert inside, f"{path.name}: {text!r} is laid out at {(left, top, right, bottom)}, outside {box}"
    page.close()

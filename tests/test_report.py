"""The evaluation report: episode figures, Table I, and the static HTML opened in a real browser.

The browser test drives Debian's `chromium` through Playwright (Playwright's own browser
download is not reachable here). Without chromium it is skipped, unless
ROBONINJA_REQUIRE_BROWSER is set (as .ci/run does), where a missing browser fails.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
import shapely

from ninja_cli import kinematics, presets
from ninja_cli.config import Preset, SceneConfig
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.evaluation.closed_loop import OUTCOMES
from ninja_cli.evaluation.episode_metrics import METRIC_NAMES
from ninja_cli.geometry.raster import rasterize
from ninja_cli.report import html_report
from ninja_cli.report.episode_plots import (
    PANEL_DPI,
    PANEL_INCHES,
    Evaluation,
    iterations,
    panel_grid,
    plot_episode,
)
from ninja_cli.report.html_report import table_one_html, write_report
from ninja_cli.report.plots import parent_cores
from ninja_cli.store import Dataset, Store, writer
from stages import gen_cores

METHODS = ["roboninja", "non_adaptive"]
RETRACT_MOVES = 3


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


def scripted_episode(scene: SceneConfig, contour: np.ndarray, adaptive: bool) -> tuple[Script, str]:
    """Adaptive: two collisions, then down to the board beside the core. Non-adaptive: the
    same straight cut hits the core three times and gives up on the third, unretracted."""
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
    for k in range(3):
        script.collide(contour, retract=k < 2)
        if k < 2:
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
    metrics: np.ndarray, method_codes: np.ndarray, split_codes: np.ndarray, splits: list[str]
) -> dict:
    """attrs["table"] as the evaluate stage writes it, null where a mean is NaN (JSON has no NaN)."""
    table: dict[str, dict[str, dict]] = {}
    for m, method in enumerate(METHODS):
        table[method] = {}
        for s, split in enumerate(splits):
            chosen = (method_codes == m) & (split_codes == s)
            means = {
                name: float(np.mean(metrics[chosen, METRIC_NAMES.index(name)])) for name in METRIC_NAMES[:5]
            }
            cells = {k: v if np.isfinite(v) else None for k, v in means.items()}
            table[method][split] = cells | {"episodes": int(chosen.sum())}
    return table


def write_evaluation(store: Store, cores: CoreSet) -> Dataset:
    """2 methods × (2 eval + 2 OOD cores), written through the store like the evaluate stage."""
    scene = cores.scene
    picks = [("eval", i) for i in cores.indices("eval")[:2]] + [("ood", i) for i in cores.indices("ood")[:2]]
    splits = ["eval", "ood"]
    rows: dict[str, list] = {k: [] for k in ("pose", "move", "collision", "contact")}
    meta: dict[str, list] = {k: [] for k in ("ends", "core", "split", "method", "outcome", "stop", "metrics")}
    est_masks, est_episode, est_move = [], [], []
    for m in range(len(METHODS)):
        for split, core in picks:
            e = len(meta["ends"])
            contour = cores.contour(core)
            script, outcome = scripted_episode(scene, contour, adaptive=m == 0)
            n = len(script.moves)
            collided = np.flatnonzero(script.collisions)
            rows["pose"] += script.poses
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
    table = table_of(metrics, np.array(meta["method"]), np.array(meta["split"]), splits)
    n_moves = len(rows["move"])
    with writer(store, "evaluation", stage="test", params={}, parents=[cores.dataset]) as w:
        w.array("data/pose", np.array(rows["pose"]))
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
            methods=METHODS,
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


@dataclass(frozen=True)
class Report:
    dataset: Dataset
    cores: CoreSet
    index: Path
    steps: list[tuple[int, int]]


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Report:
    """One synthetic evaluation dataset over a tiny cores version, and its report."""
    root = tmp_path_factory.mktemp("report")
    store = Store(root / "data")
    gen_cores.run(store, presets.cores(Preset.tiny), SceneConfig())
    cores = CoreSet(store.open("cores@latest"))
    ds = write_evaluation(store, cores)
    found = parent_cores(ds)
    assert found is not None
    extra = root / "ablation tolerance.png"
    matplotlib.image.imsave(extra, np.linspace(0, 1, 64 * 64).reshape(64, 64))
    steps: list[tuple[int, int]] = []
    index = write_report(ds, found, root / "report", [extra], on_step=lambda d, t: steps.append((d, t)))
    return Report(ds, found, index, steps)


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
    """Up to six panels in one row; more wrap, seven as 4 + 3 rather than 6 + 1."""
    assert [panel_grid(n) for n in (1, 6, 7, 12, 13)] == [(1, 1), (1, 6), (2, 4), (2, 6), (3, 5)]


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
    """The adaptive episode collides twice: three panels of ~250 px side by side."""
    ev = Evaluation(report.dataset)
    episode = ev.episode(0)
    assert len(iterations(episode.move, episode.collision)) == 3
    height, width, _ = matplotlib.image.imread(plot_episode(ev, 0, report.cores, tmp_path / "e.png")).shape
    assert width == round(3 * PANEL_INCHES * PANEL_DPI)
    assert height > PANEL_INCHES * PANEL_DPI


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
    here = sorted((report.index.parent / "episodes").glob("*.png"))
    assert len(here) == len(Evaluation(report.dataset)) > 1
    for figure in here:
        assert (tmp_path / "episodes" / figure.name).read_bytes() == figure.read_bytes(), figure.name
    assert [d for d, _ in steps] == list(range(1, len(here) + 2))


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


def _links(page) -> list[tuple[str, str]]:
    return page.eval_on_selector_all("a[href]", "as => as.map(a => [a.getAttribute('href'), a.href])")


def test_report_opens_offline_in_a_browser_and_every_link_and_image_loads(
    report: Report, browser, tmp_path: Path
) -> None:
    """index.html and its pages load from file://, relative links only, all images decode."""
    page = browser.new_page(viewport={"width": 1280, "height": 900})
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
    shot = tmp_path / "report-index.png"
    page.screenshot(path=str(shot), full_page=True)
    if os.environ.get("ROBONINJA_TEST_ARTIFACTS"):
        artifacts = Path(os.environ["ROBONINJA_TEST_ARTIFACTS"])
        artifacts.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot, artifacts / shot.name)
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

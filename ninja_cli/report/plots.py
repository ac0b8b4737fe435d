"""Which dataset kinds can draw themselves, for `roboninja data show REF --plot FILE`."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.demos import DemoSet
from ninja_cli.errors import NinjaError
from ninja_cli.report.cores_plot import plot_cores
from ninja_cli.report.demos_plot import plot_demos
from ninja_cli.store.refs import Ref
from ninja_cli.store.store import Dataset, Store


def parent_cores(ds: Dataset) -> CoreSet | None:
    """The cores a dataset was made from, found through its recorded parents (None if gone)."""
    store = Store(ds.path.parent.parent)
    for parent in ds.attrs["parents"]:
        try:
            found = store.open(Ref(parent["kind"], version=parent["version"]))
        except NinjaError:
            continue
        if found.kind == "cores":
            return CoreSet(found)
        deeper = parent_cores(found)
        if deeper is not None:
            return deeper
    return None


def _demos(ds: Dataset, path: Path) -> Path:
    return plot_demos(DemoSet(ds), parent_cores(ds), path)


def _needs_cores(draw: Callable[[Dataset, CoreSet, Path], Path]) -> Callable[[Dataset, Path], Path]:
    def plot(ds: Dataset, path: Path) -> Path:
        cores = parent_cores(ds)
        if cores is None:
            raise NinjaError(f"{ds.ref}: the cores it was made from are not in this store; cannot draw it")
        return draw(ds, cores, path)

    return plot


def _estimator(ds: Dataset, cores: CoreSet, path: Path) -> Path:
    from ninja_cli.report.learning_plots import plot_estimator  # torch only when asked for

    return plot_estimator(ds, cores, path)


def _policy(ds: Dataset, cores: CoreSet, path: Path) -> Path:
    from ninja_cli.report.learning_plots import plot_policy

    return plot_policy(ds, cores, path)


def _evaluation(ds: Dataset, path: Path) -> Path:
    from ninja_cli.report.episode_plots import Evaluation, plot_summary

    return plot_summary(Evaluation(ds), path)


def _runs(ds: Dataset, path: Path) -> Path:
    from ninja_cli.report.run_plots import plot_runs

    return plot_runs(ds, parent_cores(ds), path)


PLOTTERS: dict[str, Callable[[Dataset, Path], Path]] = {
    "cores": lambda ds, path: plot_cores(CoreSet(ds), path),
    "demos": _demos,
    "estimator": _needs_cores(_estimator),
    "policy": _needs_cores(_policy),
    "evaluation": _evaluation,
    "runs": _runs,
}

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
    return _exported_cores(store, ds.attrs.get("exported_from", {}))


def _exported_cores(store: Store, node: dict) -> CoreSet | None:
    """An imported model's cores, found by the content hash its export recorded."""
    for parent in node.get("parents", []):
        if parent["ref"].startswith("cores@"):
            try:
                return CoreSet(store.open(Ref("cores", hash_prefix=parent["hash"])))
            except NinjaError:
                continue
        deeper = _exported_cores(store, parent)
        if deeper is not None:
            return deeper
    return None


def missing_cores(ds: Dataset) -> str | None:
    """One line on what `--plot` of a model left out, or None when its cores are in this store."""
    if ds.kind not in ("estimator", "policy") or parent_cores(ds) is not None:
        return None
    source = ds.attrs.get("exported_from")
    where = f" (it was exported from {source['ref']} of another store)" if source else ""
    return f"{ds.ref}: the cores it was made from are not in this store{where}; drew its loss history only"


def _loss_history(ds: Dataset, path: Path) -> Path:
    """What a model without its cores can still show: its loss curves."""
    import matplotlib.pyplot as plt  # headless: cores_plot chose the Agg backend on import

    fig, ax = plt.subplots(figsize=(5, 3.6))
    for name in ("train_loss", "val_loss"):
        values = ds.group[f"history/{name}"][...] if f"history/{name}" in ds.group else []
        if len(values):
            ax.plot(range(1, len(values) + 1), values, "-o", ms=3, label=name.replace("_", " "))
    if ax.lines:
        ax.set_yscale("log")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no loss history recorded", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("epoch" if ds.attrs.get("kind") != "rl" else "hundredth of the training steps")
    ax.set_title(f"{ds.ref}: loss (its cores are not in this store)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _demos(ds: Dataset, path: Path) -> Path:
    return plot_demos(DemoSet(ds), parent_cores(ds), path)


def _needs_cores(draw: Callable[[Dataset, CoreSet, Path], Path]) -> Callable[[Dataset, Path], Path]:
    def plot(ds: Dataset, path: Path) -> Path:
        cores = parent_cores(ds)
        return _loss_history(ds, path) if cores is None else draw(ds, cores, path)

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

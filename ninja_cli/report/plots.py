"""Which dataset kinds can draw themselves, for `roboninja data show REF --plot FILE`."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ninja_cli.demos import DemoSet
from ninja_cli.errors import NinjaError
from ninja_cli.geometry.coreset import CoreSet
from ninja_cli.report.cores_plot import plot_cores
from ninja_cli.report.demos_plot import plot_demos
from ninja_cli.store.refs import Ref
from ninja_cli.store.store import Dataset, Store


def _demos(ds: Dataset, path: Path) -> Path:
    """Demos draw over their cores, found through the recorded parent (if it is still there)."""
    parent = next((p for p in ds.attrs["parents"] if p["kind"] == "cores"), None)
    cores = None
    if parent is not None:
        try:
            cores = CoreSet(Store(ds.path.parent.parent).open(Ref("cores", version=parent["version"])))
        except NinjaError:
            cores = None
    return plot_demos(DemoSet(ds), cores, path)


PLOTTERS: dict[str, Callable[[Dataset, Path], Path]] = {
    "cores": lambda ds, path: plot_cores(CoreSet(ds), path),
    "demos": _demos,
}

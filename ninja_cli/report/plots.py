"""Which dataset kinds can draw themselves, for `roboninja data show REF --plot FILE`."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ninja_cli.geometry.coreset import CoreSet
from ninja_cli.report.cores_plot import plot_cores
from ninja_cli.store.store import Dataset

PLOTTERS: dict[str, Callable[[Dataset, Path], Path]] = {
    "cores": lambda ds, path: plot_cores(CoreSet(ds), path),
}

"""Stage gen-cores: procedural train/eval/OOD cores → a new `cores` version."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ninja_cli.config import CoresConfig, SceneConfig, to_params
from ninja_cli.datasets.coreset import CoreSet, write_cores
from ninja_cli.errors import NinjaError
from ninja_cli.geometry.generate import generate_cores
from ninja_cli.geometry.mesh import export_stl
from ninja_cli.store import Store, writer
from stages import Progress


@dataclass(frozen=True)
class CoresSummary:
    ref: str
    content_hash: str
    path: str
    n_cores: int
    counts: dict[str, int]  # "split/category" → count
    exported_meshes: list[str] = field(default_factory=list)


def summarize(cores: CoreSet, exported: list[str]) -> CoresSummary:
    counts = Counter(f"{cores.split(i)}/{cores.category(i)}" for i in range(len(cores)))
    ds = cores.dataset
    return CoresSummary(ds.ref, ds.content_hash, str(ds.path), len(cores), dict(counts), exported)


def export_meshes(cores: CoreSet, folder: Path, meters_per_unit: float) -> list[str]:
    """One STL per core, in millimetres at `meters_per_unit`, named by index, split and category."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise NinjaError(f"cannot create mesh folder {folder}: {e.strerror}") from None
    written = []
    for i in range(len(cores)):
        path = folder / f"core_{i:03d}_{cores.split(i)}_{cores.category(i)}.stl"
        export_stl(cores.mesh(i), path, millimetres_per_unit=1000.0 * meters_per_unit)
        written.append(str(path))
    return written


def run(
    store: Store,
    config: CoresConfig,
    scene: SceneConfig,
    *,
    mesh_dir: Path | None = None,
    on_step: Progress | None = None,
) -> CoresSummary:
    """Generate, commit, and optionally export meshes for 3D printing (after the commit)."""

    def step(label: str) -> Callable[[int, int], None] | None:
        return (lambda done, total: on_step(label, done, total)) if on_step else None

    cores = generate_cores(config, scene, step("generating"))
    params = {"cores": to_params(config), "scene": to_params(scene)}
    with writer(store, "cores", stage="gen-cores", params=params) as w:
        write_cores(w, cores, config.image, scene, step("rasterizing"))
    assert w.dataset is not None
    coreset = CoreSet(w.dataset)
    exported = export_meshes(coreset, mesh_dir, scene.meters_per_unit) if mesh_dir else []
    return summarize(coreset, exported)

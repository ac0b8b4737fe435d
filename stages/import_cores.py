"""Stage import-cores: users' contour or mesh files → a new `cores` version, split `custom`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

from ninja_cli.config import ImageConfig, SceneConfig, to_params
from ninja_cli.datasets.coreset import CoreSet, write_cores
from ninja_cli.errors import InputFileError, NinjaError
from ninja_cli.geometry.core import Core
from ninja_cli.geometry.io import Placement, Units, load_core_file
from ninja_cli.store import Store, writer
from stages.gen_cores import CoresSummary, summarize


def run(
    store: Store,
    files: list[Path],
    scene: SceneConfig,
    image: ImageConfig,
    *,
    units: Units = Units.scene,
    placement: Placement = Placement.as_is,
    section_z: float | None = None,
    on_step: Callable[[int, int], None] | None = None,
) -> CoresSummary:
    """Validate every file first; write nothing unless all of them are usable cores."""
    if not files:
        raise InputFileError("no files given")
    cores, problems = [], []
    for path in files:
        try:
            contour = load_core_file(path, scene, units=units, placement=placement, section_z=section_z)
        except NinjaError as e:
            problems.append(str(e))
            continue
        cores.append(Core(contour, "custom", "custom", {}, source=path.name))
    if problems:
        raise InputFileError("; ".join(problems))
    params = {
        "files": [str(p) for p in files],
        "units": units.value,
        "placement": placement.value,
        "section_z": section_z,
        "image": asdict(image),
        "scene": to_params(scene),
    }
    with writer(store, "cores", stage="import-cores", params=params) as w:
        write_cores(w, cores, image, scene, on_step)
    assert w.dataset is not None
    return summarize(CoreSet(w.dataset), [])

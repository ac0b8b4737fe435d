"""Cores datasets: the zarr layout (schema `cores`/1) of `geometry.core.Core` records.

Per-core variable-length data (contours, meshes) is concatenated along axis 0 with an `ends`
array, as diffusion_policy's ReplayBuffer does for episodes, so a whole dataset is a handful
of arrays rather than thousands of tiny ones.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Iterator
from dataclasses import asdict

import numpy as np
import trimesh

from ninja_cli.compute.workers import spawn_process_pool
from ninja_cli.config import ImageConfig, SceneConfig
from ninja_cli.errors import NinjaError, SchemaError
from ninja_cli.geometry.core import SPLITS, Core
from ninja_cli.geometry.mesh import extrude
from ninja_cli.geometry.raster import covering_mask, rasterize
from ninja_cli.geometry.shapes import CATEGORIES, MAX_PARAMS, PARAM_NAMES
from ninja_cli.store.commit import DatasetWriter
from ninja_cli.store.store import Dataset


def _concat(parts: list[np.ndarray], width: int, dtype: str) -> tuple[np.ndarray, np.ndarray]:
    ends = np.cumsum([len(p) for p in parts], dtype=np.int64)
    data = np.concatenate(parts).astype(dtype) if parts else np.zeros((0, width), dtype)
    return data, ends


def _rasterize_all(cores: list[Core], image: ImageConfig) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Masks and exact SDFs in core order; many cores at high resolution (the paper preset:
    400 at 256², ~0.7 s each) are spread over worker processes, one per CPU."""
    contours = [core.contour for core in cores]
    workers = os.cpu_count() or 1
    if workers == 1 or len(cores) * image.resolution**2 < 64 * 128**2:
        yield from (rasterize(c, image) for c in contours)
        return
    with spawn_process_pool(workers) as pool:
        yield from pool.map(rasterize, contours, itertools.repeat(image), chunksize=4)


def write_cores(
    w: DatasetWriter,
    cores: list[Core],
    image: ImageConfig,
    scene: SceneConfig,
    on_step: Callable[[int, int], None] | None = None,
) -> None:
    """Rasterize, extrude and write `cores` into a staged dataset."""
    n, res = len(cores), image.resolution
    masks = np.zeros((n, res, res), np.uint8)
    sdfs = np.zeros((n, res, res), np.float32)
    vertices, faces = [], []
    params = np.full((n, MAX_PARAMS), np.nan)
    for i, (core, (masks[i], sdfs[i])) in enumerate(zip(cores, _rasterize_all(cores, image), strict=True)):
        mesh = extrude(core.contour, scene.core_z)
        vertices.append(np.asarray(mesh.vertices))
        faces.append(np.asarray(mesh.faces))
        names = PARAM_NAMES[core.category]
        params[i, : len(names)] = [core.params[k] for k in names]
        if on_step:
            on_step(i + 1, n)
    xy, contour_ends = _concat([c.contour for c in cores], 2, "float64")
    verts, vertex_ends = _concat(vertices, 3, "float64")
    tris, face_ends = _concat(faces, 3, "int32")
    w.array("contour/xy", xy)
    w.array("contour/ends", contour_ends, compress=False)
    w.array("image/mask", masks, chunk_rows=max(1, (1 << 18) // (res * res)))  # a few images a chunk
    w.array("image/sdf", sdfs, chunk_rows=max(1, (1 << 18) // (4 * res * res)))
    w.array("mesh/vertices", verts)
    w.array("mesh/vertex_ends", vertex_ends, compress=False)
    w.array("mesh/faces", tris)
    w.array("mesh/face_ends", face_ends, compress=False)
    w.array("meta/split", np.array([SPLITS.index(c.split) for c in cores], np.int8), compress=False)
    w.array(
        "meta/category",
        np.array([CATEGORIES.index(c.category) for c in cores], np.int8),
        compress=False,
    )
    w.array("meta/params", params)
    w.attrs.update(
        splits=list(SPLITS),
        categories=list(CATEGORIES),
        param_names=PARAM_NAMES,
        image=asdict(image),
        scene=asdict(scene),
        sources=[c.source for c in cores],
    )


class CoreSet:
    """Read access to a committed cores dataset; arrays load lazily except the small metadata."""

    def __init__(self, dataset: Dataset) -> None:
        g, attrs = dataset.group, dataset.attrs
        self.dataset = dataset
        self.image = ImageConfig(
            **{k: tuple(v) if isinstance(v, list) else v for k, v in attrs["image"].items()}
        )
        self.scene = SceneConfig(
            **{k: tuple(v) if isinstance(v, list) else v for k, v in attrs["scene"].items()}
        )
        self._splits: list[str] = attrs["splits"]
        self._categories: list[str] = attrs["categories"]
        self._param_names: dict[str, list[str]] = attrs["param_names"]
        self._sources: list[str] = attrs["sources"]
        self._split_codes = g["meta/split"][:]
        self._category_codes = g["meta/category"][:]
        self._contour_ends = g["contour/ends"][:]
        n = len(self._split_codes)
        if not (len(self._category_codes) == len(self._contour_ends) == len(self._sources) == n):
            raise SchemaError(f"{dataset.ref}: per-core arrays disagree on the number of cores")
        self._group = g
        self._covering: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self._split_codes)

    def split(self, i: int) -> str:
        return self._splits[int(self._split_codes[i])]

    def category(self, i: int) -> str:
        return self._categories[int(self._category_codes[i])]

    def indices(self, split: str | None = None, category: str | None = None) -> list[int]:
        """Core indices, optionally restricted to one split and/or category."""
        return [
            i
            for i in range(len(self))
            if (split is None or self.split(i) == split)
            and (category is None or self.category(i) == category)
        ]

    def train_indices(self) -> list[int]:
        """The train split, or a user error for sets that have none (imported cores)."""
        train = self.indices("train")
        if not train:
            raise NinjaError(
                f"{self.dataset.ref} has no train split (import-cores makes 'custom' cores; use gen-cores)"
            )
        return train

    def contour(self, i: int) -> np.ndarray:
        start = int(self._contour_ends[i - 1]) if i else 0
        return self._group["contour/xy"][start : int(self._contour_ends[i])]

    def core(self, i: int) -> Core:
        if not 0 <= i < len(self):
            raise IndexError(f"{self.dataset.ref} has {len(self)} cores, no index {i}")
        category = self.category(i)
        names = self._param_names.get(category, [])
        row = self._group["meta/params"][i]
        return Core(
            self.contour(i),
            category,
            self.split(i),
            dict(zip(names, row[: len(names)].tolist(), strict=True)),
            self._sources[i],
        )

    def mask(self, i: int) -> np.ndarray:
        """The stored raster: 1 where the pixel's centre is inside the core (for display)."""
        return self._group["image/mask"][i]

    def core_mask(self, i: int) -> np.ndarray:
        """(R, R) bool, the mask the estimator and the policies learn: every pixel the core
        touches (`raster.covering_mask`), computed from the contour and kept."""
        if i not in self._covering:
            self._covering[i] = covering_mask(self.contour(i), self.image)
        return self._covering[i]

    def sdf(self, i: int) -> np.ndarray:
        return self._group["image/sdf"][i]

    def mesh(self, i: int) -> trimesh.Trimesh:
        vend, fend = self._group["mesh/vertex_ends"][:], self._group["mesh/face_ends"][:]
        v0 = int(vend[i - 1]) if i else 0
        f0 = int(fend[i - 1]) if i else 0
        return trimesh.Trimesh(
            self._group["mesh/vertices"][v0 : int(vend[i])],
            self._group["mesh/faces"][f0 : int(fend[i])],
            process=False,
        )


def spread_first(cores: CoreSet, indices: list[int], limit: int | None) -> list[int]:
    """The first `limit` of `indices`, taken round-robin over their categories in order (the OOD
    split lists its five categories one after another: its first 10 are 2 of each, not 10
    spline2). Because gen-cores never changes the first k cores of a category when asked for
    more, session 6's quick 8 + 10 are the first cores of today's 50 + 50 set."""
    if limit is None or limit <= 0 or limit >= len(indices):
        return list(indices)
    by_category: dict[str, list[int]] = {}
    for i in indices:
        by_category.setdefault(cores.category(i), []).append(i)
    queues = list(by_category.values())
    picked: list[int] = []
    depth = 0
    while len(picked) < limit:
        picked += [q[depth] for q in queues if depth < len(q)][: limit - len(picked)]
        depth += 1
    return sorted(picked)


def select_cores(cores: CoreSet, splits: list[str], limit: int | None = None) -> dict[str, list[int]]:
    """Core indices per split (at most `limit` each, see `spread_first`); a one-line error naming
    what the cores do have."""
    have = sorted({cores.split(i) for i in range(len(cores))})
    missing = [s for s in splits if not cores.indices(split=s)]
    if missing:
        raise NinjaError(
            f"{cores.dataset.ref} has no {', '.join(repr(s) for s in missing)} cores (it has: {', '.join(have)}); "
            f"use --split {','.join(s for s in have if s != 'train')}"
        )
    return {s: spread_first(cores, cores.indices(split=s), limit) for s in splits}

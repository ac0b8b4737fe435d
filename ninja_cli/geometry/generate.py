"""gen-cores' library half: deterministic sets of train, eval and OOD cores.

Each core draws from its own random stream keyed by (seed, split, category, index), so the
first k cores of a split are the same whatever the counts asked for, and eval cores do not
shift when the train set grows.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ninja_cli.config import CoresConfig, SceneConfig
from ninja_cli.geometry.core import SPLITS, Core
from ninja_cli.geometry.polygon import validate_core
from ninja_cli.geometry.shapes import CATEGORIES, IN_DISTRIBUTION, OOD_CATEGORIES, make_shape


def ood_counts(n_ood: int) -> dict[str, int]:
    """Spread `n_ood` over the five OOD categories, the first ones taking any remainder."""
    base, extra = divmod(n_ood, len(OOD_CATEGORIES))
    return {c: base + (i < extra) for i, c in enumerate(OOD_CATEGORIES)}


def core_rng(seed: int, split: str, category: str, index: int) -> np.random.Generator:
    return np.random.default_rng([seed, SPLITS.index(split), CATEGORIES.index(category), index])


def generate_core(config: CoresConfig, scene: SceneConfig, split: str, category: str, index: int) -> Core:
    """The `index`-th core of (split, category); validated, so a bad generator fails loudly."""
    shape = make_shape(category, core_rng(config.seed, split, category, index), config.contour_samples)
    contour = validate_core(shape.contour, scene)
    return Core(contour, shape.category, split, shape.params)


def generate_cores(
    config: CoresConfig, scene: SceneConfig, on_step: Callable[[int, int], None] | None = None
) -> list[Core]:
    """Train and eval spline cores, then the OOD categories in the paper's order."""
    plan = [("train", IN_DISTRIBUTION, i) for i in range(config.n_train)]
    plan += [("eval", IN_DISTRIBUTION, i) for i in range(config.n_eval)]
    for category, count in ood_counts(config.n_ood).items():
        plan += [("ood", category, i) for i in range(count)]
    cores = []
    for done, (split, category, index) in enumerate(plan, start=1):
        cores.append(generate_core(config, scene, split, category, index))
        if on_step:
            on_step(done, len(plan))
    return cores

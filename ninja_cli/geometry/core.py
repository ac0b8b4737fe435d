"""One core as the pipeline passes it around: its contour and where it came from."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ninja_cli.geometry.shapes import CATEGORIES

SPLITS = ("train", "eval", "ood", "custom")


@dataclass(frozen=True)
class Core:
    """One core: a counter-clockwise contour in scene units and where it came from."""

    contour: np.ndarray
    category: str
    split: str
    params: dict[str, float] = field(default_factory=dict)
    source: str = ""  # the user's file for imported cores

    def __post_init__(self) -> None:
        if self.category not in CATEGORIES:
            raise ValueError(f"unknown category {self.category!r}; known: {', '.join(CATEGORIES)}")
        if self.split not in SPLITS:
            raise ValueError(f"unknown split {self.split!r}; known: {', '.join(SPLITS)}")

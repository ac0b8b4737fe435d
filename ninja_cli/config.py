"""Typed configuration: the scene every stage shares and the presets that size each stage.

All lengths are scene units (the original's normalized units; 0.5 m per unit on the robot by
default), so that the paper's hyper-parameters keep their meaning.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Any


class Preset(str, Enum):
    """How big a run is: `tiny` for tests, `quick` for a laptop, `paper` for the full study."""

    tiny = "tiny"
    quick = "quick"
    paper = "paper"


class Precision(str, Enum):
    """The networks' float format; `auto` resolves per machine (`ninja_cli.learning.nets.precision`)."""

    auto = "auto"
    fp32 = "fp32"
    bf16 = "bf16"


class Units(str, Enum):
    """Units of the coordinates in a user's file."""

    scene = "scene"
    mm = "mm"


class Placement(str, Enum):
    """Where an imported core goes: its own coordinates, or like the paper's cores."""

    as_is = "as-is"
    board = "board"  # bottom on the board, back against the paper's back wall (x = 0.5525)


@dataclass(frozen=True)
class SceneConfig:
    """The planar cutting scene (x to the right, towards the core's back wall; y up)."""

    meat_lower: tuple[float, float] = (0.4, 0.025)  # block corner, scene units; y = board top
    meat_upper: tuple[float, float] = (0.6, 0.2)
    meat_z: tuple[float, float] = (0.425, 0.575)  # block extent along the extrusion axis (3D)
    core_z: tuple[float, float] = (0.4625, 0.5375)  # core extrusion, centred in the block
    knife_start: tuple[float, float] = (0.485, 0.215)  # blade tip at the start, 1.5 cm above
    blade_height: float = 0.042  # tip to spine, scene units
    step_length: float = 0.004  # knife travel per action (= 2 mm at 0.5 m/unit)
    collision_margin: float = 0.025 * 0.15  # the original's 0.025 raw-mesh units, in world units
    start_clearance: float = 0.01  # the core must stay this far from the knife's entry path
    meters_per_unit: float = 0.5  # real-world scale used by hardware and mesh export

    def __post_init__(self) -> None:
        (x0, y0), (x1, y1) = self.meat_lower, self.meat_upper
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"meat block must have lower < upper, got {self.meat_lower}, {self.meat_upper}")
        if not 0 < self.step_length <= 0.05:
            raise ValueError(f"step_length must be in (0, 0.05] scene units, got {self.step_length!r}")
        if self.meters_per_unit <= 0:
            raise ValueError(f"meters_per_unit must be positive, got {self.meters_per_unit!r}")


@dataclass(frozen=True)
class ImageConfig:
    """Raster window for core masks and SDF images.

    Convention: row 0 is the top (largest y), column 0 the left (smallest x); pixel (r, c) is
    sampled at its centre, x = x_min + (c + ½)·h, y = y_max − (r + ½)·h. Unlike the original,
    columns are not mirrored.
    """

    resolution: int = 64
    x_range: tuple[float, float] = (0.38, 0.62)
    y_range: tuple[float, float] = (0.0, 0.24)

    def __post_init__(self) -> None:
        if not 8 <= self.resolution <= 1024:
            raise ValueError(f"image resolution must be in [8, 1024], got {self.resolution!r}")
        if not (self.x_range[0] < self.x_range[1] and self.y_range[0] < self.y_range[1]):
            raise ValueError(f"image window must be increasing, got {self.x_range}, {self.y_range}")


@dataclass(frozen=True)
class CoresConfig:
    """How many cores gen-cores makes, and at what fidelity."""

    n_train: int = 24
    n_eval: int = 8
    n_ood: int = 10  # spread evenly over the 5 OOD categories
    contour_samples: int = 1000  # points along a spline or ellipse contour (the original's 1000)
    seed: int = 0
    image: ImageConfig = field(default_factory=ImageConfig)

    def __post_init__(self) -> None:
        for name in ("n_train", "n_eval", "n_ood"):
            value = getattr(self, name)
            if not 0 <= value <= 100_000:
                raise ValueError(f"{name} must be in [0, 100000], got {value!r}")
        if self.n_train + self.n_eval + self.n_ood == 0:
            raise ValueError("at least one core must be requested")
        if not 16 <= self.contour_samples <= 20_000:
            raise ValueError(f"contour_samples must be in [16, 20000], got {self.contour_samples!r}")


CORE_THRESHOLD = 0.3  # S_thr: a pixel is free when P(free) > S_thr, i.e. core when P(core) ≥ 1 − S_thr


def check_core_threshold(value: float) -> None:
    """S_thr's range, for every config that holds one."""
    if not 0.0 < value < 1.0:
        raise ValueError(f"threshold must be in (0, 1), got {value!r}")


def to_params(config: Any) -> dict[str, Any]:
    """A config as plain JSON-able data, for dataset attributes."""
    return asdict(config)

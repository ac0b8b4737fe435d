"""Procedural core contours: the paper's spline cores and its five out-of-distribution shapes.

Shapes are built in the original's *contour frame* (x_c along the core from bottom to top,
0..0.2; y_c the bump height towards the knife, the flat back wall at y_c = −0.07) and then
placed in the scene with the original's transform (scale 0.75, rotated 90°):

    x = 0.5 − 0.75·y_c,    y = 0.1 + 0.75·(x_c − 0.1)

so the back wall sits at x = 0.5525, the core spans y ∈ [0.025, 0.175] and its bumpy front
faces the knife (x < 0.5). Ranges follow original-code-facts §5.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import splev, splrep

CONTOUR_LENGTH = 0.2  # x_c extent of the contour frame
BACK_WALL_YC = -0.07  # the fixed back contour, in the contour frame
_FRAME_SCALE = 0.75  # contour frame → scene units (0.15 mesh scale / 0.2 normalisation)

IN_DISTRIBUTION = "spline3"
OOD_CATEGORIES = ("spline2", "spline4", "triangle", "rectangle", "ellipse")
CUSTOM = "custom"
CATEGORIES = (IN_DISTRIBUTION, *OOD_CATEGORIES, CUSTOM)
PARAM_NAMES: dict[str, list[str]] = {
    "spline2": ["knot0", "knot1"],
    "spline3": ["knot0", "knot1", "knot2"],
    "spline4": ["knot0", "knot1", "knot2", "knot3"],
    "triangle": ["base", "height", "start"],
    "rectangle": ["base", "height", "start"],
    "ellipse": ["semi_axis_along", "semi_axis_across", "centre"],
    CUSTOM: [],
}
MAX_PARAMS = max(len(v) for v in PARAM_NAMES.values())


@dataclass(frozen=True)
class Shape:
    """A generated contour (scene units, counter-clockwise, not closed) and what made it."""

    contour: np.ndarray
    category: str
    params: dict[str, float]


def to_scene(xc: np.ndarray, yc: np.ndarray) -> np.ndarray:
    """Contour frame → scene coordinates, as (N, 2)."""
    return np.stack([0.5 - _FRAME_SCALE * yc, 0.1 + _FRAME_SCALE * (xc - CONTOUR_LENGTH / 2)], axis=1)


def _ccw(points: np.ndarray) -> np.ndarray:
    x, y = points[:, 0], points[:, 1]
    signed_area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    return points if signed_area > 0 else points[::-1].copy()


def spline_core(rng: np.random.Generator, n_knots: int, samples: int) -> Shape:
    """Cubic spline through `n_knots` equally spaced random offsets, closed by the flat back wall."""
    offsets = rng.uniform(0.0, 1.0, n_knots)
    kx = np.linspace(0.0, CONTOUR_LENGTH, n_knots + 2)
    ky = np.concatenate([[0.3], offsets, [0.3]])
    # Knots that bend the contour down into the back wall at both ends (original §5.1 step 2).
    kx = np.concatenate([[-0.01, -0.006], kx, [0.206, 0.21]])
    ky = np.concatenate([[-1.0, 0.0], ky, [0.0, -1.0]])
    kx = (kx - kx.min()) / (kx.max() - kx.min()) * CONTOUR_LENGTH
    ky = ky * 0.07
    xc = np.linspace(0.0, CONTOUR_LENGTH, samples)
    # The interpolant may dip just below the back wall near its ends; clamping keeps the
    # polygon simple without moving any point that lies on the visible front.
    yc = np.maximum(splev(xc, splrep(kx, ky, s=0)), BACK_WALL_YC)
    params = {f"knot{i}": float(v) for i, v in enumerate(offsets)}
    return Shape(_ccw(to_scene(xc, yc)), f"spline{n_knots}", params)


def _base_height_start(rng: np.random.Generator) -> tuple[float, float, float]:
    base = rng.uniform(0.05, 0.1)
    height = rng.uniform(0.05, 0.1)
    start = rng.uniform(0.03, 0.17 - base)  # a 0.03 margin from both ends of the frame
    return base, height, start


def triangle_core(rng: np.random.Generator) -> Shape:
    """A free-floating triangle pointing at the knife (original §5.2)."""
    base, height, start = _base_height_start(rng)
    y0, y1 = 0.01 - height / 3, 0.01 + 2 * height / 3
    xc = np.array([start, start + base / 2, start + base])
    yc = np.array([y0, y1, y0])
    return Shape(_ccw(to_scene(xc, yc)), "triangle", {"base": base, "height": height, "start": start})


def rectangle_core(rng: np.random.Generator) -> Shape:
    """A free-floating axis-aligned rectangle (original §5.2)."""
    base, height, start = _base_height_start(rng)
    y0, y1 = 0.01 - height / 2, 0.01 + height / 2
    xc = np.array([start, start + base, start + base, start])
    yc = np.array([y0, y0, y1, y1])
    return Shape(_ccw(to_scene(xc, yc)), "rectangle", {"base": base, "height": height, "start": start})


def ellipse_core(rng: np.random.Generator, samples: int) -> Shape:
    """A free-floating ellipse with semi-axes in [0.05, 0.075) (original §5.2)."""
    a = (rng.uniform(0.0, 0.05) + 0.1) / 2
    b = (rng.uniform(0.0, 0.05) + 0.1) / 2
    centre = rng.uniform(0.0, CONTOUR_LENGTH - 2 * a - 0.04) + 0.02 + a
    t = np.linspace(0.0, 2 * np.pi, samples, endpoint=False)
    xc, yc = centre + a * np.cos(t), 0.01 + b * np.sin(t)
    return Shape(
        _ccw(to_scene(xc, yc)),
        "ellipse",
        {"semi_axis_along": a, "semi_axis_across": b, "centre": centre},
    )


# The estimator's broader training family (closed-loop issue): shapes the knife may meet that are
# neither the in-distribution splines nor any OOD generator. Splines through 5 or 6 knots (the OOD
# splines have 2 and 4), free-floating star-shaped blobs (a few Fourier modes on an anisotropic
# radius) and free-floating convex polygons of 5-8 vertices (the OOD polygons have 3 and 4).
# Used only to synthesize estimator training samples; never stored, never evaluated on.
BROAD_FAMILY = ("spline5", "spline6", "blob", "polygon")


def _free_frame(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """Centre (x_c, y_c) and semi-axes of a free-floating shape: about the OOD shapes' extent."""
    along = rng.uniform(0.04, 0.075)
    across = rng.uniform(0.04, 0.07)
    centre = rng.uniform(0.02 + along, CONTOUR_LENGTH - 0.02 - along)
    return centre, rng.uniform(-0.01, 0.02), along, across


def blob_core(rng: np.random.Generator, samples: int) -> Shape:
    """A free-floating star-shaped blob: an ellipse whose radius carries modes 2-4."""
    centre, yc0, along, across = _free_frame(rng)
    t = np.linspace(0.0, 2 * np.pi, samples, endpoint=False)
    modes = np.arange(2, 5)
    amp = rng.uniform(0.0, 0.18, len(modes)) / modes
    phase = rng.uniform(0.0, 2 * np.pi, len(modes))
    r = 1.0 + (amp[:, None] * np.cos(modes[:, None] * t[None] + phase[:, None])).sum(0)
    xc, yc = centre + along * r * np.cos(t), yc0 + across * r * np.sin(t)
    return Shape(_ccw(to_scene(xc, yc)), "blob", {"centre": centre, "along": along, "across": across})


def polygon_core(rng: np.random.Generator) -> Shape:
    """A free-floating convex polygon of 5-8 vertices, its corners sharp like the OOD polygons'."""
    centre, yc0, along, across = _free_frame(rng)
    n = int(rng.integers(5, 9))
    # jittered even angles on an ellipse: convex, no vertex closer than a third of a sector
    t = 2 * np.pi * (np.arange(n) + rng.uniform(-0.33, 0.33, n)) / n + rng.uniform(0.0, 2 * np.pi)
    xc, yc = centre + along * np.cos(t), yc0 + across * np.sin(t)
    return Shape(_ccw(to_scene(xc, yc)), "polygon", {"centre": centre, "along": along, "across": across})


def make_shape(category: str, rng: np.random.Generator, samples: int) -> Shape:
    """Generate one core of `category` from `rng`."""
    if category == "blob":
        return blob_core(rng, samples)
    if category == "polygon":
        return polygon_core(rng)
    if category.startswith("spline"):
        return spline_core(rng, int(category.removeprefix("spline")), samples)
    if category == "triangle":
        return triangle_core(rng)
    if category == "rectangle":
        return rectangle_core(rng)
    if category == "ellipse":
        return ellipse_core(rng, samples)
    raise ValueError(f"unknown core category {category!r}; known: {', '.join(CATEGORIES[:-1])}")

"""Validation of core contours: what makes a polygon a usable core in the cutting scene."""

from __future__ import annotations

import numpy as np
import shapely

from ninja_cli.config import SceneConfig
from ninja_cli.errors import CoreGeometryError

_TOL = 1e-9  # contours may touch the block boundary (the board) to round-off


def clean_contour(points: np.ndarray) -> np.ndarray:
    """Drop a repeated closing point and consecutive duplicates; orient counter-clockwise."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise CoreGeometryError(f"contour must be a list of (x, y) points, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise CoreGeometryError("contour has non-finite coordinates")
    if len(pts) > 1 and np.allclose(pts[0], pts[-1], atol=1e-12, rtol=0):
        pts = pts[:-1]
    if len(pts):
        keep = np.ones(len(pts), dtype=bool)
        keep[1:] = np.any(np.abs(np.diff(pts, axis=0)) > 1e-12, axis=1)
        pts = pts[keep]
    if len(pts) < 3:
        raise CoreGeometryError(f"contour needs at least 3 distinct points, got {len(pts)}")
    x, y = pts[:, 0], pts[:, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    return pts if area > 0 else pts[::-1].copy()


def knife_entry_path(scene: SceneConfig) -> shapely.LineString:
    """The segment the blade sweeps from its start pose straight down to the meat's top."""
    x0, y0 = scene.knife_start
    return shapely.LineString([(x0, y0 + scene.blade_height), (x0, scene.meat_upper[1])])


def validate_core(points: np.ndarray, scene: SceneConfig) -> np.ndarray:
    """Return the cleaned contour, or raise CoreGeometryError with the reason it is unusable.

    A core must be a closed simple polygon with positive area, lie inside the meat block
    (touching its boundary is allowed) and keep `start_clearance` from the knife's entry path,
    so that every cut starts in flesh.
    """
    pts = clean_contour(points)
    collinear = np.linalg.matrix_rank(pts - pts.mean(axis=0), tol=1e-12) < 2
    if not collinear and not shapely.LinearRing(pts).is_simple:
        raise CoreGeometryError("contour crosses itself (not a simple polygon)")
    polygon = shapely.Polygon(pts)
    if collinear or polygon.area <= 1e-12:
        raise CoreGeometryError("contour encloses no area")
    (bx0, by0), (bx1, by1) = scene.meat_lower, scene.meat_upper
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if lo[0] < bx0 - _TOL or lo[1] < by0 - _TOL or hi[0] > bx1 + _TOL or hi[1] > by1 + _TOL:
        raise CoreGeometryError(
            f"contour spans x∈[{lo[0]:.4f}, {hi[0]:.4f}], y∈[{lo[1]:.4f}, {hi[1]:.4f}], outside the meat "
            f"block x∈[{bx0}, {bx1}], y∈[{by0}, {by1}] (scene units; use --units mm or --place board?)"
        )
    clearance = polygon.distance(knife_entry_path(scene))
    if clearance < scene.start_clearance:
        raise CoreGeometryError(
            f"contour comes within {clearance:.4f} of the knife's entry at x={scene.knife_start[0]} "
            f"(needs {scene.start_clearance})"
        )
    return pts

"""Core masks and signed-distance images on the shared image grid (see `ImageConfig`)."""

from __future__ import annotations

import functools

import numpy as np
import shapely

from ninja_cli.config import ImageConfig


def pixel_centres(image: ImageConfig) -> tuple[np.ndarray, np.ndarray]:
    """Scene coordinates (X, Y) of every pixel centre, each (R, R); row 0 is the top."""
    r = image.resolution
    x = image.x_range[0] + (np.arange(r) + 0.5) * (image.x_range[1] - image.x_range[0]) / r
    y = image.y_range[1] - (np.arange(r) + 0.5) * (image.y_range[1] - image.y_range[0]) / r
    return np.meshgrid(x, y)


def world_to_pixel(xy: np.ndarray, image: ImageConfig) -> np.ndarray:
    """(N, 2) scene points → (N, 2) integer (row, col) of the pixel containing each point."""
    xy = np.asarray(xy, dtype=np.float64)
    r = image.resolution
    col = np.floor((xy[:, 0] - image.x_range[0]) / (image.x_range[1] - image.x_range[0]) * r)
    row = np.floor((image.y_range[1] - xy[:, 1]) / (image.y_range[1] - image.y_range[0]) * r)
    return np.stack([row, col], axis=1).astype(np.int64)


MASK_RULE = "covering"  # recorded in the parameters of everything trained or evaluated on these masks


def covering_mask(contour: np.ndarray, image: ImageConfig) -> np.ndarray:
    """(R, R) bool: True where the core touches the pixel's square, its inside or its contour.

    The masks the learned parts train on and predict. A collision point lies on the contour, so
    by this rule its pixel is always core, as in the original, whose `fillPoly` fills the boundary
    pixels too. By the pixel-centre rule of `rasterize` only about half of those pixels were core,
    so an estimator trained on them could not learn that a contact is core, and a contact barely
    changed the next estimate."""
    polygon = shapely.Polygon(contour)
    shapely.prepare(polygon)
    return shapely.intersects(polygon, _pixel_squares(image))


@functools.lru_cache(maxsize=8)
def _pixel_squares(image: ImageConfig) -> np.ndarray:
    """(R, R) shapely boxes of the pixels, edges included: the same for every core of an image
    size, and making them cost ~6× the test against a core."""
    x, y = pixel_centres(image)
    h = (image.x_range[1] - image.x_range[0]) / image.resolution / 2 * (1 + 1e-9)
    return shapely.box(x - h, y - h, x + h, y + h)


def rasterize(contour: np.ndarray, image: ImageConfig) -> tuple[np.ndarray, np.ndarray]:
    """Mask (uint8, 1 inside) and exact signed distance (float32, scene units, < 0 inside)."""
    polygon = shapely.Polygon(contour)
    x, y = pixel_centres(image)
    inside = shapely.contains_xy(polygon, x.ravel(), y.ravel())
    distance = shapely.distance(shapely.points(x.ravel(), y.ravel()), polygon.exterior)
    sdf = np.where(inside, -distance, distance).reshape(x.shape)
    return inside.reshape(x.shape).astype(np.uint8), sdf.astype(np.float32)

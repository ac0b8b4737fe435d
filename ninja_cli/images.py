"""The images the learned parts read and write, defined once for training, evaluation and the robot.

All images share `ImageConfig`'s window (row 0 at the top, column 0 at the left, pixel (r, c)
sampled at its centre). The policy's input channels are normalized so that each is of order 1:

- **distance image**: the *signed* distance to the core mask, in image widths (positive in free
  space, negative inside, zero on the boundary), clipped to ±`DISTANCE_CLIP`. The original fed
  the unsigned distance, flat zero over the whole core, so a knife that has entered an
  estimated core sees no direction out of it; the signed one is continuous and keeps pointing
  out. It is computed from a *mask* (ground truth in training, the estimate at run time), so
  both see the same pixel-level geometry.
- **knife image**: the blade from tip to spine, anti-aliased (1 within half a pixel of the
  blade, fading to 0 at 1.5 pixels) so a sub-pixel move changes the picture; brightness falls
  from 1 at the tip to 0.5 at the spine, so the tip is readable.
- **tolerance image**: a constant τ / `TOLERANCE_RANGE` (the original put raw 0–0.02 next to
  channels of order 0.1).
- **collision map**: 1 at the pixel of each collision point, 0 elsewhere (estimator input).

Batches of knife and tolerance images are rendered in torch on the fly; nothing is stored.
"""

from __future__ import annotations

import functools

import numpy as np
import shapely
import torch
from scipy import ndimage

from ninja_cli.config import CORE_THRESHOLD, ImageConfig, SceneConfig
from ninja_cli.geometry.raster import pixel_centres, world_to_pixel
from ninja_cli.kinematics import BLADE_HEIGHT

DISTANCE_CLIP = 0.5  # image widths; the block is ~0.8 image widths wide
TOLERANCE_RANGE = 0.02  # scene units: the largest tolerance the policy is trained for (original §7.1)
KNIFE_FADE_PX = 1.5  # the knife image is 1 within half a pixel of the blade, 0 from this distance on
KNIFE_SPINE = 0.5  # the knife image's brightness at the spine (1 at the tip)

__all__ = [
    "CORE_THRESHOLD",
    "DISTANCE_CLIP",
    "KNIFE_FADE_PX",
    "KNIFE_SPINE",
    "TOLERANCE_RANGE",
    "collision_map",
    "collision_maps",
    "core_from_probability",
    "distance_image",
    "knife_images",
    "pixel_size",
    "pixel_to_world",
    "policy_input",
    "policy_state",
    "tolerance_images",
    "touchable_points",
    "world_to_pixel",
]


def pixel_size(image: ImageConfig) -> float:
    """Scene units per pixel (square pixels: both ranges have the same length)."""
    return (image.x_range[1] - image.x_range[0]) / image.resolution


def pixel_to_world(rows_cols: np.ndarray, image: ImageConfig) -> np.ndarray:
    """(N, 2) integer (row, col) → (N, 2) scene (x, y) of each pixel's centre."""
    rc = np.asarray(rows_cols, dtype=np.float64)
    h = pixel_size(image)
    return np.stack([image.x_range[0] + (rc[:, 1] + 0.5) * h, image.y_range[1] - (rc[:, 0] + 0.5) * h], 1)


def distance_image(mask: np.ndarray) -> np.ndarray:
    """Signed distance (R, R) float32 to the core pixels of `mask` (1 = core), in image widths."""
    core = np.asarray(mask) > 0
    r = core.shape[-1]
    if not core.any():
        return np.full(core.shape, DISTANCE_CLIP, np.float32)
    if core.all():
        return np.full(core.shape, -DISTANCE_CLIP, np.float32)
    outside = ndimage.distance_transform_edt(~core) - 0.5  # free pixel → nearest core pixel
    inside = ndimage.distance_transform_edt(core) - 0.5  # core pixel → nearest free pixel
    signed = np.where(core, -inside, outside) / r
    return np.clip(signed, -DISTANCE_CLIP, DISTANCE_CLIP).astype(np.float32)


def core_from_probability(p_core: np.ndarray | torch.Tensor, threshold: float = CORE_THRESHOLD):
    """Binary core mask from the estimator's P(core), with the original's S_thr convention."""
    return p_core >= 1.0 - threshold


@functools.lru_cache(maxsize=16)
def _pixel_grid(
    image: ImageConfig, device: torch.device, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    x, y = pixel_centres(image)
    return torch.as_tensor(x, dtype=dtype, device=device), torch.as_tensor(y, dtype=dtype, device=device)


def knife_images(poses: torch.Tensor, image: ImageConfig, blade_height: float = BLADE_HEIGHT) -> torch.Tensor:
    """(B, R, R) images of the blades at poses (B, 3) = (x, y, θ), tip at (x, y)."""
    gx, gy = _pixel_grid(image, poses.device, poses.dtype)
    dx = gx[None] - poses[:, 0, None, None]  # pixel centre relative to the tip
    dy = gy[None] - poses[:, 1, None, None]
    ax = -torch.sin(poses[:, 2])[:, None, None]  # unit vector tip → spine
    ay = torch.cos(poses[:, 2])[:, None, None]
    t = torch.clamp((dx * ax + dy * ay) / blade_height, 0.0, 1.0)  # nearest blade point, 0 = tip
    ex = dx - t * (blade_height * ax)
    ey = dy - t * (blade_height * ay)
    distance_px = torch.sqrt(ex * ex + ey * ey) / pixel_size(image)
    return torch.clamp(KNIFE_FADE_PX - distance_px, 0.0, 1.0) * (1.0 - (1.0 - KNIFE_SPINE) * t)


def tolerance_images(tolerance: torch.Tensor, resolution: int) -> torch.Tensor:
    """(B, R, R) constant images of τ / TOLERANCE_RANGE."""
    return (tolerance / TOLERANCE_RANGE)[:, None, None].expand(-1, resolution, resolution)


def policy_input(
    distance: torch.Tensor, poses: torch.Tensor, tolerance: torch.Tensor, image: ImageConfig
) -> torch.Tensor:
    """(B, 3, R, R) = [distance image, knife image, tolerance image], the policy's observation."""
    knife = knife_images(poses, image).to(distance.dtype)
    tol = tolerance_images(tolerance.to(distance.dtype), image.resolution)
    return torch.stack([distance, knife, tol], 1)


def policy_state(poses: torch.Tensor, tolerance: torch.Tensor, scene: SceneConfig) -> torch.Tensor:
    """(B, 4) the knife pose and τ as numbers of order 1: x and y relative to the block's centre
    in block heights, θ in radians, τ / TOLERANCE_RANGE."""
    (x0, y0), (x1, y1) = scene.meat_lower, scene.meat_upper
    height = y1 - y0
    return torch.stack(
        [
            (poses[:, 0] - (x0 + x1) / 2) / height,
            (poses[:, 1] - (y0 + y1) / 2) / height,
            poses[:, 2],
            tolerance / TOLERANCE_RANGE,
        ],
        1,
    ).float()


def collision_map(points: np.ndarray, image: ImageConfig) -> np.ndarray:
    """(R, R) float32: 1 at the pixel of every collision point (scene units) inside the window."""
    out = np.zeros((image.resolution, image.resolution), np.float32)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(pts):
        rc = world_to_pixel(pts, image)
        ok = np.all((rc >= 0) & (rc < image.resolution), axis=1)
        out[rc[ok, 0], rc[ok, 1]] = 1.0
    return out


def collision_maps(points: torch.Tensor, valid: torch.Tensor, image: ImageConfig) -> torch.Tensor:
    """(B, R, R) collision maps from points (B, K, 2) in scene units; `valid` (B, K) says which count."""
    r = image.resolution
    (x0, x1), (y0, y1) = image.x_range, image.y_range
    xy = points.double()  # the same arithmetic as `world_to_pixel`, so the same pixels
    col = torch.floor((xy[..., 0] - x0) / (x1 - x0) * r).long()
    row = torch.floor((y1 - xy[..., 1]) / (y1 - y0) * r).long()
    keep = valid & (row >= 0) & (row < r) & (col >= 0) & (col < r)
    batch = torch.arange(points.shape[0], device=points.device)[:, None].expand_as(row)
    out = torch.zeros(points.shape[0], r * r, device=points.device)
    flat = (row * r + col).clamp(0, r * r - 1)
    out[batch[keep], flat[keep]] = 1.0
    return out.view(-1, r, r)


def touchable_points(contour: np.ndarray, scene: SceneConfig, n: int, spacing: float = 5e-4) -> np.ndarray:
    """`n` points spread by arc length over the part of the contour a knife can touch.

    A knife comes from the top left, so it can reach a contour point when a ray from it going
    left or going up leaves the core without crossing it again. That excludes the flat back
    wall (facing +x, against the block's back) and the bottom edge on the board, for spline
    cores and free-floating shapes alike. (The original meant to trim the contour's ends but
    indexed the untrimmed list, original-code-facts §13.)
    """
    ring = np.vstack([contour, contour[:1]])
    seg = np.diff(ring, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    s = np.arange(0.0, length.sum(), spacing)
    cum = np.concatenate([[0.0], np.cumsum(length)])
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    frac = ((s - cum[i]) / np.maximum(length[i], 1e-15))[:, None]
    pts = ring[i] + frac * seg[i]
    polygon = shapely.Polygon(contour)
    shapely.prepare(polygon)  # it is the first argument below: prepared, ~6× faster
    eps = 1e-6
    far = 1.0
    left = shapely.linestrings(
        np.stack([np.stack([pts[:, 0] - eps, pts[:, 1]], 1), np.stack([pts[:, 0] - far, pts[:, 1]], 1)], 1)
    )
    up = shapely.linestrings(
        np.stack([np.stack([pts[:, 0], pts[:, 1] + eps], 1), np.stack([pts[:, 0], pts[:, 1] + far], 1)], 1)
    )
    free = ~shapely.intersects(polygon, left) | ~shapely.intersects(polygon, up)
    on_board = pts[:, 1] <= scene.meat_lower[1] + 1e-6
    pts = pts[free & ~on_board]
    if len(pts) == 0:
        raise ValueError("no part of this contour is reachable by the knife")
    pick = np.linspace(0, len(pts) - 1, n).round().astype(int)
    return pts[pick]

"""Closed-form terms of the trajectory loss and the cut metrics (paper §III-A, original §3).

Only the energy term needs the physics; cut mass, collision and the pre-contact regularizers
are exact functions of the knife path and the core contour, computed here in torch with
exact gradients. Metrics (cut-mass ratio, the region that could be cut) use shapely.

Paths are poses (T + 1, 3) from `kinematics.poses_from_actions`, scene units.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import shapely
import torch

from ninja_cli import kinematics
from ninja_cli.config import SceneConfig


def _clip_y(y: torch.Tensor, scene: SceneConfig) -> torch.Tensor:
    return torch.clamp(y, scene.meat_lower[1], scene.meat_upper[1])


def cut_loss(poses: torch.Tensor, scene: SceneConfig, boundary_x: float = 0.5) -> torch.Tensor:
    """L_m: the block area between the path and x = boundary_x, plus what is left below it.

    The area between the path and the boundary, integrated over the clipped height, shrinks
    as the path moves towards the core. The terminal term charges the height still to cut as
    if the knife dropped straight down from its last x; unlike the original it is measured
    from the board (the original used clip(y_T), so even a finished cut paid 0.025·Δx).
    """
    x, y = poses[:, 0], _clip_y(poses[:, 1], scene)
    gap = torch.relu(boundary_x - x)
    trapezoids = 0.5 * (gap[:-1] + gap[1:]) * (y[:-1] - y[1:])
    return trapezoids.sum() + gap[-1] * (y[-1] - scene.meat_lower[1])


@functools.lru_cache(maxsize=64)
def _segment_tree(contour_bytes: bytes) -> shapely.STRtree:
    a = np.frombuffer(contour_bytes, np.float64).reshape(-1, 2)
    return shapely.STRtree(shapely.linestrings(np.stack([a, np.roll(a, -1, 0)], 1)))


def polygon_distance(points: torch.Tensor, contour: np.ndarray) -> torch.Tensor:
    """Exact signed distance (negative inside) from points (M, 2) to a polygon; differentiable.

    Each point's nearest segment is found by a GEOS tree outside the autograd graph, and only
    the distance to it is differentiated: the minimum over segments has its gradient through
    that segment alone, so values and gradients are those of differentiating all M × S
    distances (to float rounding), at a fraction of the cost."""
    pts = points.detach().cpu().numpy().astype(np.float64)
    a_np = np.ascontiguousarray(contour, np.float64)
    query, segment = _segment_tree(a_np.tobytes()).query_nearest(shapely.points(pts))
    nearest = np.empty(len(pts), np.int64)
    nearest[query] = segment  # a tie is a vertex two segments share: the same distance either way
    a = torch.as_tensor(a_np[nearest], dtype=points.dtype, device=points.device)
    ab = torch.as_tensor(
        np.roll(a_np, -1, 0)[nearest] - a_np[nearest], dtype=points.dtype, device=points.device
    )
    ap = points - a
    t = torch.clamp((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-30), 0.0, 1.0)
    diff = ap - t[:, None] * ab
    dist = torch.sqrt((diff * diff).sum(-1) + 1e-30)
    inside = shapely.contains_xy(shapely.Polygon(contour), pts[:, 0], pts[:, 1])
    sign = torch.as_tensor(np.where(inside, -1.0, 1.0), dtype=points.dtype, device=points.device)
    return sign * dist


# The original measured core distances in raw-mesh units, world / 0.15 (original-code-facts
# §1.5). Distances here are in world units; dividing by this length before the 4th power keeps
# the paper's collision weight η_col = 2e4 as strong as it was.
ORIGINAL_SDF_UNIT = 0.15


@functools.lru_cache(maxsize=64)
def _prepared_polygon(contour_bytes: bytes) -> shapely.Polygon:
    polygon = shapely.Polygon(np.frombuffer(contour_bytes, np.float64).reshape(-1, 2))
    shapely.prepare(polygon)
    return polygon


def collision_loss(
    poses: torch.Tensor, contour: np.ndarray, scene: SceneConfig, n_points: int = 5, power: int = 4
) -> torch.Tensor:
    """L_col = (1/T) Σ_i Σ_k [(margin − φ(q_ik))⁺ / 0.15]^k over blade points q_ik of poses 1..T.

    Only points within the margin of the core (inside it included) add to the sum or its
    gradient, so only they are measured: a prepared-polygon `dwithin` picks them (~0.2 ms)."""
    points = kinematics.blade_points(poses[1:], n_points, scene.blade_height).reshape(-1, 2)
    polygon = _prepared_polygon(np.ascontiguousarray(contour, np.float64).tobytes())
    xy = points.detach().cpu().numpy()
    near = shapely.dwithin(polygon, shapely.points(xy), scene.collision_margin)
    points = points[torch.as_tensor(near, device=points.device)]
    phi = polygon_distance(points, contour)
    penetration = torch.relu(scene.collision_margin - phi) / ORIGINAL_SDF_UNIT
    return penetration.pow(power).sum() / (poses.shape[0] - 1)


def pre_contact_losses(
    poses: torch.Tensor, actions: torch.Tensor, scene: SceneConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """(L_rot, L_move): above the block, keep the blade still and aligned with its travel.

    The original's two small regularizers shape only the motion before contact; the paper
    does not list them. Weights are the caller's.
    """
    above = (poses[:-1, 1] > scene.meat_upper[1]).to(poses.dtype)
    blade = torch.cat([poses[:1, 2], actions[:, 0]])
    rotation = (above * (blade[1:] - blade[:-1]).pow(2)).mean()
    travel = torch.cat([poses.new_zeros(1), actions[:, 1]])
    above_all = (poses[:, 1] > scene.meat_upper[1]).to(poses.dtype)
    move = (above_all * (blade - travel).pow(2)).mean()
    return rotation, move


@dataclass(frozen=True)
class CutRegion:
    """The soft material a cut could remove: what lies in front of the core (original §9.3)."""

    polygon: shapely.Geometry
    area: float


def cuttable_region(
    contour: np.ndarray | None, scene: SceneConfig, reference_x: float | None = None
) -> CutRegion:
    """Flesh left of x_ref (the knife start), plus pockets right of it cut off by the core.

    The original summed every piece of [x_ref, 0.6] × block minus core except `geoms[0]`,
    assuming that was the main piece; here the main piece is the one touching the block's
    back face, which is what "attached behind the core" means.
    """
    (x0, y0), (x1, y1) = scene.meat_lower, scene.meat_upper
    x_ref = scene.knife_start[0] if reference_x is None else reference_x
    core = shapely.Polygon(contour) if contour is not None else shapely.Polygon()
    front = shapely.box(x0, y0, x_ref, y1).difference(core)
    back = shapely.box(x_ref, y0, x1, y1).difference(core)
    pieces = list(getattr(back, "geoms", [back]))
    back_face = shapely.LineString([(x1, y0), (x1, y1)])
    pockets = [p for p in pieces if p.distance(back_face) > 1e-9]
    region = shapely.union_all([front, *pockets])
    return CutRegion(region, float(region.area))


def left_of_path(poses: np.ndarray, scene: SceneConfig, to_board: bool = True) -> shapely.Geometry:
    """The part of the plane left of the knife path, extended straight up and (`to_board`)
    straight down; otherwise closed horizontally where the path ends, for a cut that stopped
    part-way (the flesh below its end is still attached)."""
    far_left = scene.meat_lower[0] - 1.0
    top, bottom = scene.meat_upper[1] + 1.0, scene.meat_lower[1] - 1.0
    path = np.asarray(poses)[:, :2]
    end = [[path[-1, 0], bottom], [far_left, bottom]] if to_board else [[far_left, path[-1, 1]]]
    ring = np.vstack([[far_left, top], [path[0, 0], top], path, *end])
    return shapely.make_valid(shapely.Polygon(ring))


def geometric_cut_ratio(poses: np.ndarray, contour: np.ndarray | None, scene: SceneConfig) -> float:
    """Area of the cuttable flesh left of the path over all cuttable flesh (the paper's metric)."""
    region = cuttable_region(contour, scene)
    if region.area <= 0:
        return 0.0
    return float(region.polygon.intersection(left_of_path(poses, scene)).area / region.area)


def physical_cut_ratio(
    initial: np.ndarray,
    final: np.ndarray,
    poses: np.ndarray,
    contour: np.ndarray | None,
    scene: SceneConfig,
    to_board: bool = True,
) -> float:
    """Fraction of the cuttable flesh (by mass) that ends up left of the knife path.

    Unlike the geometric ratio, this is measured on the simulated particles: material that
    the blade dragged along or that flowed back around it counts where it ended.
    """
    region = cuttable_region(contour, scene)
    started = shapely.contains_xy(region.polygon, initial[:, 0], initial[:, 1])
    if not started.any():
        return 0.0
    left = shapely.contains_xy(left_of_path(poses, scene, to_board), final[:, 0], final[:, 1])
    return float(np.count_nonzero(started & left) / np.count_nonzero(started))

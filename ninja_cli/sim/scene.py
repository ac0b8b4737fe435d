"""Host-side scene setup: particles sampled in the block minus the core, and the core collider
sampled on the (bounded) grid. Pure numpy/shapely, so it is testable without Taichi.
"""

from __future__ import annotations

import numpy as np
import shapely

from ninja_cli.sim.config import SimConfig


def lattice(config: SimConfig) -> np.ndarray:
    """The full block's particle positions before jitter and core removal, (N, dim).

    Spacing dx / particles_per_axis; the count depends only on the config, which is what fixes
    the simulator's particle capacity (and keeps Taichi's offline cache hitting).
    """
    h = config.dx / config.particles_per_axis
    lo = [*config.scene.meat_lower, config.scene.meat_z[0]][: config.dim]
    hi = [*config.scene.meat_upper, config.scene.meat_z[1]][: config.dim]
    axes = [lo_d + (np.arange(round((hi_d - lo_d) / h)) + 0.5) * h for lo_d, hi_d in zip(lo, hi, strict=True)]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grid], axis=1)


def inside_core(points: np.ndarray, contour: np.ndarray | None, config: SimConfig) -> np.ndarray:
    """Which points lie inside the core (its 2D contour, extruded over core_z in 3D)."""
    if contour is None:
        return np.zeros(len(points), dtype=bool)
    inside = shapely.contains_xy(shapely.Polygon(contour), points[:, 0], points[:, 1])
    if config.dim == 3:
        z0, z1 = config.scene.core_z
        inside &= (points[:, 2] >= z0) & (points[:, 2] <= z1)
    return inside


def sample_particles(config: SimConfig, contour: np.ndarray | None, seed: int) -> np.ndarray:
    """Jittered lattice in the block minus the core; deterministic for a seed."""
    base = lattice(config)
    h = config.dx / config.particles_per_axis
    jitter = np.random.default_rng(seed).uniform(-0.25 * h, 0.25 * h, base.shape)
    points = base + jitter
    return points[~inside_core(points, contour, config)]


def grid_nodes(config: SimConfig) -> np.ndarray:
    """Node positions (*grid_shape, dim)."""
    axes = [lo + np.arange(n) * config.dx for lo, n in zip(config.grid_lower, config.grid_shape, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def core_field(config: SimConfig, contour: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Exact signed distance to the core at every node (negative inside) and unit normals."""
    nodes = grid_nodes(config)
    shape = config.grid_shape
    if contour is None:
        return np.full(shape, 1.0), np.zeros((*shape, config.dim))
    plane = nodes[:, :, 0, :2] if config.dim == 3 else nodes
    flat = plane.reshape(-1, 2)
    polygon = shapely.Polygon(contour)
    dist = shapely.distance(shapely.points(flat[:, 0], flat[:, 1]), polygon.exterior)
    inside = shapely.contains_xy(polygon, flat[:, 0], flat[:, 1])
    sdf2 = np.where(inside, -dist, dist).reshape(plane.shape[:2])
    if config.dim == 2:
        sdf = sdf2
    else:
        z0, z1 = config.scene.core_z
        zc, half = 0.5 * (z0 + z1), 0.5 * (z1 - z0)
        wz = np.abs(nodes[0, 0, :, 2] - zc) - half
        w = np.stack(np.broadcast_arrays(sdf2[:, :, None], wz[None, None, :]), axis=-1)
        sdf = np.minimum(w.max(axis=-1), 0.0) + np.linalg.norm(np.maximum(w, 0.0), axis=-1)
    grad = np.stack(np.gradient(sdf, config.dx), axis=-1)
    normal = grad / np.maximum(np.linalg.norm(grad, axis=-1, keepdims=True), 1e-12)
    return sdf, normal

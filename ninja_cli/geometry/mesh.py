"""3D core meshes: extrusion of a contour, cross-sections of user meshes, STL export."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import shapely
import trimesh

from ninja_cli.errors import InputFileError


def extrude(contour: np.ndarray, z_range: tuple[float, float]) -> trimesh.Trimesh:
    """Watertight prism of the contour between z_range[0] and z_range[1] (scene units)."""
    mesh = trimesh.creation.extrude_polygon(shapely.Polygon(contour), z_range[1] - z_range[0])
    mesh.apply_translation([0.0, 0.0, z_range[0]])
    return mesh


def section(mesh: trimesh.Trimesh, z: float, where: str) -> np.ndarray:
    """The single closed loop where the plane at height `z` cuts `mesh`, as (N, 2) x, y points."""
    if not mesh.is_watertight:
        raise InputFileError(f"{where}: mesh is not watertight (holes or open edges); repair it first")
    zmin, zmax = mesh.bounds[:, 2]
    if not zmin < z < zmax:
        raise InputFileError(f"{where}: --section-z {z:g} is outside the mesh's z range [{zmin:g}, {zmax:g}]")
    path = mesh.section(plane_origin=[0.0, 0.0, z], plane_normal=[0.0, 0.0, 1.0])
    if path is None:
        raise InputFileError(f"{where}: the plane z={z:g} does not cut the mesh")
    planar, _ = path.to_2D(to_2D=np.eye(4))  # identity keeps the mesh's own x and y
    loops = [p for p in planar.polygons_closed if p is not None]  # no rtree needed, unlike polygons_full
    if len(loops) != 1:
        raise InputFileError(
            f"{where}: the section at z={z:g} has {len(loops)} closed loops (separate regions or holes); "
            "a core needs exactly one"
        )
    return np.asarray(loops[0].exterior.coords)[:-1]


def export_stl(mesh: trimesh.Trimesh, path: Path, millimetres_per_unit: float) -> None:
    """Write an STL in millimetres (what slicers assume), keeping the scene frame's origin."""
    scaled = mesh.copy()
    scaled.apply_scale(millimetres_per_unit)
    scaled.export(path)

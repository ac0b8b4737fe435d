"""import-cores: every file type, units, placement, and every kind of broken file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import shapely
import trimesh

from ninja_cli.config import ImageConfig, SceneConfig
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.errors import InputFileError
from ninja_cli.geometry.io import Placement, Units, load_core_file
from ninja_cli.geometry.mesh import extrude
from ninja_cli.store import Store
from stages import import_cores

SCENE = SceneConfig()
SQUARE = np.array([[0.46, 0.05], [0.54, 0.05], [0.54, 0.13], [0.46, 0.13]])


def write_csv(path: Path, points: np.ndarray, header: bool = True) -> Path:
    lines = (["x,y"] if header else []) + [f"{x},{y}" for x, y in points]
    path.write_text("\n".join(lines) + "\n")
    return path


def same_shape(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal up to float32 storage in mesh files."""
    return shapely.hausdorff_distance(shapely.Polygon(a), shapely.Polygon(b)) < 1e-6


def test_csv_with_and_without_header(tmp_path: Path) -> None:
    for header in (True, False):
        contour = load_core_file(write_csv(tmp_path / f"c{header}.csv", SQUARE, header), SCENE)
        assert same_shape(contour, SQUARE)


@pytest.mark.parametrize(
    "doc",
    [
        SQUARE.tolist(),
        {"contour": SQUARE.tolist()},
        {"x": SQUARE[:, 0].tolist(), "y": SQUARE[:, 1].tolist()},
    ],
)
def test_json_layouts(tmp_path: Path, doc) -> None:
    path = tmp_path / "c.json"
    path.write_text(json.dumps(doc))
    assert same_shape(load_core_file(path, SCENE), SQUARE)


def test_millimetres_convert_at_half_a_metre_per_unit(tmp_path: Path) -> None:
    path = write_csv(tmp_path / "mm.csv", SQUARE * 500.0)
    assert same_shape(load_core_file(path, SCENE, units=Units.mm), SQUARE)


def test_board_placement_puts_the_core_on_the_board_against_the_back_wall(tmp_path: Path) -> None:
    path = write_csv(tmp_path / "origin.csv", SQUARE - SQUARE.min(axis=0))
    contour = load_core_file(path, SCENE, placement=Placement.board)
    assert contour[:, 1].min() == pytest.approx(SCENE.meat_lower[1])
    assert contour[:, 0].max() == pytest.approx(0.5525)


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply"])
def test_meshes_are_cut_at_the_section_height(tmp_path: Path, suffix: str) -> None:
    """A frustum narrowing upwards: the section height decides which profile is imported."""
    top = (SQUARE - SQUARE.mean(axis=0)) * 0.5 + SQUARE.mean(axis=0)
    points = np.vstack([np.c_[SQUARE, np.zeros(4)], np.c_[top, np.full(4, 0.1)]])
    path = tmp_path / f"core{suffix}"
    trimesh.convex.convex_hull(points).export(path)
    low = load_core_file(path, SCENE, section_z=0.001)
    high = load_core_file(path, SCENE, section_z=0.099)
    middle = load_core_file(path, SCENE)
    assert shapely.Polygon(low).area > shapely.Polygon(middle).area > shapely.Polygon(high).area
    assert shapely.Polygon(middle).area == pytest.approx(shapely.Polygon(SQUARE).area * 0.75**2, rel=1e-5)


def test_stl_round_trip_from_export_in_millimetres(tmp_path: Path, tiny_store: Store) -> None:
    """A core exported for 3D printing imports back as the same contour."""
    from stages.gen_cores import export_meshes

    cores = CoreSet(tiny_store.open("cores@latest"))
    files = export_meshes(cores, tmp_path / "meshes", SCENE.meters_per_unit)
    contour = load_core_file(Path(files[0]), SCENE, units=Units.mm)
    assert same_shape(contour, cores.contour(0))


@pytest.mark.parametrize(
    ("name", "content", "reason"),
    [
        ("bow.csv", "0.45,0.05\n0.55,0.15\n0.55,0.05\n0.45,0.15\n", "crosses itself"),
        ("out.csv", "0.30,0.05\n0.50,0.05\n0.50,0.15\n", "outside the meat block"),
        ("knife.csv", "0.47,0.15\n0.50,0.15\n0.50,0.195\n0.47,0.195\n", "knife's entry"),
        ("text.csv", "x,y\n0.45,0.05\nfoo,bar\n", "line 3 is not two numbers"),
        ("three.csv", "0.45,0.05,1\n", "expected x,y"),
        ("two.csv", "0.45,0.05\n0.5,0.05\n", "at least 3"),
        ("bad.json", "{not json", "not valid JSON"),
        ("obj.json", '{"points": []}', "expected a list"),
        ("pairs.json", "[[1, 2, 3]]", "number pairs"),
        ("core.txt", "0,0\n", "unsupported file type"),
        ("broken.stl", "solid nothing\nendsolid\n", "no triangles"),
    ],
)
def test_broken_files_name_the_file_and_the_reason(
    tmp_path: Path, name: str, content: str, reason: str
) -> None:
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(InputFileError, match=reason) as info:
        load_core_file(path, SCENE)
    assert name in str(info.value)


def test_open_mesh_is_refused_as_not_watertight(tmp_path: Path) -> None:
    mesh = extrude(SQUARE, (0.0, 0.1))
    mesh.update_faces(np.arange(len(mesh.faces)) != 0)  # punch a hole
    path = tmp_path / "holey.stl"
    mesh.export(path)
    with pytest.raises(InputFileError, match=r"holey\.stl: mesh is not watertight"):
        load_core_file(path, SCENE)


def test_section_outside_the_mesh_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "c.stl"
    extrude(SQUARE, (0.0, 0.1)).export(path)
    with pytest.raises(InputFileError, match="outside the mesh's z range"):
        load_core_file(path, SCENE, section_z=5.0)


def test_two_separate_solids_are_refused(tmp_path: Path) -> None:
    a = extrude(SQUARE * [1, 0.4] + [0, 0.03], (0.0, 0.1))
    b = extrude(SQUARE * [1, 0.4] + [0, 0.1], (0.0, 0.1))
    path = tmp_path / "two.stl"
    trimesh.util.concatenate([a, b]).export(path)
    with pytest.raises(InputFileError, match="2 closed loops"):
        load_core_file(path, SCENE)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputFileError, match="no such file"):
        load_core_file(tmp_path / "nope.csv", SCENE)


def test_stage_writes_custom_split_or_nothing(tmp_path: Path, fresh_store: Store) -> None:
    """All-good files become one `custom` version; one bad file means nothing is written."""
    good = write_csv(tmp_path / "good.csv", SQUARE)
    bad = write_csv(tmp_path / "bad.csv", SQUARE - [0.2, 0])
    with pytest.raises(InputFileError, match=r"bad\.csv"):
        import_cores.run(fresh_store, [good, bad], SCENE, ImageConfig(resolution=16))
    assert not fresh_store.root.exists() or fresh_store.versions("cores") == []
    summary = import_cores.run(fresh_store, [good], SCENE, ImageConfig(resolution=16))
    cores = CoreSet(fresh_store.open(summary.ref))
    assert summary.counts == {"custom/custom": 1}
    assert cores.split(0) == "custom" and cores.core(0).source == "good.csv"
    assert cores.mask(0).shape == (16, 16) and cores.mask(0).sum() > 0
